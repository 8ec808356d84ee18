"""``compile(..., lock_prior_sd_rad=...)``: T locks read as a strong prior instead of a hard lock.

Why it exists (docs/calibration.md, "Walking with a static calibration"): RoboSM locks both
clavicles to a rotation about the thorax z axis (``T="0 0 *"``); in ANTO_M's walking trial the
arms cannot be fitted with the locks held hard, whatever the geometry. These tests check the
option on the real RoboSM file with the product solver.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import shared_data
from vststream.kinematics import compile, forward
from vststream.kinematics.compile import soften_locks
from vststream.kinematics.tree import Skeleton
from vststream.solving import Solver
from vststream.template import TemplateModel, load


def _robo() -> TemplateModel:
    return load(shared_data("vst/cadop-pyCGM/RoboSM.vsk"))


def test_default_keeps_hard_locks_and_soft_locks_become_a_prior() -> None:
    model = _robo()
    hard = compile(model)
    same = compile(model, None, lock_prior_sd_rad=None)
    soft = compile(model, lock_prior_sd_rad=0.1)
    assert (hard.dof_locked == same.dof_locked).all() and np.array_equal(hard.covariance, same.covariance)
    locked = hard.dof_locked.astype(bool)
    assert locked.sum() == 6  # both clavicles (x, y) and both feet (x)
    assert not soft.dof_locked.any()
    idx = np.flatnonzero(locked)
    assert np.allclose(np.diag(soft.covariance)[idx], 0.01)
    off = soft.covariance[idx].copy()
    off[np.arange(idx.size), idx] = 0.0
    assert not off.any()  # no correlation with the other entries
    assert np.allclose(soft.mean[idx], hard.dof_lock_value[idx])
    free = np.flatnonzero(~locked)
    assert np.array_equal(soft.covariance[np.ix_(free, free)], hard.covariance[np.ix_(free, free)])
    assert np.array_equal(soft.mean[free], hard.mean[free])
    assert np.array_equal(soft.marker_local, hard.marker_local) and np.array_equal(soft.pre_t, hard.pre_t)
    # translations of Free joints are not locked in RoboSM: sd_mm changes nothing more
    both = compile(model, lock_prior_sd_rad=0.1, lock_prior_sd_mm=5.0)
    assert np.array_equal(both.covariance, soft.covariance)
    assert soften_locks(hard, None, None) is hard


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_sd_is_refused(bad: float) -> None:
    with pytest.raises(ValueError, match="lock_prior_sd"):
        compile(_robo(), lock_prior_sd_rad=bad)


def _arm_residual(skel_fit: Skeleton, markers: np.ndarray, q0: np.ndarray, names: list[str]) -> dict[str, float]:
    s = Solver(skel_fit, max_iterations=50, hold_sd_rad=None)
    r = s.fit(markers, q0)
    return {n: float(r.residuals[names.index(n)]) for n in ("LSHO", "LELB", "LWRA", "LWRB", "LFIN")}


def test_soft_clavicle_lock_follows_an_elevated_shoulder_hard_lock_cannot() -> None:
    model = _robo()
    hard = compile(model)
    soft = compile(model, lock_prior_sd_rad=0.1)
    names = list(hard.marker_names)
    q = np.where(np.isfinite(hard.mean), hard.mean, 0.0).copy()
    c0 = int(hard.dof_start[hard.segment_index("LeftClavicle")])
    q_true = q.copy()
    q_true[c0] = 0.15  # the left shoulder raised 0.15 rad about the clavicle's x axis: beyond the lock
    markers = forward(soft, q_true).markers[0]
    res_hard = _arm_residual(hard, markers, q, names)
    res_soft = _arm_residual(soft, markers, q, names)
    assert max(res_hard.values()) > 5.0, res_hard
    assert max(res_soft.values()) < 0.5, res_soft
    # where the data agree with the lock, the prior does not bias the fit
    at_lock = forward(hard, q).markers[0]
    r = Solver(soft, max_iterations=50, hold_sd_rad=None).fit(at_lock, q)
    assert float(np.nanmax(r.residuals)) < 1e-3
    assert abs(float(r.q[c0])) < 1e-4 and abs(float(r.q[c0 + 1])) < 1e-4
