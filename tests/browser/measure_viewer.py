"""Measure the viewer's per-message and per-draw cost in headless chromium (not a test: prints figures).

    python -m tests.browser.measure_viewer [--seconds 5] [--rates 240,1000] [--ghosts 0]

Streams the synthetic 15-segment / 31-marker subject from tests.browser.live_server at each rate
and prints, from the page's own counters (``vstViewer.costs()``): frames received per second, draws
per second, and the mean / p99 time to handle one message (JSON.parse included) and the mean /
median / p99 time of one draw (the browser's timer is coarse, about 0.1 ms: means are the fair figure).
"""

from __future__ import annotations

import argparse
import tempfile
import time

from tests.browser.conftest import CHROMIUM, CHROMIUM_ARGS, VIEWPORT
from tests.browser.live_server import LiveTestServer


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rates", default="240,1000")
    ap.add_argument("--ghosts", type=int, default=0, help="extra unlabeled points per frame")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw, tempfile.TemporaryDirectory() as profile:
        ctx = pw.chromium.launch_persistent_context(profile, executable_path=str(CHROMIUM), headless=True,
                                                    args=CHROMIUM_ARGS, viewport=VIEWPORT)
        try:
            for rate in (float(r) for r in args.rates.split(",")):
                with LiveTestServer(rate_hz=rate, extra_ghosts=args.ghosts) as srv:
                    page = ctx.new_page()
                    page.goto(srv.url)
                    page.wait_for_function("() => window.vstViewer && vstViewer.framesReceived > 10")
                    n0, d0, t0 = page.evaluate("[vstViewer.framesReceived, vstViewer.draws, performance.now()]")
                    time.sleep(args.seconds)
                    n1, d1, t1 = page.evaluate("[vstViewer.framesReceived, vstViewer.draws, performance.now()]")
                    c = page.evaluate("vstViewer.costs()")
                    dt = (t1 - t0) / 1000
                    print(f"input {rate:6.0f} Hz, {31 + 3 + args.ghosts} points: received {(n1 - n0) / dt:6.1f} frames/s, drew {(d1 - d0) / dt:5.1f}/s; "
                          f"message mean {c['messageMsMean'] * 1000:5.0f} us p99 {c['messageMsP99'] * 1000:5.0f} us; "
                          f"draw mean {c['drawMsMean']:5.2f} ms p50 {c['drawMsP50']:5.2f} ms p99 {c['drawMsP99']:5.2f} ms",
                          flush=True)
                    page.close()
        finally:
            ctx.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
