"""The viewer served by the real daemon (``vststream serve``), in a real headless chromium.

The daemon runs as a subprocess with the bundled demo model. Its input is either the built-in
simulator source (when ``vststream.sources.sim`` exists) or, always, VSTM datagrams on UDP that
this test sends: the demo model's markers at its neutral pose swaying along X, in shuffled order,
plus one ghost. Checks as a person would: the page connects, the frame counter rises, the
canvas has skeleton pixels where the subject is (against the same page before any frame), a click
on a marker shows its name, and killing the daemon shows "disconnected, retrying" until it is
started again, when the page recovers by itself.
"""

from __future__ import annotations

import importlib.util
import re
import socket
import threading
import time
from typing import Any

import numpy as np
import pytest

from tests.browser.conftest import ServerProcess
from tests.browser.png import read_png

pytestmark = [pytest.mark.browser, pytest.mark.e2e, pytest.mark.timeout(600)]

WAIT_MS = 30_000
LOCK_ON_WAIT_MS = 120_000
SEND_RATE_HZ = 120.0
SWAY_MM = 150.0
GHOST_MM = (1500.0, 900.0, 10.0)
UDP_LOG = re.compile(r"listening for VSTM datagrams on 127\.0\.0\.1:(\d+)")


class DemoSender:
    """Sends the demo model's markers over UDP from a thread until stopped (bounded: at most
    ``max_frames``)."""

    def __init__(self, port: int, *, max_frames: int = 120 * 120) -> None:
        from vststream.kinematics import compile, forward
        from vststream.template import load_demo

        skel = compile(load_demo())
        self.markers = forward(skel, skel.zero_state()).markers[0]
        self.port = port
        self.max_frames = max_frames
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="demo-udp-sender", daemon=True)

    def __enter__(self) -> DemoSender:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=10)

    def _run(self) -> None:
        from vststream.frames import now_us
        from vststream.wire.vstm import encode

        rng = np.random.default_rng(7)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            t0 = time.monotonic()
            for i in range(self.max_frames):
                if self._stop.is_set():
                    return
                pts = self.markers + np.array([SWAY_MM * np.sin(i / SEND_RATE_HZ), 0.0, 0.0])
                pts = np.vstack([pts[rng.permutation(len(pts))], [GHOST_MM]])
                try:
                    sock.sendto(encode(pts, frame=i, t_capture_us=now_us()), ("127.0.0.1", self.port))
                    self.sent += 1
                except OSError:
                    pass   # the daemon is down for a moment: datagrams are lost, as on a wire
                self._stop.wait(max(0.0, t0 + (i + 1) / SEND_RATE_HZ - time.monotonic()))


def _serve(*args: str) -> ServerProcess:
    return ServerProcess(["serve", *args], ready_words="vststream: viewer")


def _udp_port(proc: ServerProcess) -> int:
    for line in proc.output:
        m = UDP_LOG.search(line)
        if m:
            return int(m.group(1))
    raise AssertionError(f"the daemon did not say where it listens for UDP: {''.join(proc.output)}")


def _settle(page: Any) -> None:
    page.evaluate("() => new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r)))")


def _count_near(img: Any, rgb: tuple[int, int, int], tol: int = 28) -> int:
    d = np.abs(img.astype(np.int32) - np.array(rgb, dtype=np.int32)).max(axis=2)
    return int((d <= tol).sum())


def _subject_box(page: Any, subject: str, margin: int = 25) -> tuple[int, int, int, int]:
    pts = page.evaluate(
        """(s) => vstViewer.markerStates().filter((m) => m.subject === s)
                 .map((m) => vstViewer.screenPositionOf(m.name, s)).filter(Boolean)""", subject)
    assert len(pts) >= 20, pts
    xs, ys = [p["x"] for p in pts], [p["y"] for p in pts]
    return int(min(xs)) - margin, int(min(ys)) - margin, int(max(xs)) + margin, int(max(ys)) + margin


def _check_connected_and_counting(page: Any) -> int:
    page.wait_for_function("() => window.vstViewer && vstViewer.connected && vstViewer.framesReceived > 0",
                           timeout=WAIT_MS)
    n = int(page.evaluate("vstViewer.framesReceived"))
    page.wait_for_function(f"() => vstViewer.framesReceived > {n + 50}", timeout=WAIT_MS)
    assert page.evaluate("vstViewer.mode") == "live"
    page.wait_for_function("() => Number(document.getElementById('fps').textContent) > 0", timeout=WAIT_MS)
    page.wait_for_function("() => /ms$/.test(document.getElementById('latency').textContent)", timeout=WAIT_MS)
    return int(page.evaluate("vstViewer.framesReceived"))


def _click_first_marker(page: Any, subject: str) -> str:
    """Follow the subject (it may walk under a panel), freeze the picture, click a marker that
    nothing covers (labeled if any), and wait for its name in the info panel."""
    page.check("#follow")
    page.click("#pause")
    page.wait_for_function("() => vstViewer.paused", timeout=WAIT_MS)
    page.wait_for_function(
        """(s) => { const r = document.getElementById('view').getBoundingClientRect();
                    const p = vstViewer.screenPositionOf(vstViewer.hello.subjects[0].segments[0].name, s);
                    return p && Math.hypot(p.x - r.width / 2, p.y - r.height / 2) < 2; }""",
        arg=subject, timeout=WAIT_MS)
    _settle(page)
    found = page.evaluate(
        """(s) => { const canvas = document.getElementById('view');
                    for (const state of ['labeled', 'residual above threshold', 'predicted']) {
                      for (const m of vstViewer.markerStates()) {
                        if (m.subject !== s || m.state !== state) continue;
                        const p = vstViewer.screenPositionOf(m.name, s);
                        if (p && document.elementFromPoint(p.x, p.y) === canvas) return [m.name, p];
                      }
                    }
                    return null; }""", subject)
    assert found is not None, "no marker of the subject is visible on the canvas"
    name, pos = found
    page.mouse.click(pos["x"], pos["y"])
    page.wait_for_function("(n) => document.getElementById('info').textContent.startsWith('marker ' + n + '\\n')",
                           arg=name, timeout=WAIT_MS)
    page.click("#pause")
    page.wait_for_function("() => !vstViewer.paused", timeout=WAIT_MS)
    return str(name)


def test_daemon_over_udp(page: Any, processes: list[ServerProcess], artifacts: Any) -> None:
    daemon = _serve("--ws", "127.0.0.1:0", "--source", "udp://127.0.0.1:0").start()
    processes.append(daemon)
    udp_port = _udp_port(daemon)
    page.goto(daemon.url)
    page.wait_for_function("() => window.vstViewer && vstViewer.connected && vstViewer.hello", timeout=WAIT_MS)
    subject = str(page.evaluate("vstViewer.hello.subjects[0].name"))
    assert page.evaluate("vstViewer.framesReceived") == 0   # nothing sent yet: grid and axes only
    _settle(page)
    blank_png = page.screenshot(path=str(artifacts / "daemon-blank.png"))
    with DemoSender(udp_port) as sender:
        n = _check_connected_and_counting(page)
        page.wait_for_function("(s) => vstViewer.markerStates().filter((m) => m.subject === s).length >= 20",
                               arg=subject, timeout=WAIT_MS)
        page.click("#pause")
        page.wait_for_function("() => vstViewer.paused", timeout=WAIT_MS)
        page.wait_for_function("() => Number(document.getElementById('received').textContent) > 0", timeout=WAIT_MS)
        _settle(page)
        live_png = page.screenshot(path=str(artifacts / "daemon-skeleton.png"))
        x0, y0, x1, y1 = _subject_box(page, subject)
        page.click("#pause")
        a = read_png(blank_png)[y0:y1, x0:x1]
        b = read_png(live_png)[y0:y1, x0:x1]
        changed = int((np.abs(a.astype(np.int32) - b.astype(np.int32)).max(axis=2) > 40).sum())
        assert changed > 1500, changed
        assert _count_near(a, (0xE5, 0xE9, 0xF0)) == 0 and _count_near(b, (0xE5, 0xE9, 0xF0)) > 300   # bones
        assert _count_near(a, (0x5F, 0xD3, 0xF3)) == 0 and _count_near(b, (0x5F, 0xD3, 0xF3)) > 200   # markers
        name = _click_first_marker(page, subject)
        page.screenshot(path=str(artifacts / "daemon-click-marker.png"))
        assert name in (page.text_content("#info") or "")

        ws_port = daemon.port
        daemon.kill()
        page.wait_for_function("() => !vstViewer.connected", timeout=WAIT_MS)
        page.wait_for_function(
            "() => document.getElementById('status').textContent.startsWith('disconnected, retrying')",
            timeout=WAIT_MS)
        assert "disconnected" in (page.get_attribute("#status", "class") or "")
        page.screenshot(path=str(artifacts / "daemon-disconnected.png"))
        again = _serve("--ws", f"127.0.0.1:{ws_port}", "--source", f"udp://127.0.0.1:{udp_port}").start()
        processes.append(again)
        page.wait_for_function("() => vstViewer.connected && vstViewer.connects === 2", timeout=WAIT_MS)
        page.wait_for_function(f"() => vstViewer.framesReceived > {n + 50}", timeout=WAIT_MS)
        page.wait_for_function("() => document.getElementById('status').textContent === 'live'", timeout=WAIT_MS)
        page.wait_for_function("() => Number(document.getElementById('fps').textContent) > 0", timeout=WAIT_MS)
        page.screenshot(path=str(artifacts / "daemon-reconnected.png"))
        assert sender.sent > 0


@pytest.mark.skipif(importlib.util.find_spec("vststream.sources.sim") is None,
                    reason="the daemon's simulator source (vststream.sources.sim) does not exist yet")
def test_daemon_with_simulator(page: Any, processes: list[ServerProcess], artifacts: Any) -> None:
    daemon = _serve("--ws", "127.0.0.1:0").start()   # the embedded default: demo model + simulator
    processes.append(daemon)
    page.goto(daemon.url)
    n = _check_connected_and_counting(page)
    subject = str(page.evaluate("vstViewer.hello.subjects[0].name"))
    # the labeler needs a few seconds to lock on to the walking subject (all its markers are grey
    # unlabeled points and its model orange until then): wait as a person would
    page.wait_for_function(
        "(s) => vstViewer.markerStates().filter((m) => m.subject === s && m.state === 'labeled').length >= 20",
        arg=subject, timeout=LOCK_ON_WAIT_MS)
    page.check("#follow")   # the simulated subject walks around the volume: keep it in the middle
    page.wait_for_function("() => document.getElementById('missing').textContent.split(' ').length < 20",
                           timeout=WAIT_MS)   # the overlay (refreshed 4 times a second) shows the lock-on too
    page.screenshot(path=str(artifacts / "daemon-sim.png"))
    page.uncheck("#follow")
    _click_first_marker(page, subject)
    ws_port = daemon.port
    daemon.kill()
    page.wait_for_function(
        "() => document.getElementById('status').textContent.startsWith('disconnected, retrying')", timeout=WAIT_MS)
    again = _serve("--ws", f"127.0.0.1:{ws_port}").start()
    processes.append(again)
    page.wait_for_function("() => vstViewer.connected && vstViewer.connects === 2", timeout=WAIT_MS)
    page.wait_for_function(f"() => vstViewer.framesReceived > {n + 50}", timeout=WAIT_MS)
    page.wait_for_function("() => Number(document.getElementById('fps').textContent) > 0", timeout=WAIT_MS)
    page.screenshot(path=str(artifacts / "daemon-sim-reconnected.png"))


def test_a_daemon_recording_replays_in_the_viewer(page: Any, processes: list[ServerProcess], artifacts: Any,
                                                  tmp_path: Any) -> None:
    """Record with ``vststream serve --record``, then look at the .jsonl again with ``vststream view``."""
    record_dir = tmp_path / "rec"
    daemon = _serve("--ws", "127.0.0.1:0", "--source", "udp://127.0.0.1:0", "--record", str(record_dir)).start()
    processes.append(daemon)
    with DemoSender(_udp_port(daemon), max_frames=int(3 * SEND_RATE_HZ)) as sender:
        deadline = time.monotonic() + 60
        while sender.sent < 3 * SEND_RATE_HZ and time.monotonic() < deadline:
            time.sleep(0.1)
    time.sleep(1.0)   # the recorder flushes at least once a second
    daemon.stop()     # SIGTERM: orderly shutdown flushes the files
    (take,) = sorted(record_dir.glob("*.jsonl"))
    viewer = ServerProcess(["view", str(take), "--http", "127.0.0.1:0", "--paused"], ready_words="open http://")
    viewer.start()
    processes.append(viewer)
    frames_line = next(line for line in viewer.output if "open http://" in line)
    recorded = int(re.search(r": (\d+) frames", frames_line).group(1))  # type: ignore[union-attr]
    assert recorded >= 100, frames_line
    page.goto(viewer.url)
    page.wait_for_function("() => window.vstViewer && vstViewer.mode === 'file' && vstViewer.markerStates().length >= 20",
                           timeout=WAIT_MS)
    assert page.evaluate("vstViewer.replay.frames") == recorded
    subject = page.evaluate("vstViewer.hello.subjects[0].name")
    assert page.evaluate("(s) => vstViewer.markerStates().filter((m) => m.subject === s).length", subject) >= 20
    page.focus("#scrub")
    page.keyboard.press("End")
    page.wait_for_function(f"() => vstViewer.replay.index === {recorded - 1}", timeout=WAIT_MS)
    page.wait_for_function("() => Number(document.getElementById('received').textContent) > 1", timeout=WAIT_MS)
    _settle(page)
    page.screenshot(path=str(artifacts / "daemon-recording-replay.png"))


def test_token_from_the_page_address_reaches_the_websocket(page: Any, processes: list[ServerProcess]) -> None:
    daemon = _serve("--ws", "127.0.0.1:0", "--source", "udp://127.0.0.1:0", "--token", "s3cret").start()
    processes.append(daemon)
    page.goto(daemon.url)   # no token: the upgrade is refused with 401, the page keeps retrying and says why
    page.wait_for_function("() => document.getElementById('status').textContent.includes('requires a token')",
                           timeout=WAIT_MS)
    assert page.evaluate("vstViewer.connected") is False and page.evaluate("vstViewer.hello") is None
    page.goto(daemon.url + "?token=s3cret")
    page.wait_for_function("() => vstViewer.connected && vstViewer.hello !== null", timeout=WAIT_MS)
    assert page.text_content("#status") == "live"
