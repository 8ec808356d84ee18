"""The viewer in a real headless chromium, tested as a person would use it.

Against ``vststream view`` on recordings generated here (tests.browser.synthetic) and against a small
live server (tests.browser.live_server). Screenshots go to test-artifacts/.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import orjson
import pytest

from tests.browser import synthetic
from tests.browser.conftest import ServerProcess
from tests.browser.live_server import DROPPED_NOTICE, GAP_FRAMES, JUNK_BAD, LiveTestServer
from tests.browser.png import read_png

pytestmark = pytest.mark.browser

WAIT_MS = 20_000
FIRST_FRAME = 1000
BONE_RGB = (0xE5, 0xE9, 0xF0)
LABELED_RGB = (0x5F, 0xD3, 0xF3)
RESIDUAL_RGB = (0xFF, 0x4D, 0x5E)
PREDICTED_RGB = (0xF0, 0xA0, 0x40)


def _view(file: Path, *extra: str, port: int = 0) -> ServerProcess:
    return ServerProcess(["view", str(file), "--http", f"127.0.0.1:{port}", *extra], ready_words="open http://")


def _settle(page: Any) -> None:
    """Wait until the page has drawn twice more (the newest state is on the canvas)."""
    page.evaluate("() => new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r)))")


def _wait_frames(page: Any, more_than: int) -> int:
    page.wait_for_function(f"() => window.vstViewer && vstViewer.framesReceived > {more_than}", timeout=WAIT_MS)
    return int(page.evaluate("vstViewer.framesReceived"))


def _pause_replay(page: Any) -> None:
    page.click("#play")
    page.wait_for_function("() => vstViewer.paused && !vstViewer.replay.playing", timeout=WAIT_MS)
    _settle(page)


def _count_near(img: npt.NDArray[np.uint8], rgb: tuple[int, int, int], tol: int = 28) -> int:
    d = np.abs(img.astype(np.int32) - np.array(rgb, dtype=np.int32)).max(axis=2)
    return int((d <= tol).sum())


def _subject_box(page: Any, margin: int = 25) -> tuple[int, int, int, int]:
    """Screen box (x0, y0, x1, y1) around every marker of subject Test, from the page's test hook."""
    pts = page.evaluate(
        """() => vstViewer.markerStates().filter((m) => m.subject === 'Test')
                 .map((m) => vstViewer.screenPositionOf(m.name, 'Test')).filter(Boolean)"""
    )
    assert len(pts) >= 25, pts
    xs = [p["x"] for p in pts]
    ys = [p["y"] for p in pts]
    return (int(min(xs)) - margin, int(min(ys)) - margin, int(max(xs)) + margin, int(max(ys)) + margin)


@pytest.fixture
def take(tmp_path: Path) -> Path:
    return synthetic.write_recording(tmp_path / "take.jsonl", frames=1200, rate_hz=120.0)


@pytest.fixture
def blank(tmp_path: Path) -> Path:
    """A recording with nothing in it: the page draws only the floor grid and the world axes."""
    path = tmp_path / "blank.jsonl"
    hello = {"type": "hello", "version": 1, "subjects": []}
    frame = {"type": "frame", "frame": 1, "t_capture_us": synthetic.T0_US, "t_publish_us": synthetic.T0_US + 300,
             "latency_us": {"total": 300}, "subjects": [], "unlabeled": []}
    path.write_bytes(orjson.dumps(hello) + b"\n" + orjson.dumps(frame) + b"\n")
    return path


def test_replay_connects_and_the_frame_counter_rises(page: Any, take: Path, processes: list[ServerProcess],
                                                     artifacts: Path) -> None:
    srv = _view(take, "--loop").start()
    processes.append(srv)
    page.goto(srv.url)
    n1 = _wait_frames(page, 0)
    assert page.evaluate("vstViewer.connected") is True
    assert page.evaluate("vstViewer.mode") == "file"
    n2 = _wait_frames(page, n1 + 30)
    assert n2 > n1 + 30
    page.wait_for_function("() => Number(document.getElementById('received').textContent) > 30", timeout=WAIT_MS)
    page.wait_for_function("() => Number(document.getElementById('fps').textContent) > 0", timeout=WAIT_MS)
    assert page.text_content("#status") == "replay"
    assert page.is_visible("#replay")
    # the overlay: latency from latency_us.total (400..560 µs in the synthetic frames), missing markers
    assert re.fullmatch(r"0\.\d\d / 0\.\d\d ms", page.text_content("#latency") or ""), page.text_content("#latency")
    page.wait_for_function("() => document.getElementById('missing').textContent.split(' ').includes('RWRA')",
                           timeout=WAIT_MS)
    missing = (page.text_content("#missing") or "").split()
    assert synthetic.NEVER_LABELED in missing and "RWRA" in missing and "LASI" not in missing
    assert "quality 0.97" in (page.text_content("#subjects") or "")
    page.screenshot(path=str(artifacts / "viewer-replay-playing.png"))


def test_canvas_has_skeleton_pixels_where_the_subject_is(page: Any, browser: Any, take: Path, blank: Path,
                                                         processes: list[ServerProcess], artifacts: Path) -> None:
    empty = _view(blank).start()
    full = _view(take, "--paused").start()
    processes += [empty, full]
    page.goto(empty.url)
    _wait_frames(page, 0)
    _settle(page)
    blank_png = page.screenshot(path=str(artifacts / "viewer-blank.png"))
    page.goto(full.url)
    _wait_frames(page, 0)
    page.wait_for_function("() => vstViewer.paused && vstViewer.markerStates().length > 0", timeout=WAIT_MS)
    page.wait_for_function("() => document.getElementById('missing').textContent.includes('RWRA')", timeout=WAIT_MS)
    _settle(page)
    subject_png = page.screenshot(path=str(artifacts / "viewer-skeleton.png"))
    x0, y0, x1, y1 = _subject_box(page)
    a = read_png(blank_png)[y0:y1, x0:x1]
    b = read_png(subject_png)[y0:y1, x0:x1]
    assert a.shape == b.shape and a.size > 0
    changed = int((np.abs(a.astype(np.int32) - b.astype(np.int32)).max(axis=2) > 40).sum())
    # bones (3 px wide over ~1.5 m of limbs at ~0.07 px/mm) and 30 marker dots: thousands of pixels
    assert changed > 1500, changed
    assert _count_near(a, BONE_RGB) == 0 and _count_near(b, BONE_RGB) > 300
    assert _count_near(a, LABELED_RGB) == 0 and _count_near(b, LABELED_RGB) > 200
    # the marker off its model position is red, the never-labeled one an orange ring
    for name, rgb in [(synthetic.OFF_MODEL, RESIDUAL_RGB), (synthetic.NEVER_LABELED, PREDICTED_RGB)]:
        pos = page.evaluate(f"vstViewer.screenPositionOf('{name}')")
        full_img = read_png(subject_png)
        x, y = round(pos["x"]), round(pos["y"])
        assert _count_near(full_img[y - 8:y + 9, x - 8:x + 9], rgb) >= 5, name
    states = {m["name"]: m["state"] for m in page.evaluate("vstViewer.markerStates()") if m["subject"] == "Test"}
    assert states[synthetic.NEVER_LABELED] == "predicted"
    assert states["RWRA"] == "predicted"
    assert states[synthetic.OFF_MODEL] == "residual above threshold"
    assert states["LASI"] == "labeled"
    assert sum(1 for m in page.evaluate("vstViewer.markerStates()") if m["state"] == "unlabeled") == 3


def test_click_on_a_marker_or_segment_shows_its_name(page: Any, take: Path, processes: list[ServerProcess],
                                                     artifacts: Path) -> None:
    srv = _view(take, "--loop").start()
    processes.append(srv)
    page.goto(srv.url)
    _wait_frames(page, 10)
    _pause_replay(page)
    assert not page.is_visible("#info")
    for name, words in [("LASI", "labeled"), (synthetic.NEVER_LABELED, "predicted"),
                        (synthetic.OFF_MODEL, "residual above threshold")]:
        pos = page.evaluate(f"vstViewer.screenPositionOf('{name}')")
        page.mouse.click(pos["x"], pos["y"])
        page.wait_for_function(f"() => (document.getElementById('info').textContent || '').startsWith('marker {name}\\n')",
                               timeout=WAIT_MS)
        text = page.text_content("#info") or ""
        assert words in text and "subject  Test" in text, text
        if name == "LASI":
            page.screenshot(path=str(artifacts / "viewer-click-marker.png"))
    pos = page.evaluate("vstViewer.screenPositionOf('Head')")
    page.mouse.click(pos["x"], pos["y"])
    page.wait_for_function("() => document.getElementById('info').textContent.startsWith('segment  Head')",
                           timeout=WAIT_MS)
    assert "parent   Thorax" in (page.text_content("#info") or "")
    page.keyboard.press("Escape")
    page.wait_for_function("() => document.getElementById('info').classList.contains('hidden')", timeout=WAIT_MS)


def test_orbit_zoom_pan_and_reset_view(page: Any, take: Path, processes: list[ServerProcess]) -> None:
    srv = _view(take, "--paused").start()
    processes.append(srv)
    page.goto(srv.url)
    page.wait_for_function("() => vstViewer.markerStates().length > 0", timeout=WAIT_MS)

    def where(name: str) -> tuple[float, float]:
        p = page.evaluate(f"vstViewer.screenPositionOf('{name}')")
        return p["x"], p["y"]

    def spread() -> float:   # on-screen distance between the two front pelvis markers
        (ax, ay), (bx, by) = where("LASI"), where("RASI")
        return math.hypot(ax - bx, ay - by)

    home, home_spread = where("LASI"), spread()
    page.mouse.move(300, 600)
    page.mouse.down()
    page.mouse.move(420, 560, steps=6)
    page.mouse.up()
    orbited = where("LASI")
    assert math.dist(home, orbited) > 15
    assert page.evaluate("vstViewer.selected") is None   # a drag is not a click
    page.mouse.move(550, 400)
    before_zoom = spread()
    page.mouse.wheel(0, -600)
    page.wait_for_function(f"() => Math.hypot(vstViewer.screenPositionOf('LASI').x - vstViewer.screenPositionOf('RASI').x,"
                           f" vstViewer.screenPositionOf('LASI').y - vstViewer.screenPositionOf('RASI').y) > {before_zoom * 1.3}",
                           timeout=WAIT_MS)
    before_pan = where("LASI")
    page.mouse.move(300, 600)
    page.mouse.down(button="right")
    page.mouse.move(360, 600, steps=4)
    page.mouse.up(button="right")
    after_pan = where("LASI")
    assert after_pan[0] - before_pan[0] > 40 and abs(after_pan[1] - before_pan[1]) < 5
    page.click("#reset")
    _settle(page)
    assert math.dist(where("LASI"), home) < 0.5
    assert abs(spread() - home_spread) < 0.5


def test_scrub_bar_and_speed(page: Any, take: Path, processes: list[ServerProcess], artifacts: Path) -> None:
    srv = _view(take, "--paused").start()
    processes.append(srv)
    page.goto(srv.url)
    page.wait_for_function("() => vstViewer.lastFrame && vstViewer.replay.frames === 1200", timeout=WAIT_MS)
    assert page.evaluate("vstViewer.lastFrame.frame") == FIRST_FRAME
    page.focus("#scrub")
    page.keyboard.press("End")
    page.wait_for_function(f"() => vstViewer.lastFrame.frame === {FIRST_FRAME + 1199}", timeout=WAIT_MS)
    page.keyboard.press("Home")
    page.wait_for_function(f"() => vstViewer.lastFrame.frame === {FIRST_FRAME}", timeout=WAIT_MS)
    for _ in range(3):
        page.click("#stepfwd")
    page.wait_for_function(f"() => vstViewer.lastFrame.frame === {FIRST_FRAME + 3}", timeout=WAIT_MS)
    page.select_option("#speed", "4")
    page.wait_for_function("() => vstViewer.replay.speed === 4", timeout=WAIT_MS)
    page.click("#play")
    page.wait_for_function(f"() => vstViewer.replay.playing && vstViewer.lastFrame.frame > {FIRST_FRAME + 100}",
                           timeout=WAIT_MS)
    page.wait_for_function("() => /\\/ 1200\\s+4×/.test(document.getElementById('replay-pos').textContent)",
                           timeout=WAIT_MS)
    page.screenshot(path=str(artifacts / "viewer-replay-speed4.png"))


def test_killed_server_shows_retrying_and_recovers(page: Any, take: Path, processes: list[ServerProcess],
                                                   artifacts: Path) -> None:
    first = _view(take, "--loop").start()
    processes.append(first)
    page.goto(first.url)
    n = _wait_frames(page, 10)
    page.wait_for_function("() => Number(document.getElementById('received').textContent) > 0", timeout=WAIT_MS)
    first.kill()
    page.wait_for_function("() => !vstViewer.connected", timeout=WAIT_MS)
    page.wait_for_function(
        "() => document.getElementById('status').textContent.startsWith('disconnected, retrying')", timeout=WAIT_MS)
    assert page.is_visible("#status")
    assert "disconnected" in (page.get_attribute("#status", "class") or "")
    page.screenshot(path=str(artifacts / "viewer-disconnected.png"))
    # it keeps retrying while the server is away (the attempt number rises)
    page.wait_for_function("() => / \\(attempt [3-9]\\d*\\)$/.test(document.getElementById('status').textContent)",
                           timeout=WAIT_MS)
    again = _view(take, "--loop", port=first.port).start()
    processes.append(again)
    page.wait_for_function("() => vstViewer.connected && vstViewer.connects === 2", timeout=WAIT_MS)
    _wait_frames(page, n + 10)
    page.wait_for_function("() => document.getElementById('status').textContent === 'replay'", timeout=WAIT_MS)
    page.wait_for_function("() => Number(document.getElementById('fps').textContent) > 0", timeout=WAIT_MS)
    page.screenshot(path=str(artifacts / "viewer-reconnected.png"))


def test_live_stream_overlay_dropped_and_pause(page: Any, artifacts: Path) -> None:
    with LiveTestServer(rate_hz=240.0) as srv:
        page.goto(srv.url)
        n = _wait_frames(page, 0)
        assert page.evaluate("vstViewer.mode") == "live"
        assert not page.is_visible("#replay")
        subscribes = [m for m in srv.received if m.get("type") == "subscribe"]
        assert subscribes and subscribes[0]["rate"] == "latest" and subscribes[0]["format"] == "json"
        # one gap of GAP_FRAMES after 240 frames, and the server's own notice
        page.wait_for_function(f"() => vstViewer.dropped >= {DROPPED_NOTICE + GAP_FRAMES}", timeout=WAIT_MS)
        dropped = page.text_content("#dropped") or ""
        assert f"server {DROPPED_NOTICE}" in dropped and "gaps " in dropped, dropped
        page.wait_for_function("() => /gaps [1-9]/.test(document.getElementById('dropped').textContent)",
                               timeout=WAIT_MS)
        page.wait_for_function("() => Number(document.getElementById('fps').textContent) > 50", timeout=WAIT_MS)
        # the source rate from the frame numbers is shown (its value depends on this machine's timing)
        page.wait_for_function("() => Number(document.getElementById('sourcefps').textContent) > 0", timeout=WAIT_MS)
        assert page.evaluate("vstViewer.sourceRate") > 0
        assert page.text_content("#status") == "live"
        page.screenshot(path=str(artifacts / "viewer-live.png"))
        # pause freezes the picture while frames keep arriving; resume follows again
        page.click("#pause")
        assert page.text_content("#pause") == "Resume"
        page.wait_for_timeout(300)   # one overlay refresh
        shown = page.text_content("#frameno")
        n = _wait_frames(page, int(page.evaluate("vstViewer.framesReceived")) + 60)
        page.wait_for_timeout(300)
        assert page.text_content("#frameno") == shown
        page.click("#pause")
        page.wait_for_function(f"() => document.getElementById('frameno').textContent !== '{shown}'", timeout=WAIT_MS)
        assert n > 60


def test_live_without_marker_positions_draws_no_predictions(page: Any) -> None:
    with LiveTestServer(rate_hz=120.0, marker_positions=False) as srv:
        page.goto(srv.url)
        page.wait_for_function("() => vstViewer.markerStates().length > 0", timeout=WAIT_MS)
        states = {m["name"]: m["state"] for m in page.evaluate("vstViewer.markerStates()") if m["subject"] == "Test"}
        assert synthetic.NEVER_LABELED not in states   # no local position: nothing to predict from
        assert states[synthetic.OFF_MODEL] == "labeled"  # and no model position to measure a residual against
        page.wait_for_function(f"() => document.getElementById('missing').textContent.split(' ')"
                               f".includes('{synthetic.NEVER_LABELED}')", timeout=WAIT_MS)
        assert page.evaluate("vstViewer.screenPositionOf('Pelvis')") is not None


def test_follow_subject_centres_it_and_panning_stops_following(page: Any, take: Path,
                                                               processes: list[ServerProcess]) -> None:
    srv = _view(take, "--paused").start()
    processes.append(srv)
    page.goto(srv.url)
    page.wait_for_function("() => vstViewer.markerStates().length > 0", timeout=WAIT_MS)
    centre = page.evaluate("(() => { const r = document.getElementById('view').getBoundingClientRect();"
                           " return {x: r.left + r.width / 2, y: r.top + r.height / 2}; })()")
    start = page.evaluate("vstViewer.screenPositionOf('Pelvis')")
    assert math.hypot(start["x"] - centre["x"], start["y"] - centre["y"]) > 5   # default view aims lower
    page.check("#follow")
    page.wait_for_function(
        f"() => {{ const p = vstViewer.screenPositionOf('Pelvis');"
        f" return Math.hypot(p.x - {centre['x']}, p.y - {centre['y']}) < 1; }}", timeout=WAIT_MS)
    page.mouse.move(300, 600)
    page.mouse.down(button="right")
    page.mouse.move(340, 620, steps=3)
    page.mouse.up(button="right")
    assert page.is_checked("#follow") is False


def test_touch_one_finger_orbits_two_fingers_zoom(page: Any, take: Path, processes: list[ServerProcess]) -> None:
    srv = _view(take, "--paused").start()
    processes.append(srv)
    page.goto(srv.url)
    page.wait_for_function("() => vstViewer.markerStates().length > 0", timeout=WAIT_MS)
    cdp = page.context.new_cdp_session(page)

    def touch(kind: str, *points: tuple[float, float]) -> None:
        cdp.send("Input.dispatchTouchEvent", {
            "type": kind, "touchPoints": [{"x": x, "y": y, "id": i + 1} for i, (x, y) in enumerate(points)]})

    def spread() -> float:
        a = page.evaluate("vstViewer.screenPositionOf('LASI')")
        b = page.evaluate("vstViewer.screenPositionOf('RASI')")
        return math.hypot(a["x"] - b["x"], a["y"] - b["y"])

    p0 = page.evaluate("vstViewer.screenPositionOf('LASI')")
    touch("touchStart", (300, 600))
    for k in range(1, 7):
        touch("touchMove", (300 + 20 * k, 600))
    touch("touchEnd")
    _settle(page)
    p1 = page.evaluate("vstViewer.screenPositionOf('LASI')")
    assert math.hypot(p1["x"] - p0["x"], p1["y"] - p0["y"]) > 10
    s0 = spread()
    touch("touchStart", (500, 600), (600, 600))
    for k in range(1, 7):
        touch("touchMove", (500 - 15 * k, 600), (600 + 15 * k, 600))
    touch("touchEnd")
    _settle(page)
    assert spread() > 1.5 * s0
    assert page.evaluate("vstViewer.selected") is None   # gestures are not clicks


def test_two_subjects_each_with_quality_and_their_missing_markers(page: Any, tmp_path: Path,
                                                                  processes: list[ServerProcess],
                                                                  artifacts: Path) -> None:
    take = synthetic.write_recording(tmp_path / "two.jsonl", frames=240, subjects=2)
    srv = _view(take, "--paused").start()
    processes.append(srv)
    page.goto(srv.url)
    page.wait_for_function("() => new Set(vstViewer.markerStates().map((m) => m.subject)).size === 3",
                           timeout=WAIT_MS)   # Test, Test2 and the unlabeled points (subject null)
    page.wait_for_function("() => document.getElementById('subjects').children.length === 2", timeout=WAIT_MS)
    page.wait_for_function("() => document.getElementById('missing').textContent.includes('Test2:RTOE')",
                           timeout=WAIT_MS)
    rows = page.eval_on_selector_all("#subjects .subject", "(rows) => rows.map((r) => r.textContent)")
    assert rows[0].startswith("Test") and "quality 0.97" in rows[0]
    assert rows[1].startswith("Test2") and "quality 0.55" in rows[1]
    assert page.get_attribute("#subjects .subject:nth-child(2) span:nth-child(2)", "class") == "q-bad"
    a = page.evaluate("vstViewer.screenPositionOf('LASI', 'Test')")
    b = page.evaluate("vstViewer.screenPositionOf('LASI', 'Test2')")
    assert math.hypot(a["x"] - b["x"], a["y"] - b["y"]) > 50
    page.mouse.click(b["x"], b["y"])
    page.wait_for_function("() => document.getElementById('info').textContent.includes('subject  Test2')",
                           timeout=WAIT_MS)
    page.screenshot(path=str(artifacts / "viewer-two-subjects.png"))


def test_garbage_from_the_server_is_counted_and_the_page_keeps_drawing(page: Any) -> None:
    """Broken messages and fields never throw (the page fixture fails on any JavaScript error)."""
    with LiveTestServer(rate_hz=120.0, junk=True) as srv:
        page.goto(srv.url)
        page.wait_for_function(f"() => vstViewer.messagesBad >= {JUNK_BAD} + 1", timeout=WAIT_MS)   # + the binary one
        n = _wait_frames(page, 0)
        _wait_frames(page, n + 30)
        assert page.evaluate("vstViewer.connected") is True
        # a good frame after the junk (and after a broken hello without marker positions) draws again
        page.wait_for_function("() => vstViewer.markerStates().filter((m) => m.subject === 'Test').length > 20",
                               timeout=WAIT_MS)
        assert page.evaluate("vstViewer.screenPositionOf('LASI', 'Test')") is not None
