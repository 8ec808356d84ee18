"""The labeler's compiled kernels give exactly the numpy reference's results.

``assign`` (numba build + finish around scipy's assignment), ``Predictor`` (predict / update) and
``prediction_sigma`` are run with both backends on random but structured inputs (clustered
points so that gates overlap and ambiguity is frequent, gaps, frozen entries, rotation wraps)
and compared bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from tests.skeletons import full_body
from vststream.kinematics import Skeleton, forward
from vststream.labeling.assign import CHI2_3_999, _build_numba, _finish_numba, _finish_numpy, assign
from vststream.labeling.predict import MAX_GAP_FRAMES, Predictor, prediction_sigma


def _demo() -> Skeleton:
    from vststream.kinematics import compile as compile_model
    from vststream.template import load_demo

    return compile_model(load_demo())


@pytest.fixture(scope="module", params=["full_body", "demo"])
def skel(request: pytest.FixtureRequest) -> Skeleton:
    return full_body() if request.param == "full_body" else _demo()


@pytest.mark.parametrize("seed", range(40))
def test_assign_numba_equals_numpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    r = int(rng.integers(1, 60))
    n = int(rng.integers(0, 90))
    pred = rng.uniform(-200.0, 200.0, (r, 3))
    # points near predictions (some of them, with duplicates and near-swaps) plus ghosts
    near = pred[rng.integers(0, r, n)] + rng.normal(0.0, rng.uniform(0.5, 15.0), (n, 3))
    pts = np.where(rng.random((n, 1)) < 0.8, near, rng.uniform(-250.0, 250.0, (n, 3)))
    if n > 3:
        pts[1] = pts[0]
    sig = rng.uniform(1.0, 12.0, r)
    avail = rng.random(n) < 0.85 if seed % 2 else None
    ratio = [0.0, 4.0, 1.5][seed % 3]
    floor = [1e-3, 1.0][seed % 2]
    a = assign(pred, sig, pts, available=avail, ratio=ratio, floor=floor)
    b = assign(pred, sig, pts, available=avail, ratio=ratio, floor=floor, backend="numpy")
    np.testing.assert_array_equal(a.col, b.col)
    # the distance build multiplies by 1/sigma² (numba) where numpy divides: last-bit differences
    np.testing.assert_allclose(a.d2, b.d2, rtol=1e-14, atol=0.0)
    np.testing.assert_array_equal(a.ambiguous, b.ambiguous)
    # the finishing step alone (pairs inside the gate, ambiguity) is bit-identical on one cost matrix
    cand = np.arange(n, dtype=np.int64) if avail is None else np.flatnonzero(avail).astype(np.int64)
    if cand.size:
        _, rows, cols, cost = _build_numba(pred, sig, pts, cand, CHI2_3_999)
        if rows.size:
            ri, ci = linear_sum_assignment(cost)
            fa = _finish_numba(cost, ri, ci, rows, cols, cand, r, CHI2_3_999, ratio, floor)
            fb = _finish_numpy(cost, ri, ci, rows, cols, cand, r, CHI2_3_999, ratio, floor)
            for u, v in zip(fa, fb, strict=True):
                np.testing.assert_array_equal(u, v)


def test_assign_cases_cover_ambiguity_and_labels() -> None:
    labeled = 0
    ambiguous = 0
    for seed in range(40):
        rng = np.random.default_rng(1000 + seed)
        pred = rng.uniform(-100.0, 100.0, (30, 3))
        pts = pred[rng.integers(0, 30, 40)] + rng.normal(0.0, 4.0, (40, 3))
        a = assign(pred, np.full(30, 5.0), pts)
        b = assign(pred, np.full(30, 5.0), pts, backend="numpy")
        np.testing.assert_array_equal(a.col, b.col)
        np.testing.assert_array_equal(a.ambiguous, b.ambiguous)
        labeled += int((a.col >= 0).sum())
        ambiguous += int(a.ambiguous.sum())
    assert labeled > 0 and ambiguous > 0


def test_prediction_sigma_numba_equals_numpy() -> None:
    rng = np.random.default_rng(3)
    base = rng.uniform(0.5, 5.0, 50)
    miss = rng.integers(0, 10**4, 50)
    kw = {"sigma_pred_mm": 6.0, "growth_mm": 3.0, "cap_mm": 40.0}
    a = prediction_sigma(base, miss, **kw)
    b = prediction_sigma(base, miss, backend="numpy", **kw)
    np.testing.assert_array_equal(a, b)
    assert a.max() > np.sqrt(base**2 + 6.0**2).min()


def test_predictor_numba_equals_numpy(skel: Skeleton) -> None:
    rng = np.random.default_rng(7)
    pa = Predictor(skel, alpha=0.7)
    pb = Predictor(skel, alpha=0.7, backend="numpy")
    q = skel.zero_state()
    q = np.where(np.isfinite(q), q, 0.0)
    x = forward(skel, q).markers[0]
    pa.reset(q, x)
    pb.reset(q, x)
    trips = 0
    for k in range(200):
        gap = int(rng.choice([1, 1, 1, 2, 3, MAX_GAP_FRAMES + 1])) if k % 5 else 1
        step = rng.normal(0.0, 0.05, skel.n_dof)
        if k % 17 == 0:
            step[rng.integers(0, skel.n_dof)] += 2.0  # a rotation wrap / jump: not extrapolated
            trips += 1
        q = q + step
        x = forward(skel, q).markers[0] + rng.normal(0.0, 1.0, (skel.n_markers, 3))
        fd = rng.random(skel.n_dof) < 0.2 if k % 3 else None
        fm = rng.random(skel.n_markers) < 0.2 if k % 4 else None
        pa.update(q, x, gap=gap, frozen_dofs=fd, frozen_markers=fm)
        pb.update(q, x, gap=gap, frozen_dofs=fd, frozen_markers=fm)
        for g in (0, 1, gap):
            a = pa.predict(g)
            b = pb.predict(g)
            np.testing.assert_array_equal(a.q, b.q)
            np.testing.assert_array_equal(a.markers, b.markers)
    assert trips > 0
    with pytest.raises(ValueError):
        Predictor(skel, backend="fortran")
