"""The labeler's rate follows the stream's (``vststream.labeling.rate``): measured from capture times."""

from __future__ import annotations

import numpy as np
import pytest

from vststream.kinematics import compile as compile_model
from vststream.labeling.processor import FrameProcessor
from vststream.labeling.rate import EVERY, RateEstimator
from vststream.sim import Simulator, preset
from vststream.template import load_demo


def _feed(est: RateEstimator, frames: list[int], times: list[int]) -> list[float]:
    out = []
    for f, t in zip(frames, times, strict=True):
        r = est.observe(f, t)
        if r is not None:
            out.append(r)
    return out


def test_a_1000_hz_stream_is_measured_after_a_few_frames() -> None:
    est = RateEstimator(240.0)
    changes = _feed(est, list(range(100, 140)), [10_000_000 + 1000 * i for i in range(40)])
    assert changes == [pytest.approx(1000.0)]
    assert est.rate_hz == pytest.approx(1000.0)


def test_jitter_and_dropped_frames_do_not_move_a_steady_rate() -> None:
    rng = np.random.default_rng(3)
    frames = np.cumsum(rng.choice([1, 1, 1, 1, 2, 3], 2000))  # some frames dropped
    times = (1e9 + frames * (1e6 / 240.0) + rng.normal(0, 300.0, frames.size)).astype(np.int64)  # 0.3 ms jitter
    est = RateEstimator(240.0)
    assert _feed(est, frames.tolist(), times.tolist()) == []


def test_no_capture_time_clock_steps_and_wraps_give_no_estimate() -> None:
    est = RateEstimator(240.0)
    assert _feed(est, list(range(200)), [0] * 200) == []  # no capture time
    assert _feed(est, list(range(200)), [5_000_000] * 200) == []  # a clock that does not advance
    # frame numbers that jump (a wrap, a restarted device) or go back
    assert _feed(est, [0, 50, 10, 2**32 - 1, 3] * 40, [1000 * i for i in range(1, 201)]) == []


def test_a_changed_rate_is_followed_and_small_drifts_are_not() -> None:
    est = RateEstimator(240.0)
    n = 200
    t = [1_000_000 + round(i * 1e6 / 242.0) for i in range(n)]  # within the tolerance of 240
    assert _feed(est, list(range(n)), t) == []
    t2 = [t[-1] + round(i * 1e6 / 120.0) for i in range(1, n)]
    changes = _feed(est, list(range(n, 2 * n - 1)), t2)
    assert changes and changes[-1] == pytest.approx(120.0, rel=1e-3)
    # the change takes at most the window's majority: the first change comes within 64 + EVERY periods
    assert len(changes) <= 2


def test_the_processor_follows_the_stream_and_a_given_rate_is_kept() -> None:
    skel = compile_model(load_demo())
    sim = Simulator(skel, preset("target", frames=300, seed=2).replace(rate_hz=1000.0))
    frames = [sim.frame(i).to_marker_frame() for i in range(300)]
    follow = FrameProcessor([("Demo", skel)])
    fixed = FrameProcessor([("Demo", skel)], rate_hz=240.0)
    assert follow.rate_hz == 240.0
    for i, f in enumerate(frames):
        follow.process(f)
        fixed.process(f)
        if i == EVERY + 1:
            assert follow.rate_hz == pytest.approx(1000.0, rel=1e-3)
    assert follow.rate_hz == pytest.approx(1000.0, rel=1e-3)
    assert fixed.rate_hz == 240.0
    assert follow.stats["boots"] >= 1 and follow.stats["errors"] == 0
