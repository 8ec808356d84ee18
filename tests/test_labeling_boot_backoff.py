"""A cloud the model cannot boot on (another person, the wrong subject file, ghosts only) must not
cost a full boot every 20 ms for ever: failed attempts space out (doubling to 0.25 s), and a subject
that then appears is still labeled within 0.5 s."""

from __future__ import annotations

import numpy as np

from vststream.frames import MarkerFrame
from vststream.kinematics import compile as compile_model
from vststream.labeling.processor import FrameProcessor
from vststream.labeling.score import wanted_points
from vststream.sim import SimConfig, Simulator
from vststream.template import load_demo

RATE_HZ = 240.0


def test_failed_boots_back_off_and_a_subject_arriving_later_is_still_labeled() -> None:
    skel = compile_model(load_demo())
    proc = FrameProcessor([("Demo", skel)], rate_hz=RATE_HZ)
    rng = np.random.default_rng(5)
    n_junk = 240  # 1 s of 40 points that are nobody
    for i in range(n_junk):
        pts = rng.uniform([-1500.0, -1500.0, 0.0], [1500.0, 1500.0, 1800.0], (40, 3))
        proc.process(MarkerFrame(points=pts, frame=i, t_capture_us=round(i * 1e6 / RATE_HZ)))
    attempts = proc.stats["boot_attempts"]
    assert proc.stats["boots"] == 0
    # every 20 ms would be 48 attempts; doubling from 20 ms to 250 ms gives about 8 in the second
    assert 3 <= attempts <= 12, attempts
    sim = Simulator(skel, SimConfig(scenario="walk", rate_hz=RATE_HZ, noise_mm=1.0, occlusion=0.0, ghosts=2, seed=3))
    labeled_at = None
    for k in range(240):
        f = sim.frame(k)
        mf = f.to_marker_frame()
        proc.process(MarkerFrame(points=mf.points, frame=n_junk + k, t_capture_us=round((n_junk + k) * 1e6 / RATE_HZ)))
        want = wanted_points(f.point_subject, f.point_marker, 0, skel.n_markers)
        got = proc.last_labels[0]
        if labeled_at is None and np.mean(got[want >= 0] == want[want >= 0]) >= 0.9:
            labeled_at = k
    assert labeled_at is not None and labeled_at <= 0.5 * RATE_HZ, labeled_at
