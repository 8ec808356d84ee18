"""vststream.geometry.rigid_fit: weighted Kabsch/Horn."""

from __future__ import annotations

import numpy as np

from vststream.geometry.rigid_fit import rigid_fit
from vststream.geometry.rotations import helical_to_matrix

RNG = np.random.default_rng(11)


def _pose() -> tuple[np.ndarray, np.ndarray]:
    v = RNG.normal(size=3)
    v *= RNG.uniform(0, np.pi) / np.linalg.norm(v)
    return helical_to_matrix(v), RNG.normal(0, 500, 3)


def test_recovers_an_exact_pose() -> None:
    for _ in range(50):
        r, t = _pose()
        local = RNG.normal(0, 100, (6, 3))
        fit = rigid_fit(local, local @ r.T + t)
        assert fit.ok and fit.n_used == 6
        np.testing.assert_allclose(fit.local2world_R, r, atol=1e-9)
        np.testing.assert_allclose(fit.local2world_t, t, atol=1e-6)
        assert fit.rms_mm < 1e-6


def test_never_returns_a_reflection() -> None:
    local = RNG.normal(0, 100, (5, 3))
    mirrored = local * np.array([1.0, 1.0, -1.0])  # best orthogonal map is a reflection
    fit = rigid_fit(local, mirrored)
    assert fit.ok
    np.testing.assert_allclose(np.linalg.det(fit.local2world_R), 1.0, atol=1e-12)


def test_weights_and_missing_points() -> None:
    r, t = _pose()
    local = RNG.normal(0, 100, (6, 3))
    world = local @ r.T + t
    world[5] += [0.0, 0.0, 80.0]  # an outlier with weight 0 is ignored
    world[4] = np.nan  # a missing point is ignored
    fit = rigid_fit(local, world, [1, 1, 1, 1, 1, 0])
    assert fit.ok and fit.n_used == 4
    np.testing.assert_allclose(fit.local2world_R, r, atol=1e-9)
    assert np.isnan(fit.residuals[4]) and np.isnan(fit.residuals[5])
    # with weight the outlier pulls the fit: residuals grow, weights matter
    pulled = rigid_fit(local[[0, 1, 2, 3, 5]], world[[0, 1, 2, 3, 5]], [1, 1, 1, 1, 5])
    light = rigid_fit(local[[0, 1, 2, 3, 5]], world[[0, 1, 2, 3, 5]], [1, 1, 1, 1, 0.01])
    assert pulled.residuals[4] < light.residuals[4]


def test_underdetermined_fits_say_so() -> None:
    local = RNG.normal(0, 100, (2, 3))
    assert not rigid_fit(local, local).ok
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    assert not rigid_fit(line, line + 10.0).ok
