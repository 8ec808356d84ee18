"""Label + solve in a child process: round trip, topology, per-frame errors, a child that dies."""

from __future__ import annotations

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
