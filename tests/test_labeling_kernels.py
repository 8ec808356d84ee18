"""The labeler's compiled kernels give exactly the numpy reference's results.

``assign`` (numba build + finish around scipy's assignment), ``Predictor`` (predict / update) and
``prediction_sigma`` are run with both backends on random but structured inputs (clustered
points so that gates overlap and ambiguity is frequent, gaps, frozen entries, rotation wraps)
and compared bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from tests.skeletons import full_body
from vststream.kinematics import Skeleton, forward
from vststream.labeling.assign import CHI2_3_999, _build_numba, _finish_numba, _finish_numpy, assign
from vststream.labeling.kernels import (
    nb_all_finite,
    nb_any,
    nb_bad_residuals,
    nb_chain_groups,
    nb_claim,
    nb_count_false,
    nb_finite_rows,
    nb_group_selection,
    nb_lone_labels,
    nb_mirrored,
    nb_observed,
    nb_pairwise_sum,
    nb_pose_markers,
    nb_prior_dev2,
    nb_reacquired,
    nb_reject_limit,
    nb_rigid_check,
    nb_rigid_consistency,
    nb_round1_free,
    nb_round1_rows,
    nb_round2_sigma,
    nb_round2_split,
    nb_same_labels,
    nb_swap_due,
    nb_tight_sigma,
    nb_unclaimed_rows,
    nb_update_state,
    nb_valid_points,
    pose_markers_numpy,
    rigid_check_numpy,
    rigid_consistency_numpy,
    round1_rows_numpy,
    update_state_numpy,
)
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


# -- labeler bookkeeping kernels against their numpy references ------------------------------------


def test_pairwise_sum_matches_numpy_mean() -> None:
    rng = np.random.default_rng(11)
    for n in [*range(1, 300), 513, 1000, 4099, 70001]:
        a = rng.random(n) * rng.uniform(1.0, 1000.0)
        assert nb_pairwise_sum(a, 0, n) / n == np.mean(a)


def test_prior_dev2_matches_the_numpy_wrap_and_sum() -> None:
    """``chains.prior_cost``'s sum was ``np.sum(dev * dev / var)`` with dev = np.angle(np.exp(1j·x)):
    the kernel gives it, turns past ±π and many turns included. Bit for bit with the wrap computed
    by the C library's atan2(sin x, cos x), which the kernel calls, in numpy's pairwise order. numpy's
    own wrap differs from the C library's by an ulp now and then on some CPUs (3 of these 36 sums on
    an AMD EPYC VM with AVX-512, where numpy has SIMD sin and cos): within 1e-14 of those."""
    rng = np.random.default_rng(12)
    for n in [1, 2, 3, 7, 8, 9, 15, 16, 17, 40, 129, 300]:
        for scale in (0.5, 3.0, 40.0):
            q = rng.normal(0.0, scale, n + 5)
            idx = rng.permutation(n + 5)[:n].astype(np.int64)
            mean = rng.normal(0.0, 1.0, n)
            var = rng.uniform(0.01, 2.0, n)
            got = nb_prior_dev2(q, idx, mean, var)
            dev_c = np.array([math.atan2(math.sin(x), math.cos(x)) for x in q[idx] - mean])
            assert got == float(np.sum(dev_c * dev_c / var))
            dev = np.angle(np.exp(1j * (q[idx] - mean)))
            assert got == pytest.approx(float(np.sum(dev * dev / var)), rel=1e-14, abs=0.0)
    assert nb_prior_dev2(np.zeros(3), np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0)) == 0.0


def _state(skel: Skeleton, rng: np.random.Generator) -> dict[str, np.ndarray]:
    m = skel.n_markers
    lab = np.where(rng.random(m) < 0.7, rng.permutation(m + 5)[:m], -1).astype(np.int64)
    seg_of = skel.marker_segment[(lab >= 0)] if m else np.zeros(0, dtype=np.int64)
    resid = rng.gamma(2.0, 3.0, m)
    resid[rng.random(m) < 0.1] = np.nan
    resid[rng.random(m) < 0.05] = 50.0  # beyond the clamps (400, 900 mm²)
    assert seg_of.dtype == np.int64
    return {
        "lab": lab,
        "resid": resid,
        "seg_lost": rng.random(skel.n_segments) < 0.3,
        "miss": rng.choice(np.array([0, 0, 0, 1, 2, 3, 5, 30, 10**6], dtype=np.int64), m),
        "resid_ms": rng.uniform(0.5, 30.0, m),
    }


def test_update_state_numba_equals_numpy(skel: Skeleton) -> None:
    rng = np.random.default_rng(5)
    has = np.bincount(skel.marker_segment, minlength=skel.n_segments) > 0
    dof_segment = np.repeat(np.arange(skel.n_segments), skel.dof_count).astype(np.int64)
    backs = 0
    for k in range(60):
        st = _state(skel, rng)
        if k % 10 == 0:
            st["lab"][:] = -1  # nothing labeled: NaN RMS
        gap = int(rng.integers(1, 4))
        outs = []
        for fn in (nb_update_state, update_state_numpy):
            sl, mi, rm = st["seg_lost"].copy(), st["miss"].copy(), st["resid_ms"].copy()
            fd = np.zeros(skel.n_dof, dtype=np.bool_)
            fm = np.zeros(skel.n_markers, dtype=np.bool_)
            n_back, rms = fn(st["lab"], skel.marker_segment, dof_segment, has, st["resid"], gap, 3, sl, mi, rm, fd, fm)
            outs.append((n_back, rms, sl, mi, rm, fd, fm))
        a, b = outs
        assert a[0] == b[0]
        assert (np.isnan(a[1]) and np.isnan(b[1])) or a[1] == b[1]
        for u, v in zip(a[2:], b[2:], strict=True):
            np.testing.assert_array_equal(u, v)
        backs += a[0]
    assert backs > 0


def test_rigid_consistency_numba_equals_numpy(skel: Skeleton) -> None:
    from vststream.labeling.reacquire import rigid_groups

    groups = rigid_groups(skel)
    pa = [int(gm[x]) for _, gm in groups for x in range(gm.size) for _y in range(x + 1, gm.size)]
    pb = [int(gm[y]) for _, gm in groups for x in range(gm.size) for y in range(x + 1, gm.size)]
    pair_a = np.asarray(pa, dtype=np.int64)
    pair_b = np.asarray(pb, dtype=np.int64)
    q = skel.zero_state()
    ref = forward(skel, np.where(np.isfinite(q), q, 0.0)).markers[0]
    pair_d = np.linalg.norm(ref[pair_a] - ref[pair_b], axis=1)
    rng = np.random.default_rng(9)
    drops = 0
    for k in range(60):
        pts = ref + rng.normal(0.0, 1.0, ref.shape)
        lab = np.arange(skel.n_markers, dtype=np.int64)
        lab[rng.random(skel.n_markers) < 0.15] = -1
        for _ in range(int(rng.integers(0, 4))):  # swaps and ghosts: broken distances
            i, j = rng.integers(0, skel.n_markers, 2)
            lab[i], lab[j] = lab[j], lab[i]
        if k % 7 == 0:
            pts[rng.integers(0, skel.n_markers)] += 40.0
        resid_ms = rng.uniform(0.5, 20.0, skel.n_markers)
        la, lb = lab.copy(), lab.copy()
        da = nb_rigid_consistency(la, pts, pair_a, pair_b, pair_d, resid_ms, 12.0)
        db = rigid_consistency_numpy(lb, pts, pair_a, pair_b, pair_d, resid_ms, 12.0)
        assert da == db
        np.testing.assert_array_equal(la, lb)
        drops += da
    assert drops > 0


def _tight_numpy(m: np.ndarray, base: np.ndarray, resid_ms: np.ndarray, rms_ema: float) -> np.ndarray:
    floor = np.maximum(np.maximum(3.0, base[m]), 1.5 * rms_ema)
    s = np.maximum(floor, 2.5 * np.sqrt(resid_ms[m]))
    out: np.ndarray = np.minimum(s, np.maximum(4.0 * 3.0 + base[m], floor))
    return out


def test_tight_and_round2_sigma_numba_equal_numpy(skel: Skeleton) -> None:
    rng = np.random.default_rng(13)
    for _ in range(30):
        st = _state(skel, rng)
        base = rng.uniform(1.0, 4.0, skel.n_markers)
        rms_ema = float(rng.uniform(0.0, 15.0))
        m = np.flatnonzero(rng.random(skel.n_markers) < 0.6).astype(np.int64)
        tight = _tight_numpy(m, base, st["resid_ms"], rms_ema)
        np.testing.assert_array_equal(nb_tight_sigma(m, base, st["resid_ms"], rms_ema, 3.0, 1.5, 2.5), tight)
        miss = st["miss"]
        measured = np.bincount(skel.marker_segment[miss == 0], minlength=skel.n_segments) > 0
        grow = ~measured[skel.marker_segment[m]]
        extra = np.where(grow, np.minimum(2.0 * np.minimum(miss[m], 10**4).astype(np.float64), 30.0), 0.0)
        want = np.sqrt(tight * tight + extra * extra)
        got = nb_round2_sigma(m, skel.marker_segment, skel.n_segments, miss, base, st["resid_ms"], rms_ema,
                              3.0, 1.5, 2.5, 2.0, 30.0)
        np.testing.assert_array_equal(got, want)


def _group_tables(skel: Skeleton) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from vststream.labeling.reacquire import rigid_groups

    groups = rigid_groups(skel)
    gmask = np.zeros((len(groups), skel.n_markers), dtype=bool)
    for g, (_, gm) in enumerate(groups):
        gmask[g, gm] = True
    starts = np.cumsum([0] + [gm.size for _, gm in groups]).astype(np.int64)
    members = np.concatenate([gm for _, gm in groups] + [np.zeros(0, dtype=np.int64)]).astype(np.int64)
    return gmask, starts, members


def test_group_selection_numba_equals_numpy(skel: Skeleton) -> None:
    """``nb_group_selection`` against the (G, M) mask code it replaced in ``_search_lost_segments``,
    with the audit of a group whose segment the fit left undetermined (its parent determined) on
    every frame."""
    from vststream.labeling.reacquire import rigid_groups

    gmask, starts, members = _group_tables(skel)
    gseg = np.array([s for s, _ in rigid_groups(skel)], dtype=np.int64)
    seg_of_dof = np.repeat(np.arange(skel.n_segments), skel.dof_count)
    rng = np.random.default_rng(17)
    picked = mirrors = unsure_only = parent_unsure = 0
    for fi in range(120):
        st = _state(skel, rng)
        miss, lab = st["miss"], st["lab"]
        determined = rng.random(skel.n_dof) < 0.9
        eager = fi % 7 == 0
        gmin = np.where(gmask, miss[None, :], 10**9).min(axis=1)
        n_lab = (gmask & (lab >= 0)[None, :]).sum(axis=1)
        size = gmask.sum(axis=1)
        ar = fi + np.arange(gmask.shape[0])
        lost = (gmin >= 3) & ((gmin < 24) | (ar % 3 == 0))
        due = (ar % 12 == 0) | eager
        seg_unsure = np.bincount(seg_of_dof[~determined], minlength=skel.n_segments) > 0
        par = skel.parent[gseg]
        parent_sure = (par < 0) | ~seg_unsure[np.maximum(par, 0)]
        partly = (n_lab > 0) & (n_lab < size) & (size >= 2)
        add_only = partly & ~due & seg_unsure[gseg] & parent_sure
        audit = partly & due | add_only
        mirror = due & (n_lab >= 3) & ~lost
        l2, a2, o2, m2, n2 = nb_group_selection(starts, members, gseg, skel.parent, skel.dof_start, skel.dof_count,
                                                determined, miss, lab, fi, 3, 24, 3, 12, eager)
        np.testing.assert_array_equal(l2, lost)
        np.testing.assert_array_equal(a2, audit)
        np.testing.assert_array_equal(o2, add_only)
        np.testing.assert_array_equal(m2, mirror)
        np.testing.assert_array_equal(n2, n_lab)
        picked += int((lost | audit).sum())
        mirrors += int(mirror.sum())
        unsure_only += int(add_only.sum())
        parent_unsure += int((partly & ~due & seg_unsure[gseg] & ~parent_sure).sum())
    assert picked > 0 and mirrors > 0 and unsure_only > 0 and parent_unsure > 0


def test_lone_labels_numba_equals_numpy(skel: Skeleton) -> None:
    gmask, starts, members = _group_tables(skel)
    rng = np.random.default_rng(23)
    found = 0
    for _ in range(200):
        lab = np.where(rng.random(skel.n_markers) < rng.uniform(0.05, 0.9), np.arange(skel.n_markers), -1)
        lab = lab.astype(np.int64)
        exclude = int(rng.integers(0, gmask.shape[0]))
        n_lab = (gmask & (lab >= 0)[None, :]).sum(axis=1)
        one = n_lab == 1
        one[exclude] = False
        want = np.flatnonzero(gmask[one].any(axis=0) & (lab >= 0)) if one.any() else np.zeros(0, dtype=np.int64)
        got = nb_lone_labels(starts, members, lab, exclude)
        np.testing.assert_array_equal(got, want)
        found += got.size
    assert found > 0


def test_mirror_kernel_equals_numpy() -> None:
    """``nb_mirrored`` gives ``reacquire.mirrored``'s answer on turned, mirrored and flat groups."""
    from vststream.geometry.rotations import helical_to_matrix
    from vststream.labeling.reacquire import CHIRAL_MIN, mirrored

    rng = np.random.default_rng(29)
    answers = set()
    for trial in range(400):
        k = int(rng.integers(3, 7))
        rel_m = rng.normal(0.0, 60.0, (k, 3))
        if trial % 5 == 0:
            rel_m[:, 2] *= 1e-3  # nearly flat: no triple is chiral enough
        rot = helical_to_matrix(rng.normal(0.0, 1.5, 3))
        rel_p = rel_m @ rot.T + rng.normal(0.0, 2.0, (k, 3))
        if trial % 2:
            rel_p[:, 0] *= -1.0  # a mirror image
        want = mirrored(rel_m, rel_p)
        assert nb_mirrored(np.ascontiguousarray(rel_m), np.ascontiguousarray(rel_p), CHIRAL_MIN) == want
        answers.add(want)
    assert answers == {True, False}


def test_segment_search_kernel_matches_the_python_enumeration() -> None:
    """``search_segment``'s compiled search gives the Python reference's answer on random segments
    of 1-4 markers, turned about their joint centre, with noise, ghosts on the shells (up to 14:
    more candidates than a marker keeps, and repeated points whose distances tie) and mirrored
    copies (what makes the ambiguity and handedness tests bite)."""
    from vststream.geometry.rotations import helical_to_matrix
    from vststream.labeling.reacquire import search_segment

    rng = np.random.default_rng(11)
    answered = 0
    many = False
    for trial in range(600):
        k = int(rng.integers(1, 5))
        centre = rng.uniform(-500.0, 500.0, 3)
        model = centre + rng.normal(0.0, 80.0, (k, 3))
        turn = helical_to_matrix(rng.normal(0.0, 0.4, 3))
        true = centre + (model - centre) @ turn.T + rng.normal(0.0, 1.0, (k, 3))
        extra = [true]
        if trial % 3 == 0:  # a mirror image of the segment about a plane through the centre
            extra.append(centre + (true - centre) * np.array([1.0, 1.0, -1.0]))
        r = np.linalg.norm(model - centre, axis=1)
        dirs = rng.normal(size=(int(rng.integers(0, 6 if trial % 2 else 15)), 3))
        dirs /= np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-9)
        ghosts = centre + dirs * rng.choice(r, dirs.shape[0])[:, None]  # ghosts on the shells
        extra.append(ghosts)
        if trial % 5 == 0 and ghosts.shape[0]:
            extra.append(ghosts[: 3])  # the same points twice: candidates at equal distances
        pts = np.vstack(extra)
        pts = pts[rng.permutation(pts.shape[0])]
        avail = rng.uniform(size=pts.shape[0]) > 0.1
        single = 60.0 if trial % 4 else float("inf")
        a = search_segment(centre, model, pts, avail, tol_mm=12.0, single_max_mm=single, backend="numba")
        b = search_segment(centre, model, pts, avail, tol_mm=12.0, single_max_mm=single, backend="numpy")
        assert (a is None) == (b is None), trial
        if a is not None and b is not None:
            np.testing.assert_array_equal(a, b)
            answered += 1
            many = many or any(int(((np.abs(np.linalg.norm(pts - centre, axis=1) - rj) < 12.0) & avail).sum()) > 6
                               for rj in r)
    assert answered > 200  # most trials find the segment (the comparison is not vacuous)
    assert many  # and some had more candidates than a marker keeps


def test_rigid_check_numba_equals_numpy(skel: Skeleton) -> None:
    """``nb_rigid_check`` drops the same re-acquired labels as the numpy code it replaced, on
    poses with some points moved off their markers (broken distances) and lone markers."""
    rng = np.random.default_rng(31)
    seg_markers = [np.flatnonzero(skel.marker_segment == s).astype(np.int64) for s in range(skel.n_segments)]
    dropped = kept = 0
    for _ in range(150):
        m = skel.n_markers
        pts = forward(skel, skel.zero_state()).markers[0] + rng.normal(0.0, 2.0, (m, 3))
        moved = rng.random(m) < 0.2
        pts[moved] += rng.normal(0.0, 25.0, (int(moved.sum()), 3))
        lab = np.where(rng.random(m) < 0.7, np.arange(m), -1).astype(np.int64)
        new = np.flatnonzero((lab >= 0) & (rng.random(m) < 0.4)).astype(np.int64)
        pred = pts[lab[new]] + rng.normal(0.0, 8.0, (new.size, 3))
        tight = rng.uniform(1.0, 6.0, new.size)
        resid_ms = rng.uniform(0.5, 200.0, m)
        a, b = lab.copy(), lab.copy()
        nb_rigid_check(a, pts, new, pred, tight, skel.marker_segment, skel.marker_local, resid_ms, 16.27, 10.0)
        rigid_check_numpy(b, pts, new, pred, tight, seg_markers, skel.marker_segment, skel.marker_local, resid_ms,
                          16.27, 10.0)
        np.testing.assert_array_equal(a, b)
        dropped += int(((a < 0) & (lab >= 0)).sum())
        kept += int((a[new] >= 0).sum())
    assert dropped > 0 and kept > 0


@pytest.mark.parametrize("seed", range(30))
def test_assign_splitting_isolated_pairs_keeps_the_optimum(seed: int) -> None:
    """``assign`` takes uncontested pairs directly and runs scipy on the rest only: the pairing is
    the one scipy finds on the whole block (no ties here), and its cost is optimal."""
    from vststream.labeling.assign import _solve

    rng = np.random.default_rng(100 + seed)
    r = int(rng.integers(1, 60))
    n = int(rng.integers(1, 90))
    pred = rng.uniform(-300.0, 300.0, (r, 3))
    near = pred[rng.integers(0, r, n)] + rng.normal(0.0, rng.uniform(0.5, 20.0), (n, 3))
    pts = np.where(rng.random((n, 1)) < 0.8, near, rng.uniform(-350.0, 350.0, (n, 3)))
    sig = rng.uniform(1.0, 12.0, r)
    _d2, rows, cols, cost = _build_numba(pred, sig, pts, np.arange(n, dtype=np.int64), CHI2_3_999)
    if rows.size == 0:
        return
    ri, ci = linear_sum_assignment(cost)
    si, sj = _solve(cost, cols.size, CHI2_3_999)
    assert np.isclose(cost[si, sj].sum(), cost[ri, ci].sum(), rtol=1e-12, atol=0.0)
    full = dict(zip(ri.tolist(), ci.tolist(), strict=True))
    split = dict(zip(si.tolist(), sj.tolist(), strict=True))
    assert split == full


@pytest.mark.parametrize("seed", range(40))
def test_lsap_gives_scipys_assignment(seed: int) -> None:
    """The compiled assignment follows scipy's algorithm step for step: the same columns, ties
    (small integer costs, duplicated rows, a constant matrix) included."""
    from vststream.labeling.assign import _lsap

    rng = np.random.default_rng(200 + seed)
    r = int(rng.integers(1, 25))
    c = r + int(rng.integers(0, 30))
    if seed % 4 == 0:
        cost = rng.integers(0, 4, (r, c)).astype(np.float64)  # many ties
    elif seed % 4 == 1:
        cost = np.full((r, c), 2.5)
    else:
        cost = rng.uniform(0.0, 100.0, (r, c))
        cost[rng.random((r, c)) < 0.5] = 1e9
        if r > 2:
            cost[1] = cost[0]
    _, want = linear_sum_assignment(cost)
    np.testing.assert_array_equal(_lsap(cost), want)


def test_pose_markers_numba_equals_numpy(skel: Skeleton) -> None:
    """The published markers, residuals and residual RMS of a subject, compiled, equal the numpy
    code's bit for bit (nothing labeled included: NaN RMS)."""
    rng = np.random.default_rng(37)
    m = skel.n_markers
    for k in range(100):
        pts = rng.uniform(-2000.0, 2000.0, (m + 10, 3))
        model = pts[:m] + rng.normal(0.0, 5.0, (m, 3))
        frac = 0.0 if k % 10 == 0 else rng.uniform(0.1, 1.0)
        lab = np.where(rng.random(m) < frac, rng.permutation(m + 10)[:m], -1).astype(np.int64)
        a = nb_pose_markers(lab, pts, model)
        b = pose_markers_numpy(lab, pts, model)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
        assert (np.isnan(a[2]) and np.isnan(b[2])) or a[2] == b[2]


def test_valid_points_and_observation_kernels() -> None:
    """The point validity test (NaN, inf, 1e12 and the bound itself are invalid) and the solver's
    observation (skipped or unlabeled markers NaN) equal their numpy expressions."""
    from vststream.labeling.labeler import MAX_ABS_MM

    rng = np.random.default_rng(41)
    for _ in range(50):
        n = int(rng.integers(0, 60))
        pts = rng.uniform(-3000.0, 3000.0, (n, 3))
        bad = rng.random((n, 3)) < 0.05
        pts[bad] = rng.choice(np.array([np.nan, np.inf, -np.inf, 1e12, MAX_ABS_MM, -MAX_ABS_MM]), int(bad.sum()))
        valid, n_bad = nb_valid_points(pts, MAX_ABS_MM)
        want = (np.abs(pts) < MAX_ABS_MM).all(axis=1)
        np.testing.assert_array_equal(valid, want)
        assert n_bad == int((~want).sum())
        m = 30
        lab = np.where(rng.random(m) < 0.7, rng.integers(0, max(n, 1), m), -1).astype(np.int64) if n else np.full(m, -1)
        skip = rng.random(m) < 0.2
        obs = np.full((m, 3), np.nan)
        use = (lab >= 0) & ~skip
        obs[use] = pts[lab[use]] if n else obs[use]
        np.testing.assert_array_equal(nb_observed(lab.astype(np.int64), skip, pts), obs)


def test_mask_kernels_of_the_step_equal_their_numpy_expressions() -> None:
    """The small per-frame tests of ``Labeler.step`` / ``_update_state`` and
    ``FrameProcessor.process`` give what the numpy expressions they replace gave, with NaN, inf,
    empty arrays, forced ids and ties at the limits."""
    rng = np.random.default_rng(43)
    specials = np.array([np.nan, np.inf, -np.inf])
    for it in range(200):
        m = int(rng.integers(0, 45))
        n = int(rng.integers(0, 60))
        # finiteness of points (rows), of a pose and its markers
        pts = rng.uniform(-3000.0, 3000.0, (n, 3))
        odd = rng.random((n, 3)) < 0.03
        pts[odd] = rng.choice(specials, int(odd.sum()))
        fin, n_nonfinite = nb_finite_rows(pts)
        np.testing.assert_array_equal(fin, np.isfinite(pts).all(axis=1))
        assert n_nonfinite == int((~np.isfinite(pts).all(axis=1)).sum())
        q = rng.normal(size=int(rng.integers(0, 50)))
        x = rng.normal(size=(m, 3))
        if it % 3 == 0 and q.size:
            q[rng.integers(q.size)] = rng.choice(specials)
        if it % 5 == 0 and m:
            x[rng.integers(m), rng.integers(3)] = rng.choice(specials)
        assert nb_all_finite(q, x) == bool(np.isfinite(q).all() and np.isfinite(x).all())
        # claims and counts at the end of the step, the processor's unlabeled points
        lab_c = np.where(rng.random(m) < 0.6, rng.integers(0, max(n, 1), m), -1).astype(np.int64)
        watch = rng.permutation(m)[: int(rng.integers(0, 4))].astype(np.int64) if m else np.zeros(0, np.int64)
        claimed_np = rng.random(max(n, 1)) < 0.2
        claimed_nb = claimed_np.copy()
        claimed_np[lab_c[lab_c >= 0]] = True
        n_lab, seen = nb_claim(lab_c, claimed_nb, watch)
        np.testing.assert_array_equal(claimed_nb, claimed_np)
        assert n_lab == int(np.count_nonzero(lab_c >= 0))
        assert seen == bool((lab_c[watch] >= 0).any())
        assert nb_count_false(claimed_np) == int(np.count_nonzero(~claimed_np))
        if m:
            beyond = lab_c.copy()
            beyond[0] = claimed_nb.size
            with pytest.raises(IndexError):
                nb_claim(beyond, claimed_nb, watch)
        cl = rng.random(n) < 0.4
        np.testing.assert_array_equal(nb_unclaimed_rows(pts, cl, fin), pts[~cl & fin])
        # round 1: unlabeled markers seen recently
        lab = np.where(rng.random(m) < 0.5, rng.integers(0, max(n, 1), m), -1).astype(np.int64)
        miss = rng.choice(np.array([0, 1, 5, 9, 10, 11, 10**6]), m).astype(np.int64)
        np.testing.assert_array_equal(nb_round1_free(lab, miss, 10), np.flatnonzero((lab < 0) & (miss < 10)))
        # round 2: which round-1 labels stand
        amb = rng.random(m) < 0.3
        f = np.where(rng.random(m) < 0.5, lab, rng.integers(-1, max(n, 1), m)).astype(np.int64)
        for forced in (None, f):
            lab_np, lab_nb = lab.copy(), lab.copy()
            claimed_np = rng.random(max(n, 1)) < 0.2
            claimed_nb = claimed_np.copy()
            kf = (lab_np >= 0) & (forced is not None) & (lab_np == (forced if forced is not None else -2))
            keep = kf | ((lab_np >= 0) & ~amb)
            lab_np[~keep] = -1
            used_np = lab_np.copy()
            claimed_np[lab_np[keep]] = True
            used_nb, redo = nb_round2_split(lab_nb, amb, forced if forced is not None else np.zeros(0, np.int64),
                                            forced is not None, claimed_nb)
            np.testing.assert_array_equal(lab_nb, lab_np)
            np.testing.assert_array_equal(used_nb, used_np)
            np.testing.assert_array_equal(redo, np.flatnonzero(~keep))
            np.testing.assert_array_equal(claimed_nb, claimed_np)
            assert used_nb is not lab_nb
        other = lab.copy()
        if m and it % 2:
            other[rng.integers(m)] += 1
        assert nb_same_labels(lab, other) == np.array_equal(lab, other)
        assert not nb_same_labels(lab, lab[: max(m - 1, 0)]) or m == 0
        # residual rejection and re-acquisition
        res = rng.uniform(0.0, 20.0, m)
        res[rng.random(m) < 0.1] = np.nan
        res[rng.random(m) < 0.05] = np.inf
        limit = rng.choice(np.array([5.0, 8.0, 12.0]), m)
        if m:
            res[0] = limit[0]  # a tie is not over the limit
        bad, n_bad = nb_bad_residuals(lab, res, limit)
        want = (lab >= 0) & np.isfinite(res) & (res > limit)
        np.testing.assert_array_equal(bad, want)
        assert n_bad == int(want.sum())
        sel = np.flatnonzero(rng.random(m) < 0.5).astype(np.int64)
        col = np.where(rng.random(sel.size) < 0.6, rng.integers(0, 50, sel.size), -1).astype(np.int64)
        r, n_r = nb_reacquired(col, miss, sel, 10)
        want_r = (col >= 0) & (miss[sel] >= 10)
        np.testing.assert_array_equal(r, want_r)
        assert n_r == int(want_r.sum())
        b = rng.random(m) < 0.05
        assert nb_any(b) == bool(b.any())
        base = rng.uniform(1.0, 4.0, m)
        resid_ms = rng.uniform(0.0, 60.0, m)
        rms_ema = float(rng.uniform(0.0, 8.0))
        sig = nb_tight_sigma(np.arange(m, dtype=np.int64), base, resid_ms, rms_ema, 3.0, 1.5, 2.5)
        np.testing.assert_array_equal(nb_reject_limit(base, resid_ms, rms_ema, 3.0, 1.5, 2.5, 4.0, 8.0),
                                      np.maximum(4.0 * sig, 8.0))
    # NaN in the residual history stays NaN in the limit, as np.maximum keeps it
    lim = nb_reject_limit(np.ones(2), np.array([np.nan, 4.0]), 0.0, 3.0, 1.5, 2.5, 4.0, 8.0)
    sig = nb_tight_sigma(np.arange(2, dtype=np.int64), np.ones(2), np.array([np.nan, 4.0]), 0.0, 3.0, 1.5, 2.5)
    np.testing.assert_array_equal(lim, np.maximum(4.0 * sig, 8.0))


def test_round1_rows_numba_equal_numpy() -> None:
    """Round 1's predicted rows and gate sigmas (vouched markers widened, markers with a residual
    history above the tight floor at least at their round-2 sigma, unseen ones growing, capped)
    equal the numpy reference."""
    rng = np.random.default_rng(47)
    for it in range(100):
        mk = int(rng.integers(1, 45))
        pred = rng.normal(0.0, 500.0, (mk, 3))
        m = np.flatnonzero(rng.random(mk) < 0.7).astype(np.int64)
        base = rng.uniform(1.0, 4.0, mk)
        vouched = rng.random(mk) < 0.3
        resid_ms = rng.uniform(0.0, 900.0, mk)
        resid_ms[rng.random(mk) < 0.05] = np.nan
        miss = rng.choice(np.array([0, 1, 2, 7, 10**4, 10**6]), mk).astype(np.int64)
        gap = int(rng.integers(1, 4))
        rms = float(rng.uniform(0.5, 15.0))
        args = (pred, m, base, bool(it % 2), vouched, resid_ms, 3.0, miss, gap, 6.0 * gap, 3.0, 40.0, rms, 1.5, 2.5, 100.0)
        rows_nb, sig_nb = nb_round1_rows(*args)
        rows_np, sig_np = round1_rows_numpy(*args)
        np.testing.assert_array_equal(rows_nb, rows_np)
        np.testing.assert_array_equal(sig_nb, sig_np)
        assert rows_nb.shape == (m.size, 3) and sig_nb.shape == (m.size,)


def test_round1_gate_follows_a_high_residual_history() -> None:
    """A marker that sits off its model marker (residual RMS above 10 mm) gets its round-2 sigma
    in round 1 too, in quadrature with the prediction's; the others keep their own noise sigma
    (also one a few mm off, as after a kick), and a vouched marker keeps the chain search's
    widening."""
    m = np.arange(5, dtype=np.int64)
    base = np.full(5, 1.0)
    resid_ms = np.array([1.0, 28.0**2, 28.0**2, 28.0**2, 6.0**2])  # mm²: exact, 28 mm RMS off, 6 mm
    vouched = np.array([False, False, True, False, False])
    miss = np.zeros(5, dtype=np.int64)
    wide = 10.0**2
    args = (np.zeros((5, 3)), m, base, True, vouched, resid_ms, 3.0, miss, 1, 6.0, 3.0, 40.0, 11.0, 1.5, 2.5, wide)
    _, sig = nb_round1_rows(*args)
    tight = nb_tight_sigma(m, base, resid_ms, 11.0, 3.0, 1.5, 2.5)
    assert sig[0] == pytest.approx(np.sqrt(1.0 + 36.0))  # nothing to widen
    assert sig[4] == sig[0]  # 6 mm RMS: below the 10 mm bound
    assert sig[1] == pytest.approx(np.sqrt(tight[1] ** 2 + 36.0))  # the round-2 sigma: 1.5 x 11 mm
    assert tight[1] == pytest.approx(16.5)
    assert sig[2] == pytest.approx(np.sqrt(1.0 + 4.0 * (28.0**2 - 9.0) + 36.0))  # vouched: as before
    # a point 28 mm from the prediction passes the round-1 gate now (it did not at sigma 6.1 mm)
    assert (28.0 / sig[1]) ** 2 < CHI2_3_999 < (28.0 / sig[0]) ** 2
    # the widening is capped as round 2's is: a far worse history gets no wider a gate
    worse = resid_ms.copy()
    worse[3] = 500.0**2
    _, sig_worse = nb_round1_rows(np.zeros((5, 3)), m, base, True, vouched, worse, 3.0, miss, 1, 6.0, 3.0, 40.0,
                                  11.0, 1.5, 2.5, wide)
    assert sig_worse[3] == pytest.approx(sig[3])


def test_swap_audit_period_backs_off_and_resets() -> None:
    """A pair's periodic audit waits until ``next_frame`` (staggered slots of ``every`` frames
    still apply); a marker of the pair unlabeled now, or unlabeled last frame, resets the back-off."""
    lab = np.array([3, 7], dtype=np.int64)
    miss = np.zeros(2, dtype=np.int64)
    a, b = np.array([0], dtype=np.int64), np.array([1], dtype=np.int64)
    due = np.zeros(1, dtype=bool)
    period = np.zeros(1, dtype=np.int64)
    nxt = np.zeros(1, dtype=np.int64)
    assert nb_swap_due(lab, miss, a, b, due, period, nxt, 24, 24) == 0  # the base slot
    assert nb_swap_due(lab, miss, a, b, due, period, nxt, 25, 24) == -1  # not a slot
    period[0], nxt[0] = 48, 72  # an audit at 24 kept the labels
    assert nb_swap_due(lab, miss, a, b, due, period, nxt, 48, 24) == -1  # a slot, but backed off
    assert nb_swap_due(lab, miss, a, b, due, period, nxt, 72, 24) == 0
    assert (period[0], nxt[0]) == (48, 72)  # due does not change the back-off; the labeler does
    due[0] = True  # a chain search placed the pair: audited at once, back-off or not
    assert nb_swap_due(lab, miss, a, b, due, period, nxt, 50, 24) == 0
    due[0] = False
    miss[0] = 1  # one marker was unlabeled last frame: the back-off is gone
    assert nb_swap_due(lab, miss, a, b, due, period, nxt, 49, 24) == -1
    assert (period[0], nxt[0]) == (0, 0)
    miss[0] = 0
    period[0], nxt[0] = 96, 500
    lab[1] = -1  # unlabeled now: reset, and not due
    assert nb_swap_due(lab, miss, a, b, due, period, nxt, 96, 24) == -1
    assert (period[0], nxt[0]) == (0, 0)


def test_chain_group_tests_numba_equals_numpy(skel: Skeleton) -> None:
    """``nb_chain_groups`` passes the groups the numpy tests of ``_search_lost_chains`` passed."""
    from vststream.labeling.chains import group_parents
    from vststream.labeling.reacquire import rigid_groups

    gmask, starts, members = _group_tables(skel)
    parent = group_parents(skel, rigid_groups(skel))
    rng = np.random.default_rng(43)
    passed = 0
    for fi in range(300):
        st = _state(skel, rng)
        lab, miss = st["lab"], st["miss"]
        lab[rng.random(lab.size) < 0.5] = -1
        seen = rng.choice(np.array([0, 10, 59, 60, 500]), skel.n_markers).astype(np.int64)
        chain_next = rng.choice(np.array([0, fi, fi + 1, 10**6]), gmask.shape[0]).astype(np.int64)
        lost_frames = float(rng.choice([3.0, 24.0, 60.0]))
        n_lab = (gmask & (lab >= 0)[None, :]).sum(axis=1)
        gmin = np.where(gmask, miss[None, :], 10**9).min(axis=1)
        want = []
        for g in np.flatnonzero((n_lab == 0) & (gmin >= 3)).tolist():
            if fi < chain_next[g]:
                continue
            if parent[g] >= 0 and n_lab[parent[g]] == 0:
                continue
            gm = np.flatnonzero(gmask[g])
            if seen[gm].min() >= 60 and miss[gm].min() < lost_frames:
                continue
            want.append(g)
        got, n2 = nb_chain_groups(starts, members, lab, miss, seen, chain_next, parent, fi, 3, 60, lost_frames)
        assert got.tolist() == want
        np.testing.assert_array_equal(n2, n_lab)
        passed += len(want)
    assert passed > 0


@pytest.mark.parametrize(("preset_name", "seed"), [("stress-two", 1), ("realistic", 4)])
def test_lost_segment_search_kernel_equals_the_reference(preset_name: str, seed: int) -> None:
    """``Labeler._search_lost_segments`` (one compiled call) labels a stream exactly as its Python
    reference ``_search_lost_segments_numpy``: frame by frame, with the same counters. Two
    subjects close together rob lone labels and relabel audited groups; the realistic walk
    relabels audits too (seed 4: seed 1 has nothing left to relabel since the boot waits for a
    group's parent to be placed)."""
    from vststream.kinematics import compile as compile_model
    from vststream.labeling.labeler import Labeler
    from vststream.labeling.processor import FrameProcessor
    from vststream.sim import Simulator, preset
    from vststream.template import load_demo

    skel = compile_model(load_demo())
    sim = Simulator(skel, preset(preset_name, frames=1200, seed=seed))
    frames = [sim.frame(i) for i in range(1200)]
    subjects = [(n, skel) for n in frames[0].subject_names]
    fast = FrameProcessor(subjects, rate_hz=240.0)
    ref = FrameProcessor(subjects, rate_hz=240.0)
    ref._labeler._search_lost_segments = (  # type: ignore[method-assign]
        lambda *a: Labeler._search_lost_segments_numpy(ref._labeler, *a))
    for i, f in enumerate(frames):
        mf = f.to_marker_frame()
        fast.process(mf)
        ref.process(mf)
        for a_lab, b_lab in zip(fast.last_labels, ref.last_labels, strict=True):
            np.testing.assert_array_equal(a_lab, b_lab, err_msg=f"frame {i}")
    assert fast.stats == ref.stats
    assert fast.stats["segment_searches_found"] > 10  # the searches ran and found groups
    assert fast.stats["audit_relabels"] >= 1
    if preset_name == "stress-two":
        assert fast.stats["lone_labels_taken"] >= 1


def test_search_segment_ordered_numba_equals_numpy() -> None:
    """``nb_search_segment_ordered`` returns the labels and tie of the numpy reference on random
    segments with a swap pair (two markers a half turn about the joint centre exchanges, like a
    wrist bar's ends), predictions often turned far off (where both orders of the pair tie),
    ghosts on the shells and points unavailable."""
    from vststream.geometry.rotations import helical_to_matrix
    from vststream.labeling.reacquire import search_segment_ordered

    rng = np.random.default_rng(12)
    ties = answered = 0
    for trial in range(500):
        centre = rng.uniform(-500.0, 500.0, 3)
        half = rng.normal(0.0, 40.0, 3)
        axis = np.array([0.0, 0.0, -250.0]) + rng.normal(0.0, 20.0, 3)
        half -= axis * (half @ axis) / (axis @ axis)  # the pair is symmetric about the axis
        local = [axis + half, axis - half]
        if trial % 2:
            local.append(axis * rng.uniform(0.2, 0.6))  # a marker on the axis (three markers)
        model_l = np.array(local)
        k = model_l.shape[0]
        partner = np.full(k, -1, dtype=np.int64)
        partner[0], partner[1] = 1, 0
        true = centre + model_l @ helical_to_matrix(rng.normal(0.0, 0.3, 3)).T + rng.normal(0.0, 1.0, (k, 3))
        pred_turn = helical_to_matrix(rng.normal(0.0, 1.5 if trial % 3 else 0.2, 3))
        model = centre + model_l @ pred_turn.T
        r = np.linalg.norm(model_l, axis=1)
        dirs = rng.normal(size=(int(rng.integers(0, 5)), 3))
        dirs /= np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-9)
        pts = np.vstack([true, centre + dirs * rng.choice(r, dirs.shape[0])[:, None]])
        pts = pts[rng.permutation(pts.shape[0])]
        avail = rng.uniform(size=pts.shape[0]) > 0.05
        a, ta = search_segment_ordered(centre, model, pts, avail, tol_mm=12.0, partner=partner, backend="numba")
        b, tb = search_segment_ordered(centre, model, pts, avail, tol_mm=12.0, partner=partner, backend="numpy")
        assert (a is None) == (b is None) and ta == tb, trial
        if a is not None and b is not None:
            np.testing.assert_array_equal(a, b)
            answered += 1
            ties += ta >= 0
    assert answered > 150 and ties > 10  # both kinds of answer were compared


def test_min_joint_cos_matches_the_rotation_angles() -> None:
    """``nb_min_joint_cos`` gives the cosine of the largest angle by which any joint is turned from
    its reference orientation relative to its parent, as numpy computes it from the matrices."""
    from vststream.geometry.rotations import helical_to_matrix
    from vststream.labeling.kernels import nb_min_joint_cos

    rng = np.random.default_rng(5)
    for _ in range(50):
        n = 6
        seg_r = np.array([helical_to_matrix(rng.normal(0.0, 1.5, 3)) for _ in range(n)])
        joint_seg = np.array([1, 2, 3, 4, 5], dtype=np.int64)
        joint_parent = np.array([0, 1, 1, 0, 4], dtype=np.int64)
        rel0 = np.array([helical_to_matrix(rng.normal(0.0, 0.5, 3)) for _ in range(5)])
        want = min((np.trace(rel0[j].T @ seg_r[p].T @ seg_r[s]) - 1.0) / 2.0
                   for j, (s, p) in enumerate(zip(joint_seg, joint_parent, strict=True)))
        assert nb_min_joint_cos(seg_r, joint_seg, joint_parent, rel0) == pytest.approx(want, abs=1e-12)
    # the reference pose itself turns nothing
    assert nb_min_joint_cos(seg_r, joint_seg, joint_parent,
                            np.einsum("jki,jkl->jil", seg_r[joint_parent], seg_r[joint_seg])) == pytest.approx(1.0)
