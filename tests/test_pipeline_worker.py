"""Label + solve in a child process: round trip, topology, per-frame errors, a child that dies."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from tests.e2e.helpers import demo_skeleton, echo_factory, failing_factory
from vststream.frames import MarkerFrame
from vststream.pipeline.worker import ProcessorFailed, RemoteProcessor

SKEL = demo_skeleton()


def _frame(i: int) -> MarkerFrame:
    return MarkerFrame.create(np.zeros((4, 3)) + i, frame=i, t_capture_us=1000 + i)


def test_round_trip_and_topology() -> None:
    rp = RemoteProcessor(echo_factory, SKEL)
    try:
        pose = rp.process(_frame(5))
        assert pose.frame == 5 and pose.t_capture_us == 1005 and pose.subjects[0].name == "Demo"
        topo = rp.topology()
        assert topo[0].name == "Demo" and topo[0].segments[0][1] is None
    finally:
        rp.close()


def test_errors_come_back_and_a_dead_child_is_restarted() -> None:
    rp = RemoteProcessor(failing_factory, SKEL)
    try:
        assert rp.process(_frame(2)).frame == 2
        with pytest.raises(ProcessorFailed, match="odd frame 3"):
            rp.process(_frame(3))
        with pytest.raises(ProcessorFailed, match="died"):
            rp.process(_frame(13))
        assert rp.process(_frame(4)).frame == 4
        assert rp.restarts == 1
    finally:
        rp.close()


async def test_asyncio_path_answers_in_order_fails_frames_of_a_dead_child_and_restarts_it() -> None:
    rp = RemoteProcessor(failing_factory, SKEL)
    try:
        pose, t0, t1 = await asyncio.wait_for(rp.submit(_frame(2)), 10)
        assert pose.frame == 2 and 0 < t0 <= t1
        with pytest.raises(ProcessorFailed, match="odd frame 3"):
            await asyncio.wait_for(rp.submit(_frame(3)), 10)
        with pytest.raises(RuntimeError, match="acall"):
            rp.process(_frame(4))  # the loop reads the pipe now: no blocking round trip beside it
        futs = [rp.submit(_frame(i)) for i in (4, 6, 8)]
        assert [(await asyncio.wait_for(f, 10))[0].frame for f in futs] == [4, 6, 8]
        with pytest.raises(ProcessorFailed, match="died"):
            await asyncio.wait_for(rp.submit(_frame(13)), 10)
        with pytest.raises(ProcessorFailed, match="restarting"):
            await rp.submit(_frame(4))
        for _ in range(1200):
            if rp._conn is not None:
                break
            await asyncio.sleep(0.05)
        pose, _, _ = await asyncio.wait_for(rp.submit(_frame(4)), 10)
        assert pose.frame == 4 and rp.restarts == 1
    finally:
        rp.detach_loop()
        rp.close()


async def test_pipeline_remote_mode_stamps_the_hand_overs() -> None:
    from tests.test_pipeline_runner import Collect, ListSource, _frames
    from vststream.metrics import Registry
    from vststream.pipeline.runner import Pipeline, Route, SourceSlot

    rp = RemoteProcessor(echo_factory, SKEL)
    out = Collect()
    reg = Registry()
    pipe = Pipeline(
        sources=[SourceSlot(url="list://a", factory=lambda: ListSource(_frames(30), gap_s=0.005))],
        routes=[Route(sources=(0,), processor=rp)], publishers=[out], metrics=reg, restart_sources=False,
        processing="remote",
    )
    try:
        await pipe.open_sources()
        async with asyncio.TaskGroup() as tg:
            tasks = pipe.start(tg)
            await asyncio.sleep(1.5)
            pipe.stop_sources()
            await asyncio.wait(tasks, timeout=2)
        await pipe.close_sources()
    finally:
        rp.detach_loop()
        rp.close()
    got = [f.frame for f in out.frames]
    assert got == sorted(got) and got[-1] == 29
    assert len(got) + reg.get("vststream_dropped_total", stage="process") == 30
    assert all({"dispatch", "return", "total"} <= set(f.latency_us) for f in out.frames)
