"""The fit on real calibrated subjects (cadop-pyCGM static trials) and on the bundled demo model
driven by the simulator (labels known, so this checks the solver alone)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import shared_data
from vststream.geometry.rotations import matrix_to_helical
from vststream.kinematics import Skeleton, compile, forward
from vststream.sim import SimFrame, Simulator, preset
from vststream.solving import Solver
from vststream.template import load, load_demo

PAIRS = [("59993_Frame_SM", "59993_Frame_Static"), ("RoboSM", "RoboStatic"), ("Sample_SM", "Sample_Static")]


@pytest.mark.parametrize(("vsk", "trial"), PAIRS)
def test_calibrated_subject_fits_its_static_trial(vsk: str, trial: str) -> None:
    from vststream.sources.c3d import read_c3d

    skel = compile(load(shared_data(f"vst/cadop-pyCGM/{vsk}.vsk")))
    tr = read_c3d(shared_data(f"c3d/cadop-pyCGM/{trial}.c3d"))
    cols = [tr.labels.index(n) if n in tr.labels else -1 for n in skel.marker_names]
    assert min(cols) >= 0, "every model marker is in the trial"
    solver = Solver(skel, max_iterations=10)
    q = None
    medians = []
    for f in range(0, tr.n_frames, max(1, tr.n_frames // 20)):
        obs = tr.points[f][cols]
        if q is None:  # boot: rigid root fit, then a long solve from the neutral pose
            q = solver.fit(obs, solver.fit_root_rigid(obs), iterations=60).q
        res = solver.fit(obs, q)
        q = res.q
        assert np.all(np.isfinite(res.seg2world_t))
        medians.append(float(np.nanmedian(res.residuals)))
    # issue 4 target: median marker residual <= 10 mm (a wrong joint composition gives centimetres)
    assert float(np.median(medians)) <= 10.0, medians
    # the published segment poses reproduce the model markers
    np.testing.assert_allclose(forward(skel, res.q).markers[0], res.model_markers, atol=1e-9)


def _labeled(frame: SimFrame, skel: Skeleton, subject: int = 0) -> np.ndarray:
    obs = np.full((skel.n_markers, 3), np.nan)
    sel = frame.point_subject == subject
    obs[frame.point_marker[sel]] = frame.points[sel]
    return obs


def test_demo_model_simulated_walk_at_the_noise_floor() -> None:
    skel = compile(load_demo())
    sim = Simulator(skel, preset("target", frames=720, ghosts=0, ghosts_near=0, seed=2))
    solver = Solver(skel, max_iterations=1)
    frames = list(sim.frames())
    obs0 = _labeled(frames[0], skel)
    q = solver.fit(obs0, solver.fit_root_rigid(obs0), iterations=30).q
    vis_sq, ori, n_vis = [], [], []
    for i, f in enumerate(frames):
        obs = _labeled(f, skel)
        res = solver.fit(obs, q)
        q = res.q
        assert np.all(np.isfinite(res.q))
        if i < 10:
            continue
        truth = f.subjects[0]
        seen = np.isfinite(obs[:, 0])
        vis_sq.append(np.mean(np.sum((res.model_markers[seen] - truth.markers[seen]) ** 2, axis=1)))
        n_vis.append(int(seen.sum()))
        d = np.einsum("sji,sjk->sik", res.seg2world_R, truth.seg2world_R)
        err = np.degrees(np.linalg.norm(matrix_to_helical(d), axis=1))
        ori.extend(err[~res.occluded])
    n_free = int((~skel.dof_locked).sum())
    floor = float(np.sqrt(3.0) * 1.0 * np.sqrt(n_free / (3.0 * np.mean(n_vis))))
    rms = float(np.sqrt(np.mean(vis_sq)))
    # issue 4 targets for the fit (seen markers): RMS vs truth <= 1.3x the noise floor, mean
    # segment orientation error <= 1 degree over the segments the markers determine (a flagged
    # segment's pose is a prediction; benchmarks/bench_solver.py prints the all-segment figure)
    assert rms <= 1.3 * floor, (rms, floor)
    assert float(np.mean(ori)) <= 1.0
