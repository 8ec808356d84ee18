"""The pipeline runner: stamping, latest-wins drops, merging of sources, restart of an ended source."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Awaitable, Callable

import numpy as np

from tests.e2e.helpers import EchoProcessor, demo_skeleton
from vststream.frames import MarkerFrame, PoseFrame, now_us
from vststream.metrics import Registry
from vststream.pipeline.runner import STALE_AFTER_US, Pipeline, Route, SourceSlot
from vststream.publishers.base import Publisher
from vststream.sources.base import Source, SourceInfo, SourceUrl

SKEL = demo_skeleton()


class ListSource(Source):
    """Yields the given frames (stamped with the receive time when read), then ends."""

    def __init__(self, frames: list[MarkerFrame], gap_s: float = 0.0) -> None:
        super().__init__(SourceUrl.parse("list://test"))
        self.frames = list(frames)
        self.gap_s = gap_s

    @property
    def info(self) -> SourceInfo:
        return SourceInfo(url="list://test", kind="list")

    async def open(self) -> None:
        pass

    async def read(self) -> MarkerFrame | None:
        if not self.frames:
            return None
        if self.gap_s:
            await asyncio.sleep(self.gap_s)
        f = self.frames.pop(0)
        return MarkerFrame.create(f.points, frame=f.frame, t_capture_us=f.t_capture_us, source_id=f.source_id)

    async def close(self) -> None:
        pass


class Collect(Publisher):
    def __init__(self) -> None:
        super().__init__()
        self.frames: list[PoseFrame] = []

    async def open(self) -> None:
        pass

    def publish(self, frame: PoseFrame) -> None:
        self.frames.append(frame)

    async def close(self) -> None:
        pass


class SlowEcho(EchoProcessor):
    def process(self, frame: MarkerFrame) -> PoseFrame:
        time.sleep(0.01)
        return super().process(frame)


def _frames(n: int, src: str = "a", t0: int = 1_000_000) -> list[MarkerFrame]:
    return [
        MarkerFrame.create(np.full((3, 3), float(i)), frame=i, t_capture_us=t0 + i * 4000, source_id=src)
        for i in range(n)
    ]


async def _run(pipe: Pipeline, until: float, during: Callable[[], Awaitable[None]] | None = None) -> None:
    """Run the pipeline: ``during()`` (if given), then ``until`` seconds, then stop it."""
    await pipe.open_sources()
    async with asyncio.TaskGroup() as tg:
        tasks = pipe.start(tg)
        if during is not None:
            await during()
        await asyncio.sleep(until)
        pipe.stop_sources()
        await asyncio.wait(tasks, timeout=2)
    await pipe.close_sources()
    pipe.shutdown_executors()


async def test_every_frame_stamped_in_order() -> None:
    out = Collect()
    proc = EchoProcessor(SKEL)
    src = ListSource(_frames(50), gap_s=0.002)
    reg = Registry()
    pipe = Pipeline(
        sources=[SourceSlot(url="list://a", factory=lambda: src)], routes=[Route(sources=(0,), processor=proc)],
        publishers=[out], metrics=reg, restart_sources=False,
    )
    await _run(pipe, 1.0)
    got = [f.frame for f in out.frames]
    assert got == sorted(got) and got[-1] == 49
    assert len(got) + reg.get("vststream_dropped_total", stage="process") == 50
    for f in out.frames:
        assert set(f.latency_us) >= {"ingest", "solve", "publish", "total"}
        assert f.latency_us["total"] >= f.latency_us["publish"]
    assert all(f.t_capture_us == 1_000_000 + f.frame * 4000 for f in out.frames)
    assert reg.get("vststream_frames_out_total") == len(got)
    assert "vststream_stage_latency_us_bucket" in reg.render()


async def test_slow_processor_gets_the_latest_frame_and_drops_are_counted() -> None:
    out = Collect()
    src = ListSource(_frames(200), gap_s=0.001)
    reg = Registry()
    pipe = Pipeline(
        sources=[SourceSlot(url="list://a", factory=lambda: src)], routes=[Route(sources=(0,), processor=SlowEcho(SKEL))],
        publishers=[out], metrics=reg, restart_sources=False,
    )
    await _run(pipe, 2.0)
    got = [f.frame for f in out.frames]
    dropped = reg.get("vststream_dropped_total", stage="process")
    assert dropped > 0 and len(got) + dropped == 200
    assert got == sorted(got) and got[-1] == 199


async def test_two_sources_merged_by_capture_time() -> None:
    out = Collect()
    proc = EchoProcessor(SKEL)
    a, b = ListSource(_frames(20, "a"), gap_s=0.015), ListSource(_frames(20, "b"), gap_s=0.015)
    pipe = Pipeline(
        sources=[SourceSlot(url="list://a", factory=lambda: a), SourceSlot(url="list://b", factory=lambda: b)],
        routes=[Route(sources=(0, 1), processor=proc)], publishers=[out], metrics=Registry(), restart_sources=False,
    )
    await _run(pipe, 1.0)
    merged = [f for f in proc.seen if f.n == 6]
    assert len(merged) >= 18
    assert all(f.source_id == "a+b" for f in merged)


async def test_ended_source_is_reopened() -> None:
    out = Collect()
    made: list[ListSource] = []

    def factory() -> Source:
        s = ListSource(_frames(5, t0=now_us()), gap_s=0.002)
        made.append(s)
        return s

    reg = Registry()
    pipe = Pipeline(
        sources=[SourceSlot(url="list://a", factory=factory)], routes=[Route(sources=(0,), processor=EchoProcessor(SKEL))],
        publishers=[out], metrics=reg, restart_sources=True,
    )
    await _run(pipe, 1.2)
    assert len(made) >= 3 and reg.get("vststream_source_restarts_total", source="list://a") >= 2
    openings = {f.t_capture_us - f.frame * 4000 for f in out.frames}
    assert len(openings) >= 2  # frames kept flowing after the source was reopened


class BuggySource(ListSource):
    """Raises a programming error after a few frames."""

    async def read(self) -> MarkerFrame | None:
        if len(self.frames) == 2:
            raise RuntimeError("bug in a source")
        return await super().read()


async def test_a_source_that_raises_is_reopened_not_fatal() -> None:
    out = Collect()
    made: list[BuggySource] = []

    def factory() -> Source:
        s = BuggySource(_frames(5, t0=now_us()), gap_s=0.002)
        made.append(s)
        return s

    pipe = Pipeline(
        sources=[SourceSlot(url="list://bug", factory=factory)], routes=[Route(sources=(0,), processor=EchoProcessor(SKEL))],
        publishers=[out], metrics=Registry(), restart_sources=True,
    )
    await _run(pipe, 1.0)
    assert len(made) >= 2 and len({f.t_capture_us - f.frame * 4000 for f in out.frames}) >= 2


class PhasedEcho(EchoProcessor):
    """Sleeps ``slow_s`` on the calls whose index is in ``slow_calls``; records the thread of each call."""

    def __init__(self, skel: object, slow_calls: set[int], slow_s: float = 0.005) -> None:
        super().__init__(skel)  # type: ignore[arg-type]
        self.slow_calls = slow_calls
        self.slow_s = slow_s
        self.threads: list[int] = []

    def process(self, frame: MarkerFrame) -> PoseFrame:
        if len(self.threads) in self.slow_calls:
            time.sleep(self.slow_s)
        self.threads.append(threading.get_ident())
        return super().process(frame)


async def test_auto_processing_runs_cheap_frames_on_the_loop_and_slow_ones_in_the_worker() -> None:
    out = Collect()
    # the first 3 calls are slow (a boot), then cheap, then one slow call in the middle
    # slow calls sleep 60 ms against a 25 ms budget: a cheap call stays far below it even when the
    # machine is busy (with a 2 ms budget a descheduled cheap call went to the worker now and then)
    proc = PhasedEcho(SKEL, slow_calls={0, 1, 2, 25}, slow_s=0.06)
    reg = Registry()
    pipe = Pipeline(
        sources=[SourceSlot(url="list://a", factory=lambda: ListSource(_frames(150), gap_s=0.008))],
        routes=[Route(sources=(0,), processor=proc)], publishers=[out], metrics=reg, restart_sources=False,
        processing="auto",
    )
    pipe.inline_budget_us = 25_000
    loop_thread = threading.get_ident()
    await _run(pipe, 2.5)
    t = proc.threads
    assert len(t) == len(out.frames) >= 40
    # the stream starts in the worker (the slow calls 0-2 and the first cheap one, 3); a cheap frame
    # there brings the next ones onto the loop. Which frame is the first on the loop depends on when
    # the worker's answer reaches the loop against the next frame's arrival (a loaded machine can
    # make it one or two frames later), so: within three frames, and on the loop from then on
    assert all(x != loop_thread for x in t[:4])
    first = next(i for i, x in enumerate(t) if x == loop_thread)
    assert 4 <= first <= 9, t[:12]
    assert all(x == loop_thread for x in t[first:26])
    # call 25 was slow on the loop: call 26 went to the worker, and the stream comes back
    assert t[26] != loop_thread
    assert any(x == loop_thread for x in t[27:33])
    assert reg.get("vststream_frames_inline_total") == sum(1 for x in t if x == loop_thread)
    for f, x in zip(out.frames, t, strict=True):
        # frames through the worker carry the two thread hand-overs as stages
        assert ("dispatch" in f.latency_us and "return" in f.latency_us) == (x != loop_thread)


class SilentSource(ListSource):
    """Never yields a frame (a UDP port nobody sends to)."""

    async def read(self) -> MarkerFrame | None:
        await asyncio.Event().wait()
        return None


async def test_stop_ends_readers_waiting_on_silent_sources_and_processing() -> None:
    for mode in ("auto", "thread", "inline"):
        pipe = Pipeline(
            sources=[SourceSlot(url="list://silent", factory=lambda: SilentSource([]))],
            routes=[Route(sources=(0,), processor=EchoProcessor(SKEL))], publishers=[Collect()], metrics=Registry(),
            restart_sources=False, processing=mode,
        )
        await pipe.open_sources()
        async with asyncio.TaskGroup() as tg:
            tasks = pipe.start(tg)
            await asyncio.sleep(0.05)
            pipe.stop_sources()
            _, pending = await asyncio.wait(tasks, timeout=2)
            assert not pending, f"{mode}: tasks still running after stop_sources"
        await pipe.close_sources()
        pipe.shutdown_executors()


class LaggingSource(ListSource):
    """Frame i comes ``gap_of(i)`` s after the previous one (0: in the next loop iteration, as
    datagrams waiting in a socket buffer do), its capture time ``lag_of(i)`` µs before it is read."""

    def __init__(self, n: int, lag_of: object, gap_of: object) -> None:
        super().__init__(_frames(n))
        self.lag_of = lag_of
        self.gap_of = gap_of
        self.i = 0

    async def read(self) -> MarkerFrame | None:
        if not self.frames:
            return None
        f = self.frames.pop(0)
        await asyncio.sleep(self.gap_of(self.i))  # type: ignore[operator]
        lag = self.lag_of(self.i)  # type: ignore[operator]
        self.i += 1
        return MarkerFrame.create(f.points, frame=f.frame, t_capture_us=now_us() - lag, source_id=f.source_id)


async def _stalled_stream(mode: str, stale_after_us: int = STALE_AFTER_US) -> tuple[list[int], Registry]:
    """40 frames 30 ms apart, but 20..29 come at once, 100 ms late (they waited in a socket
    buffer): the frame numbers published, and the metrics. (3 ms, then 10 ms apart, a loop held
    up that long on a slow, shared machine once had two fresh frames waiting and rightly kept only
    the newer.) It runs until the last frame, 39, is published (at most 5 s), not for a fixed
    time: on a loaded machine the sleeps between frames take longer than they add up to."""
    out = Collect()
    reg = Registry()
    pipe = Pipeline(
        sources=[SourceSlot(url="list://a", factory=lambda: LaggingSource(
            40, lambda i: 100_000 if 20 <= i < 30 else 0, lambda i: 0 if 20 < i < 30 else 0.030))],
        routes=[Route(sources=(0,), processor=EchoProcessor(SKEL))], publishers=[out], metrics=reg,
        restart_sources=False, processing=mode, stale_after_us=stale_after_us,
    )

    async def until_the_last() -> None:
        deadline = time.monotonic() + 5.0
        while not any(f.frame == 39 for f in out.frames) and time.monotonic() < deadline:
            await asyncio.sleep(0.01)

    await _run(pipe, 0.05, during=until_the_last)
    return [f.frame for f in out.frames], reg


async def test_stale_frames_are_dropped_unprocessed_and_a_clock_jump_is_followed() -> None:
    for mode in ("auto", "inline"):
        # each of the late frames with a newer one behind it is dropped unprocessed, counted; 29,
        # the newest, is processed
        got, reg = await _stalled_stream(mode)
        assert set(got) == set(range(40)) - set(range(20, 29)), mode
        assert reg.get("vststream_stale_dropped_total") == 9
        assert reg.get("vststream_dropped_total", stage="process") == 9
    # pipeline.stale_after_ms = 1000: a 100 ms stall is well within it (with room for a loaded
    # machine's own delays), no frame is stale. On a loaded machine the stage can still fall
    # behind the burst of 20..29 and keep only the newest waiting frame (latest wins): such a
    # drop is counted, and every frame outside the burst is published, in order
    got, reg = await _stalled_stream("auto", stale_after_us=1_000_000)
    assert reg.get("vststream_stale_dropped_total") == 0
    assert got == sorted(got)
    assert set(range(20)) | set(range(29, 40)) <= set(got)
    assert len(got) + reg.get("vststream_dropped_total", stage="process") == 40
    # from frame 10 on, the capture clock is 5 s behind for good, the frames come one at a time:
    # nothing newer is ever waiting, so none is dropped. 25 ms apart, so that "one at a time" holds
    # on a slow, shared machine too (4 ms apart, a loop held up 4 ms once had two frames waiting,
    # and dropped the older as it should)
    out = Collect()
    reg = Registry()
    pipe = Pipeline(
        sources=[SourceSlot(url="list://a", factory=lambda: LaggingSource(
            100, lambda i: 5_000_000 if i >= 10 else 0, lambda i: 0.025))],
        routes=[Route(sources=(0,), processor=EchoProcessor(SKEL))], publishers=[out], metrics=reg,
        restart_sources=False,
    )
    await _run(pipe, 0.8)
    frames = [f.frame for f in out.frames]
    assert len(frames) > 20 and frames == list(range(len(frames)))
    assert reg.get("vststream_stale_dropped_total") == 0


def test_stale_has_a_resume_level_and_a_jumped_capture_clock_is_followed_after_a_second() -> None:
    pipe = Pipeline(
        sources=[SourceSlot(url="list://a", factory=lambda: ListSource([]))],
        routes=[Route(sources=(0,), processor=EchoProcessor(SKEL))], publishers=[], metrics=Registry(),
    )

    def frame(lag_us: int) -> MarkerFrame:
        return MarkerFrame.create(np.zeros((1, 3)), t_capture_us=now_us() - lag_us)

    assert not pipe._stale(0, frame(0))
    assert pipe._stale(0, frame(5_000_000))
    time.sleep(1.05)
    assert not pipe._stale(0, frame(5_000_000))  # a jump, not a backlog: the new lag is the usual one
    assert not pipe._stale(0, frame(5_000_000))
    assert pipe._stale(0, frame(5_100_000))
    # while draining, "fresh" is within STALE_RESUME_US; after that, up to STALE_AFTER_US again
    assert pipe._stale(0, frame(5_010_000))
    assert not pipe._stale(0, frame(5_002_000))
    assert not pipe._stale(0, frame(5_010_000))


def test_the_daemon_gives_its_pipeline_the_configured_stale_threshold() -> None:
    from vststream import config
    from vststream.daemon import Daemon

    def build(environ: dict[str, str]) -> Pipeline:
        cfg = config.build(environ=environ, cli={"": {"sources": ["udp://127.0.0.1:0"]}})
        daemon = Daemon(cfg, processor_factory=lambda subjects: EchoProcessor(SKEL))
        return daemon._build_pipeline([])

    async def both() -> tuple[int, int]:
        default, set_ = build({}), build({"VSTSTREAM_PIPELINE_STALE_AFTER_MS": "50"})
        default.shutdown_executors()
        set_.shutdown_executors()
        return default.stale_after_us, set_.stale_after_us

    assert asyncio.run(both()) == (STALE_AFTER_US, 50_000)


#: The staleness threshold of the callback streams below unless a test is about staleness: a loop
#: descheduled for more than 20 ms on a busy 2-core machine (seen in CI: 3 frames of 60) would have
#: frames judged stale and dropped, by design, where these tests check routing and order.
KEEP_STALE_US = 5_000_000


async def _udp_stream(mode: str, n: int, gap_s: float, lag_of: Callable[[int], int] = lambda i: 0, burst: range = range(0),
                      raw_taps: tuple[Callable[[MarkerFrame], None], ...] = (),
                      stale_after_us: int = KEEP_STALE_US) -> tuple[list[int], Registry, Pipeline]:
    """``n`` VSTM datagrams over loopback into a real ``UdpSource``, ``gap_s`` apart (those in
    ``burst`` sent back to back, as a socket buffer hands them over after a stall), frame i's
    capture time ``lag_of(i)`` µs before it is sent: the frame numbers published, the metrics and
    the pipeline."""
    import socket

    from vststream.sources.udp import UdpSource
    from vststream.wire import vstm

    pts = np.zeros((3, 3))

    async def send(pipe: Pipeline) -> None:
        src = pipe.slots[0].source
        assert isinstance(src, UdpSource) and src.bound is not None
        port = src.bound[1]
        await asyncio.sleep(0.05)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for i in range(n):
                if i not in burst or i == burst.start:
                    # after a burst, time for the backlog to drain (a loaded machine takes more than
                    # gap_s: a frame sent meanwhile would be newer than the burst's last one)
                    await asyncio.sleep(0.05 if burst and i == burst.stop else gap_s)
                tx.sendto(vstm.encode(pts, frame=i, t_capture_us=now_us() - lag_of(i)), ("127.0.0.1", port))

    return await _callback_stream("udp://127.0.0.1:0", send, mode, raw_taps, stale_after_us)


async def _callback_stream(url: str, send: Callable[[Pipeline], Awaitable[None]], mode: str = "inline",
                           raw_taps: tuple[Callable[[MarkerFrame], None], ...] = (),
                           stale_after_us: int = KEEP_STALE_US) -> tuple[list[int], Registry, Pipeline]:
    """A real source from ``url`` (``open_source``) in a pipeline with the echo processor while
    ``send(pipe)`` feeds it: the frame numbers published, the metrics and the pipeline."""
    from vststream.sources.registry import open_source

    out = Collect()
    reg = Registry()
    pipe = Pipeline(
        sources=[SourceSlot(url=url, factory=lambda: open_source(url))],
        routes=[Route(sources=(0,), processor=EchoProcessor(SKEL))], publishers=[out], metrics=reg,
        restart_sources=False, processing=mode, raw_taps=raw_taps, stale_after_us=stale_after_us,
    )
    # "auto": an echo frame is cheap, but on a loaded machine its worker thread can wake more than
    # the 10 ms budget late, and the route would stay in the worker; these tests are about the
    # paths a cheap frame takes, not about the budget
    pipe.inline_budget_us = 100_000
    await _run(pipe, 0.2, during=lambda: send(pipe))
    return [f.frame for f in out.frames], reg, pipe


async def test_udp_frames_are_processed_in_the_receive_callback_in_order() -> None:
    """With nothing in flight, a datagram's frame is labeled and published from the source's
    receive callback (no channel hand-overs); every frame, in order, with its stages stamped."""
    got, reg, pipe = await _udp_stream("inline", 60, 0.003)
    assert got == list(range(60))
    assert pipe.frames_direct == 60 and reg.get("vststream_frames_direct_total") == 60
    assert reg.get("vststream_frames_inline_total") == 60
    assert reg.get("vststream_frames_in_total", source="udp://127.0.0.1:0") == 60
    # "auto" starts in the worker (a boot would be slow) and comes to the loop after a cheap frame
    # (10 ms apart on the worker routes: a worker thread woken late must not see a third frame
    # queued, which latest-wins would drop)
    got, reg, pipe = await _udp_stream("auto", 60, 0.01)
    assert got == list(range(60))
    assert 55 <= pipe.frames_direct < 60
    # a worker-only route never runs a frame in the callback
    got, reg, pipe = await _udp_stream("thread", 30, 0.01)
    assert got == list(range(30)) and pipe.frames_direct == 0


async def test_udp_backlog_is_drained_as_before_each_frame_judged_stale_once() -> None:
    """Frames 20..29 arrive at once, 100 ms late: the first is found stale in the callback and
    queued, the rest wait in the socket and the channel; each with a newer one behind it is
    dropped, 29 is processed, and no frame's staleness is judged twice."""
    from collections import Counter

    judged: Counter[int] = Counter()
    orig = Pipeline._stale

    def counting(self: Pipeline, r_i: int, frame: MarkerFrame) -> bool:
        judged[frame.frame] += 1
        return orig(self, r_i, frame)

    for mode in ("inline", "auto"):
        judged.clear()
        Pipeline._stale = counting  # type: ignore[method-assign]
        try:
            got, reg, pipe = await _udp_stream(mode, 40, 0.003, lambda i: 100_000 if 20 <= i < 30 else 0, range(20, 30),
                                               stale_after_us=STALE_AFTER_US)
        finally:
            Pipeline._stale = orig  # type: ignore[method-assign]
        assert set(got) == set(range(40)) - set(range(20, 29)), mode
        assert reg.get("vststream_stale_dropped_total") == 9, mode
        assert max(judged.values()) == 1, (mode, judged)
        assert pipe.frames_direct >= 25, mode  # the fresh frames before and after the burst


async def test_a_failing_raw_tap_costs_no_frame_on_either_path() -> None:
    """A raw tap that raises (a recording that cannot write) is logged and counted; the frame is
    still processed, through the channels (a list source) and from the UDP callback alike."""
    calls: list[int] = []

    def bad_tap(frame: MarkerFrame) -> None:
        calls.append(frame.frame)
        raise OSError("disk full")

    out = Collect()
    pipe = Pipeline(
        sources=[SourceSlot(url="list://a", factory=lambda: ListSource(_frames(20), gap_s=0.01))],
        routes=[Route(sources=(0,), processor=EchoProcessor(SKEL))], publishers=[out], metrics=Registry(),
        restart_sources=False, raw_taps=[bad_tap], stale_after_us=KEEP_STALE_US,
    )
    await _run(pipe, 0.5)
    assert [f.frame for f in out.frames] == list(range(20)) and pipe.tap_errors == 20
    assert pipe.slots[0].restarts == 0  # the source was not reopened
    calls.clear()
    got, _reg, pipe = await _udp_stream("inline", 30, 0.003, raw_taps=(bad_tap,))
    assert got == list(range(30)) and pipe.frames_direct == 30
    assert calls == list(range(30)) and pipe.tap_errors == 30


async def test_serial_and_can_frames_are_processed_in_their_callback() -> None:
    """A serial device (a real pseudo-terminal) and a CAN bus (python-can's virtual interface)
    hand a frame to the pipeline in their loop callback as UDP does, when it is the only one that
    arrived and nothing is queued: every frame published in order, most of them directly; a
    route on the worker thread takes none that way."""
    import os
    import pty
    import tty

    import can

    from vststream.wire import can_frames, serial_stream, vstm

    pts = np.arange(9, dtype=np.float64).reshape(3, 3)
    master, slave = pty.openpty()
    tty.setraw(slave)
    dev = os.ttyname(slave)
    os.close(slave)

    async def serial_send(_pipe: Pipeline) -> None:
        await asyncio.sleep(0.1)
        for i in range(40):
            os.write(master, serial_stream.encode_serial(vstm.encode(pts, frame=i, t_capture_us=now_us())))
            await asyncio.sleep(0.012)  # one frame at a time, on a slow machine too

    try:
        for mode in ("inline", "thread"):
            got, _reg, pipe = await _callback_stream(f"serial://{dev}?baud=921600", serial_send, mode)
            assert got == list(range(40)), (mode, got)
            if mode == "inline":
                assert pipe.frames_direct >= 30, pipe.frames_direct
            else:
                assert pipe.frames_direct == 0
    finally:
        os.close(master)

    channel = f"direct-{os.getpid()}"

    async def can_send(_pipe: Pipeline) -> None:
        tx = can.Bus(interface="virtual", channel=channel)
        try:
            await asyncio.sleep(0.1)
            for i in range(40):
                for aid, data in can_frames.encode_can(pts, frame=i, t_capture_us=now_us()):
                    tx.send(can.Message(arbitration_id=aid, data=data, is_extended_id=True))
                await asyncio.sleep(0.012)  # one frame at a time, on a slow machine too
        finally:
            tx.shutdown()

    got, _reg, pipe = await _callback_stream(f"can://virtual/{channel}", can_send)
    assert got == list(range(40)), got
    assert pipe.frames_direct >= 30, pipe.frames_direct
