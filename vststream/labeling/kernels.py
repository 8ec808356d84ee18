"""Compiled (numba) kernels of the labeler's per-frame hot path, each with the same contract as
the numpy code it replaces (the numpy code stays as the reference; the tests compare them bit
for bit: ``tests/test_labeling_kernels.py``).

Used by ``predict.py`` and ``assign.py``:

- ``nb_predict``: ``Predictor.predict`` (damped constant velocity, rotation-wrap guard, locks).
- ``nb_update``: ``Predictor.update`` (gap rescaling, frozen entries).
- ``nb_prediction_sigma``: ``predict.prediction_sigma``.

For ``labeler.py`` (one compiled call instead of 5–20 small numpy calls each):

- ``nb_update_state``: the bookkeeping of ``Labeler._update_state`` (segments seen / lost /
  re-acquired, residual history, miss counters, fit RMS, frozen masks for the predictor);
  ``update_state_numpy`` is its reference.
- ``nb_rigid_consistency``: ``Labeler._rigid_consistency`` (``rigid_consistency_numpy``).
- ``nb_rigid_check``: ``Labeler._rigid_check`` (``rigid_check_numpy``).
- ``nb_valid_points`` / ``nb_observed``: the point validity test and the solver's observation
  of ``Labeler.step``.
- ``nb_round1_free``, ``nb_round1_rows`` (``round1_rows_numpy``), ``nb_round2_split``,
  ``nb_reacquired``, ``nb_same_labels``, ``nb_reject_limit``, ``nb_bad_residuals`` and ``nb_any``:
  the per-frame mask tests and row building of ``Labeler.step``, each in place of one to five
  numpy calls of a few µs on 40 markers; ``nb_all_finite`` the finiteness test of
  ``Labeler._update_state``, ``nb_finite_rows`` that of ``FrameProcessor.process``.
- ``nb_claim`` / ``nb_count_false``: the claims, counts and root test at the end of ``Labeler.step``;
  ``nb_unclaimed_rows`` the unlabeled points of ``FrameProcessor.process``.
- ``nb_pose_markers``: the marker figures of ``FrameProcessor._subject_pose`` (``pose_markers_numpy``).
- ``nb_tight_sigma`` / ``nb_round2_sigma``: ``Labeler._tight_sigma`` / ``_round2_sigma``.
- ``nb_group_selection`` / ``nb_lone_labels``: the groups ``Labeler._search_lost_segments`` looks
  at this frame, and the lone labels of ``Labeler._lone_labels`` (groups as ``group_start`` /
  ``group_members``: group g's markers are ``group_members[group_start[g] : group_start[g + 1]]``).
- ``nb_chain_groups``: the per-group tests of ``Labeler._search_lost_chains``.
- ``nb_mirrored`` / ``nb_shell``: ``reacquire.mirrored`` and the shell test of
  ``reacquire.search_segment``; ``nb_search_segment_ordered`` the whole search (its
  ``backend="numpy"`` is the reference), and ``nb_search_lost_segments`` all of ``Labeler._search_lost_segments``
  (``Labeler._search_lost_segments_numpy``).
- ``nb_pairwise_sum``: numpy's pairwise summation order, so means equal numpy's bit for bit.
- ``nb_prior_dev2``: the joint-prior deviation sum of ``chains.prior_cost``.

Inputs are float64 / int64 / bool C-contiguous arrays; in-place outputs are arrays the caller owns.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from vststream.jit import njit

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
#: an index or count a kernel takes: a Python int, or an ``np.int64`` (see ``nb_pairwise_sum``)
Index = int | np.signedinteger[Any]


@njit
def nb_predict(
    q: FloatArray, q_prev: FloatArray, markers: FloatArray, markers_prev: FloatArray, rot_start: IntArray,
    locked: BoolArray, lock_value: FloatArray, g: float, max_rot_step: float, q_out: FloatArray,
    markers_out: FloatArray,
) -> None:  # pragma: no cover - compiled
    """q_out = q + g·dq (dq zeroed on rotation triples stepping more than max_rot_step; locked
    entries at their values), markers_out = markers + g·(markers − markers_prev)."""
    d = q.shape[0]
    for i in range(d):
        q_out[i] = q[i] - q_prev[i]  # dq for now
    for j in range(rot_start.shape[0]):
        s = rot_start[j]
        big = 0.0
        for k in range(3):
            v = abs(q_out[s + k])
            if v > big:
                big = v
        if big > max_rot_step:
            for k in range(3):
                q_out[s + k] = 0.0
    for i in range(d):
        q_out[i] = q[i] + g * q_out[i]
        if locked[i]:
            q_out[i] = lock_value[i]
    for m in range(markers.shape[0]):
        for k in range(3):
            markers_out[m, k] = markers[m, k] + g * (markers[m, k] - markers_prev[m, k])


@njit
def nb_update(
    q: FloatArray, markers: FloatArray, q_last: FloatArray, markers_last: FloatArray, gap: int,
    frozen_dofs: BoolArray, frozen_markers: BoolArray, q_prev_out: FloatArray, markers_prev_out: FloatArray,
) -> None:  # pragma: no cover - compiled
    """The previous state one frame before ``q`` / ``markers``: the last state (gap 1) or the last
    step rescaled to one frame (gap > 1); frozen entries get zero velocity (= the new state)."""
    g = float(gap)
    for i in range(q.shape[0]):
        if frozen_dofs[i]:
            q_prev_out[i] = q[i]
        elif gap <= 1:
            q_prev_out[i] = q_last[i]
        else:
            q_prev_out[i] = q[i] - (q[i] - q_last[i]) / g
    for m in range(markers.shape[0]):
        for k in range(3):
            if frozen_markers[m]:
                markers_prev_out[m, k] = markers[m, k]
            elif gap <= 1:
                markers_prev_out[m, k] = markers_last[m, k]
            else:
                markers_prev_out[m, k] = markers[m, k] - (markers[m, k] - markers_last[m, k]) / g


@njit
def nb_prediction_sigma(
    base_sigma: FloatArray, miss: IntArray, sigma_pred_mm: float, growth_mm: float, cap_mm: float
) -> FloatArray:  # pragma: no cover - compiled
    """(M,) sqrt(base² + min(sigma_pred + growth·miss, cap)²)."""
    out = np.empty(base_sigma.shape[0])
    for i in range(base_sigma.shape[0]):
        p = min(sigma_pred_mm + growth_mm * float(miss[i]), cap_mm)
        out[i] = np.sqrt(base_sigma[i] * base_sigma[i] + p * p)
    return out


# -- labeler bookkeeping (``labeler.py`` helpers: same contracts, one compiled call each) ----------


@njit
def _pairwise_leaf(a: FloatArray, lo: Index, n: Index) -> float:  # pragma: no cover - compiled
    """numpy's pairwise sum of a block of at most 128 entries (8 partial sums)."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return float(res)
    r0 = a[lo]
    r1 = a[lo + 1]
    r2 = a[lo + 2]
    r3 = a[lo + 3]
    r4 = a[lo + 4]
    r5 = a[lo + 5]
    r6 = a[lo + 6]
    r7 = a[lo + 7]
    i = 8
    while i < n - (n % 8):
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return float(res)


#: Depth bound of the pairwise-sum stack (halving from 2**63 entries to 128 takes < 64 levels).
_PAIRWISE_STACK = 64


@njit
def nb_pairwise_sum(a: FloatArray, lo: Index, n: Index) -> float:  # pragma: no cover - compiled
    """Sum of a[lo : lo + n] in numpy's pairwise order (``np.add.reduce`` on a contiguous
    float64 vector), so that means computed here equal numpy's bit for bit. Iterative (an explicit
    stack): numba's on-disk cache does not reload recursive functions safely.

    Callers pass counters that start as ``np.int64(0)``, not ``0``: while numba infers types, a
    counter set to the constant 0 is briefly a literal, and a kernel called with it then was
    compiled for that literal too (a second compile of this function, a third of
    ``_pairwise_leaf``, on a fresh install)."""
    if n <= 128:
        return _pairwise_leaf(a, np.int64(lo), n)
    s_lo = np.empty(_PAIRWISE_STACK, dtype=np.int64)
    s_n = np.empty(_PAIRWISE_STACK, dtype=np.int64)
    s_stage = np.empty(_PAIRWISE_STACK, dtype=np.int64)
    vals = np.empty(_PAIRWISE_STACK + 1)
    top = 0
    nv = 0
    s_lo[0] = lo
    s_n[0] = n
    s_stage[0] = 0
    while top >= 0:
        cl = s_lo[top]
        cn = s_n[top]
        if cn <= 128:
            vals[nv] = _pairwise_leaf(a, cl, cn)
            nv += 1
            top -= 1
            continue
        n2 = cn // 2
        n2 -= n2 % 8
        st = s_stage[top]
        if st == 0:  # the left half first
            s_stage[top] = 1
            top += 1
            s_lo[top] = cl
            s_n[top] = n2
            s_stage[top] = 0
        elif st == 1:  # then the right half
            s_stage[top] = 2
            top += 1
            s_lo[top] = cl + n2
            s_n[top] = cn - n2
            s_stage[top] = 0
        else:  # both done: left + right
            nv -= 1
            vals[nv - 1] = vals[nv - 1] + vals[nv]
            top -= 1
    return float(vals[0])


@njit
def nb_prior_dev2(q: FloatArray, idx: IntArray, mean: FloatArray, var: FloatArray) -> float:  # pragma: no cover - compiled
    """Σ dev² / var over the DOFs idx, dev = q[idx] − mean wrapped to (−π, π] (as
    ``np.angle(np.exp(1j · x))``: atan2(sin x, cos x)), summed in numpy's pairwise order:
    ``chains.prior_cost``'s sum. Bit for bit with the C library's atan2, sin and cos; numpy's
    wrap can differ from those by an ulp (seen on an AMD EPYC VM with AVX-512)."""
    n = idx.shape[0]
    t = np.empty(n)
    for i in range(n):
        x = q[idx[i]] - mean[i]
        dev = np.arctan2(np.sin(x), np.cos(x))
        t[i] = dev * dev / var[i]
    return nb_pairwise_sum(t, 0, n)


@njit
def nb_update_state(
    lab: IntArray, marker_segment: IntArray, dof_segment: IntArray, has_markers: BoolArray, resid: FloatArray,
    gap: int, reacq_after_frames: int, seg_lost: BoolArray, miss: IntArray, resid_ms: FloatArray,
    frozen_dofs: BoolArray, frozen_markers: BoolArray,
) -> tuple[int, float]:  # pragma: no cover - compiled
    """The bookkeeping of ``Labeler._update_state`` after a frame's fit, in place.

    seg_lost, miss, resid_ms (M,) are updated; frozen_dofs (D,) / frozen_markers (M,) receive the
    entries of segments with markers but none labeled. Returns (segments re-acquired, this frame's
    fit RMS in mm over the labeled markers with a finite residual, NaN if none)."""
    n_seg = has_markers.shape[0]
    m = lab.shape[0]
    seen = np.zeros(n_seg, dtype=np.bool_)
    min_miss = np.full(n_seg, 10**9, dtype=np.int64)
    for k in range(m):
        s = marker_segment[k]
        if lab[k] >= 0:
            seen[s] = True
        if miss[k] < min_miss[s]:
            min_miss[s] = miss[k]
    n_back = 0
    for s in range(n_seg):
        if seg_lost[s] and seen[s]:
            n_back += 1
            seg_lost[s] = False
        if has_markers[s] and not seen[s] and min_miss[s] + gap >= reacq_after_frames:
            seg_lost[s] = True
    sq = np.empty(m)
    n_upd = np.int64(0)  # int64 from the start, not literal 0: see nb_pairwise_sum
    for k in range(m):
        if lab[k] >= 0 and np.isfinite(resid[k]):
            r2 = resid[k] * resid[k]
            sq[n_upd] = min(r2, 900.0)
            n_upd += 1
            resid_ms[k] = 0.95 * resid_ms[k] + 0.05 * min(r2, 400.0)
    rms = np.nan
    if n_upd > 0:
        rms = np.sqrt(nb_pairwise_sum(sq, 0, n_upd) / n_upd)
    for k in range(m):
        if lab[k] >= 0:
            miss[k] = 0
        else:
            miss[k] += gap
        s = marker_segment[k]
        frozen_markers[k] = has_markers[s] and not seen[s]
    for i in range(dof_segment.shape[0]):
        s = dof_segment[i]
        frozen_dofs[i] = has_markers[s] and not seen[s]
    return n_back, rms


def update_state_numpy(
    lab: IntArray, marker_segment: IntArray, dof_segment: IntArray, has_markers: BoolArray, resid: FloatArray,
    gap: int, reacq_after_frames: int, seg_lost: BoolArray, miss: IntArray, resid_ms: FloatArray,
    frozen_dofs: BoolArray, frozen_markers: BoolArray,
) -> tuple[int, float]:
    """Reference of ``nb_update_state`` (the numpy code of ``Labeler._update_state``)."""
    n_seg = has_markers.shape[0]
    lm = lab >= 0
    seen = np.bincount(marker_segment[lm], minlength=n_seg) > 0
    back = seg_lost & seen
    n_back = int(back.sum())
    seg_lost &= ~back
    seg_mask = marker_segment[None, :] == np.arange(n_seg)[:, None]
    min_miss = np.where(seg_mask, miss[None, :], 10**9).min(axis=1)
    seg_lost |= has_markers & ~seen & (min_miss + gap >= reacq_after_frames)
    upd = lm & np.isfinite(resid)
    rms = float("nan")
    if upd.any():
        rms = float(np.sqrt(np.mean(np.minimum(resid[upd] ** 2, 900.0))))
    resid_ms[upd] = 0.95 * resid_ms[upd] + 0.05 * np.minimum(resid[upd] ** 2, 400.0)
    miss[lm] = 0
    miss[~lm] += gap
    frozen_seg = has_markers & ~seen
    frozen_dofs[:] = frozen_seg[dof_segment]
    frozen_markers[:] = frozen_seg[marker_segment]
    return n_back, rms


@njit
def nb_rigid_consistency(
    lab: IntArray, points: FloatArray, pair_a: IntArray, pair_b: IntArray, pair_d: FloatArray,
    resid_ms: FloatArray, rigid_tol_mm: float,
) -> int:  # pragma: no cover - compiled
    """``Labeler._rigid_consistency``: while labeled pairs on one rigid body break their model
    distance (beyond max(rigid_tol, 3·residual RMS)), drop the marker in the most broken pairs
    (ties: the larger total error, then the higher index). lab is changed in place; returns the
    number of labels dropped."""
    p = pair_a.shape[0]
    m = lab.shape[0]
    err = np.zeros(p)
    bad = np.zeros(p, dtype=np.bool_)
    n_bad = 0
    for k in range(p):
        a = lab[pair_a[k]]
        b = lab[pair_b[k]]
        if a < 0 or b < 0:
            continue
        dx = points[a, 0] - points[b, 0]
        dy = points[a, 1] - points[b, 1]
        dz = points[a, 2] - points[b, 2]
        err[k] = abs(np.sqrt(dx * dx + dy * dy + dz * dz) - pair_d[k])
        tol = max(rigid_tol_mm, 3.0 * np.sqrt(max(resid_ms[pair_a[k]], resid_ms[pair_b[k]])))
        if err[k] > tol:
            bad[k] = True
            n_bad += 1
    dropped = 0
    cnt = np.zeros(m, dtype=np.int64)
    tot_a = np.zeros(m)
    tot_b = np.zeros(m)
    while n_bad > 0:
        cnt[:] = 0
        tot_a[:] = 0.0
        tot_b[:] = 0.0
        for k in range(p):
            if bad[k]:
                cnt[pair_a[k]] += 1
                cnt[pair_b[k]] += 1
                tot_a[pair_a[k]] += err[k]
                tot_b[pair_b[k]] += err[k]
        worst = 0
        for i in range(1, m):  # the last of the (cnt, tot) lexicographic order, stable
            ti = tot_a[i] + tot_b[i]
            tw = tot_a[worst] + tot_b[worst]
            if cnt[i] > cnt[worst] or (cnt[i] == cnt[worst] and ti >= tw):
                worst = i
        lab[worst] = -1
        dropped += 1
        for k in range(p):
            if bad[k] and (pair_a[k] == worst or pair_b[k] == worst):
                bad[k] = False
                n_bad -= 1
    return dropped


def rigid_consistency_numpy(
    lab: IntArray, points: FloatArray, pair_a: IntArray, pair_b: IntArray, pair_d: FloatArray,
    resid_ms: FloatArray, rigid_tol_mm: float,
) -> int:
    """Reference of ``nb_rigid_consistency`` (the numpy code of ``Labeler._rigid_consistency``)."""
    if pair_a.size == 0:
        return 0
    a = lab[pair_a]
    b = lab[pair_b]
    ok = (a >= 0) & (b >= 0)
    if not ok.any():
        return 0
    err = np.zeros(pair_a.size)
    err[ok] = np.abs(np.linalg.norm(points[a[ok]] - points[b[ok]], axis=1) - pair_d[ok])
    tol = np.maximum(rigid_tol_mm, 3.0 * np.sqrt(np.maximum(resid_ms[pair_a], resid_ms[pair_b])))
    bad = ok & (err > tol)
    dropped = 0
    m = lab.shape[0]
    while bad.any():
        cnt = np.bincount(pair_a[bad], minlength=m) + np.bincount(pair_b[bad], minlength=m)
        tot = np.bincount(pair_a[bad], weights=err[bad], minlength=m) + np.bincount(
            pair_b[bad], weights=err[bad], minlength=m)
        worst = int(np.lexsort((tot, cnt))[-1])
        lab[worst] = -1
        dropped += 1
        bad &= (pair_a != worst) & (pair_b != worst)
    return dropped


@njit
def _tight_sigma_one(base: float, resid_ms: float, rms_ema: float, sigma_tight_mm: float, subject_rms_factor: float,
                     resid_factor: float) -> float:  # pragma: no cover - compiled
    """One marker's round-2 sigma: from its residual history, floored by the subject's fit RMS, capped."""
    floor = max(max(sigma_tight_mm, base), subject_rms_factor * rms_ema)
    s = max(floor, resid_factor * np.sqrt(resid_ms))
    return float(min(s, max(4.0 * sigma_tight_mm + base, floor)))


@njit
def nb_tight_sigma(
    m: IntArray, base_sigma: FloatArray, resid_ms: FloatArray, rms_ema: float, sigma_tight_mm: float,
    subject_rms_factor: float, resid_factor: float,
) -> FloatArray:  # pragma: no cover - compiled
    """``Labeler._tight_sigma`` for the markers m (``_tight_sigma_one`` each)."""
    out = np.empty(m.shape[0])
    for i in range(m.shape[0]):
        k = m[i]
        out[i] = _tight_sigma_one(base_sigma[k], resid_ms[k], rms_ema, sigma_tight_mm, subject_rms_factor,
                                  resid_factor)
    return out


@njit
def nb_round2_sigma(
    m: IntArray, marker_segment: IntArray, n_segments: int, miss: IntArray, base_sigma: FloatArray,
    resid_ms: FloatArray, rms_ema: float, sigma_tight_mm: float, subject_rms_factor: float, resid_factor: float,
    reacq_growth_mm: float, reacq_cap_mm: float,
) -> FloatArray:  # pragma: no cover - compiled
    """``Labeler._round2_sigma``: the tight sigma, widened (in quadrature) by the time unseen for
    markers whose segment had no marker seen last frame."""
    out = nb_tight_sigma(m, base_sigma, resid_ms, rms_ema, sigma_tight_mm, subject_rms_factor, resid_factor)
    measured = np.zeros(n_segments, dtype=np.bool_)
    for k in range(miss.shape[0]):
        if miss[k] == 0:
            measured[marker_segment[k]] = True
    for i in range(m.shape[0]):
        k = m[i]
        extra = 0.0
        if not measured[marker_segment[k]]:
            extra = min(reacq_growth_mm * float(min(miss[k], 10**4)), reacq_cap_mm)
        out[i] = np.sqrt(out[i] * out[i] + extra * extra)
    return out


@njit
def _dofs_determined(s: int, dof_start: IntArray, dof_count: IntArray,
                     determined: BoolArray) -> bool:  # pragma: no cover - compiled
    """Whether every DOF of segment s is determined (determined: the fit's ``dof_determined``)."""
    for k in range(dof_start[s], dof_start[s] + dof_count[s]):  # noqa: SIM110 - numba compiles the explicit loop
        if not determined[k]:
            return False
    return True


@njit
def nb_group_selection(
    group_start: IntArray, group_members: IntArray, group_seg: IntArray, parent: IntArray, dof_start: IntArray,
    dof_count: IntArray, determined: BoolArray, miss: IntArray, lab: IntArray, frame_index: int,
    reacq_after_frames: int, long_lost_frames: int, long_lost_every: int, audit_frames: int, eager: bool,
) -> tuple[BoolArray, BoolArray, BoolArray, BoolArray, IntArray]:  # pragma: no cover - compiled
    """The groups ``Labeler._search_lost_segments`` looks at this frame: (lost, audit, add_only,
    check_mirror, n_lab), each (G,).

    Group g's markers are group_members[group_start[g] : group_start[g + 1]], on segment
    group_seg[g] (parent: the skeleton's). Lost: all unseen for reacq_after_frames (if unseen for
    long_lost_frames or more, only on every long_lost_every-th frame, staggered); audited: partly
    labeled, size >= 2, every audit_frames-th frame (staggered), and on the frames between while the
    fit leaves a DOF of its segment undetermined and none of its parent's (determined (D,), the
    fit's ``dof_determined``: the labels it has do not fix the segment's pose, so the predictions of
    its other markers cannot be trusted, and only the search about the joint centre, which the
    parent places, finds them); add_only: audited on such a frame between, where the search may add
    markers to the group's labels but not move them; mirror-checked: three or more labeled, not
    lost, on the audit frames. ``eager`` (right after a boot): every frame is an audit frame."""
    ng = group_start.shape[0] - 1
    lost = np.zeros(ng, dtype=np.bool_)
    audit = np.zeros(ng, dtype=np.bool_)
    add_only = np.zeros(ng, dtype=np.bool_)
    mirror = np.zeros(ng, dtype=np.bool_)
    n_lab = np.zeros(ng, dtype=np.int64)
    every = max(long_lost_every, 1)
    aud = max(audit_frames, 1)
    for g in range(ng):
        gmin = 10**9
        nl = 0
        for j in range(group_start[g], group_start[g + 1]):
            k = group_members[j]
            if miss[k] < gmin:
                gmin = miss[k]
            if lab[k] >= 0:
                nl += 1
        size = group_start[g + 1] - group_start[g]
        n_lab[g] = nl
        due = eager or (frame_index + g) % aud == 0
        lo = gmin >= reacq_after_frames and (gmin < long_lost_frames or (frame_index + g) % every == 0)
        lost[g] = lo
        if nl > 0 and nl < size and size >= 2:
            s = group_seg[g]
            p = parent[s]
            if due:
                audit[g] = True
            elif not _dofs_determined(s, dof_start, dof_count, determined) and (
                p < 0 or _dofs_determined(p, dof_start, dof_count, determined)
            ):
                audit[g] = True
                add_only[g] = True
        mirror[g] = due and nl >= 3 and not lo
    return lost, audit, add_only, mirror, n_lab


@njit
def nb_lone_labels(group_start: IntArray, group_members: IntArray, lab: IntArray,
                   exclude: int) -> IntArray:  # pragma: no cover - compiled
    """``Labeler._lone_labels``: the labeled markers (sorted) of every group other than ``exclude``
    that has exactly one labeled marker."""
    keep = np.zeros(lab.shape[0], dtype=np.bool_)
    for g in range(group_start.shape[0] - 1):
        if g == exclude:
            continue
        nl = 0
        last = -1
        for j in range(group_start[g], group_start[g + 1]):
            if lab[group_members[j]] >= 0:
                nl += 1
                last = group_members[j]
        if nl == 1:
            keep[last] = True
    return np.flatnonzero(keep).astype(np.int64)


@njit
def _det3(a: FloatArray, i: int, j: int, k: int) -> float:  # pragma: no cover - compiled
    d: float = (a[i, 0] * (a[j, 1] * a[k, 2] - a[j, 2] * a[k, 1])
            - a[i, 1] * (a[j, 0] * a[k, 2] - a[j, 2] * a[k, 0])
            + a[i, 2] * (a[j, 0] * a[k, 1] - a[j, 1] * a[k, 0]))
    return d


@njit
def _mirror_image(rel_m: FloatArray, mi: IntArray, rel_p: FloatArray, pi: IntArray, n: Index,
                  chiral_min: float) -> bool:  # pragma: no cover - compiled
    """Whether points rel_p[pi[:n]] are a mirror image of model markers rel_m[mi[:n]] (both about
    the joint centre): the handedness of the model's widest triple (cofactor determinants)."""
    best = 0.0
    sign = 0.0
    for a in range(n):
        for b in range(a + 1, n):
            for c in range(b + 1, n):
                ma, mb, mc = mi[a], mi[b], mi[c]
                det_m = _det3(rel_m, ma, mb, mc)
                na = np.sqrt(rel_m[ma, 0] ** 2 + rel_m[ma, 1] ** 2 + rel_m[ma, 2] ** 2)
                nb = np.sqrt(rel_m[mb, 0] ** 2 + rel_m[mb, 1] ** 2 + rel_m[mb, 2] ** 2)
                nc = np.sqrt(rel_m[mc, 0] ** 2 + rel_m[mc, 1] ** 2 + rel_m[mc, 2] ** 2)
                scale = na * nb * nc
                if scale > 0 and abs(det_m) / scale > max(best, chiral_min):
                    best = abs(det_m) / scale
                    sign = det_m * _det3(rel_p, pi[a], pi[b], pi[c])
    return sign < 0


@njit
def nb_mirrored(rel_m: FloatArray, rel_p: FloatArray, chiral_min: float) -> bool:  # pragma: no cover - compiled
    """``reacquire.mirrored``: whether points (K, 3) about the joint centre are a mirror image of
    the model's (K, 3), row for row."""
    rows = np.arange(rel_m.shape[0])
    return _mirror_image(rel_m, rows, rel_p, rows, rel_m.shape[0], chiral_min)


@njit
def nb_shell(centre: FloatArray, model: FloatArray, points: FloatArray, available: BoolArray, tol_mm: float,
             cos_min: float) -> tuple[IntArray, BoolArray, bool]:  # pragma: no cover - compiled
    """``reacquire.search_segment``'s candidate test: (idx, shell, any). idx = the available points'
    indices; shell (K, len(idx)): point idx[i] lies within ``tol_mm`` of the sphere of model
    marker j's radius about ``centre`` and within the angle of cosine ``cos_min`` of its
    direction (a marker at the centre takes any direction)."""
    k = model.shape[0]
    idx = np.flatnonzero(available).astype(np.int64)
    n = idx.shape[0]
    shell = np.zeros((k, n), dtype=np.bool_)
    found = False
    for j in range(k):
        mx = model[j, 0] - centre[0]
        my = model[j, 1] - centre[1]
        mz = model[j, 2] - centre[2]
        rm = np.sqrt(mx * mx + my * my + mz * mz)
        for i in range(n):
            p = idx[i]
            px = points[p, 0] - centre[0]
            py = points[p, 1] - centre[1]
            pz = points[p, 2] - centre[2]
            rp = np.sqrt(px * px + py * py + pz * pz)
            if not abs(rp - rm) < tol_mm:
                continue
            if rm > 1e-6 and not (mx * px + my * py + mz * pz) / max(rm * rp, 1e-9) > cos_min:
                continue
            shell[j, i] = True
            found = True
    return idx, shell, found


@njit
def _median(v: FloatArray) -> float:  # pragma: no cover - compiled
    """numpy's median of a non-empty vector (the middle value, or the mean of the middle two)."""
    w = np.sort(v)
    n = w.shape[0]
    h = n // 2
    if n % 2:
        return float(w[h])
    return float((w[h - 1] + w[h]) / 2.0)


@njit
def nb_rigid_check(
    lab: IntArray, points: FloatArray, new: IntArray, pred: FloatArray, tight: FloatArray, marker_segment: IntArray,
    marker_local: FloatArray, resid_ms: FloatArray, gate_chi2: float, rigid_tol_mm: float,
) -> None:  # pragma: no cover - compiled
    """``Labeler._rigid_check``, in place on lab: each re-acquired marker new[k] (in order) is
    dropped when the median error of its distances to the other labeled markers of its segment
    exceeds max(rigid_tol_mm, 3·sqrt(median of their mean-square residuals)); alone on its
    segment, when it lies outside the tight gate (sigma tight[k]) about its prediction pred[k]."""
    m = lab.shape[0]
    errs = np.empty(m)
    rms = np.empty(m)
    for k in range(new.shape[0]):
        mk = new[k]
        s = marker_segment[mk]
        pm = lab[mk]
        n = 0
        for o in range(m):
            if o == mk or marker_segment[o] != s or lab[o] < 0:
                continue
            po = lab[o]
            dx = points[pm, 0] - points[po, 0]
            dy = points[pm, 1] - points[po, 1]
            dz = points[pm, 2] - points[po, 2]
            ex = marker_local[mk, 0] - marker_local[o, 0]
            ey = marker_local[mk, 1] - marker_local[o, 1]
            ez = marker_local[mk, 2] - marker_local[o, 2]
            errs[n] = abs(np.sqrt(dx * dx + dy * dy + dz * dz) - np.sqrt(ex * ex + ey * ey + ez * ez))
            rms[n] = resid_ms[o]
            n += 1
        if n == 0:
            dx = points[pm, 0] - pred[k, 0]
            dy = points[pm, 1] - pred[k, 1]
            dz = points[pm, 2] - pred[k, 2]
            if (dx * dx + dy * dy + dz * dz) / (tight[k] * tight[k]) >= gate_chi2:
                lab[mk] = -1
            continue
        tol = max(rigid_tol_mm, 3.0 * np.sqrt(_median(rms[:n])))
        if _median(errs[:n]) > tol:
            lab[mk] = -1


def rigid_check_numpy(
    lab: IntArray, points: FloatArray, new: IntArray, pred: FloatArray, tight: FloatArray, seg_markers: list[IntArray],
    marker_segment: IntArray, marker_local: FloatArray, resid_ms: FloatArray, gate_chi2: float, rigid_tol_mm: float,
) -> None:
    """Reference of ``nb_rigid_check`` (the numpy code of ``Labeler._rigid_check``)."""
    for k, mk in enumerate(new):
        s = int(marker_segment[mk])
        others = [int(o) for o in seg_markers[s] if o != mk and lab[o] >= 0]
        if not others:
            d2 = float(np.sum((points[lab[mk]] - pred[k]) ** 2)) / float(tight[k]) ** 2
            if d2 >= gate_chi2:
                lab[mk] = -1  # nothing to check it against and far: the group search decides
            continue
        p = points[lab[mk]]
        errs = [
            abs(float(np.linalg.norm(p - points[lab[o]])) - float(np.linalg.norm(marker_local[mk] - marker_local[o])))
            for o in others
        ]
        # a segment whose labeled markers already sit X mm off the model (an uncalibrated
        # thorax) tolerates distance errors of that size in a marker coming back
        tol = max(rigid_tol_mm, 3.0 * float(np.sqrt(np.median(resid_ms[others]))))
        if float(np.median(errs)) > tol:
            lab[mk] = -1


@njit
def nb_pose_markers(lab: IntArray, points: FloatArray, model: FloatArray) -> tuple[FloatArray, FloatArray, float]:
    """``FrameProcessor._subject_pose``'s per-marker figures: (markers (M, 3): each labeled marker's
    point, NaN rows unlabeled; residuals (M,): its distance to the fitted model marker, NaN
    unlabeled; RMS of those residuals, NaN when none), as ``pose_markers_numpy`` computes them."""
    m = lab.shape[0]
    markers = np.full((m, 3), np.nan)
    resid = np.full(m, np.nan)
    sq = np.empty(m)
    n = np.int64(0)  # not literal 0: see nb_pairwise_sum
    for k in range(m):
        p = lab[k]
        if p < 0:
            continue
        x = points[p, 0]
        y = points[p, 1]
        z = points[p, 2]
        markers[k, 0] = x
        markers[k, 1] = y
        markers[k, 2] = z
        dx = x - model[k, 0]
        dy = y - model[k, 1]
        dz = z - model[k, 2]
        r = np.sqrt(dx * dx + dy * dy + dz * dz)
        resid[k] = r
        sq[n] = r * r
        n += 1
    rms = np.sqrt(nb_pairwise_sum(sq, 0, n) / n) if n else np.nan
    return markers, resid, rms


def pose_markers_numpy(lab: IntArray, points: FloatArray, model: FloatArray) -> tuple[FloatArray, FloatArray, float]:
    """Reference of ``nb_pose_markers`` (the numpy code of ``FrameProcessor._subject_pose``)."""
    m = lab.shape[0]
    markers = np.full((m, 3), np.nan)
    lm = lab >= 0
    markers[lm] = points[lab[lm]]
    resid = np.full(m, np.nan)
    resid[lm] = np.linalg.norm(markers[lm] - model[lm], axis=1)
    rms = float(np.sqrt(np.mean(resid[lm] ** 2))) if lm.any() else float("nan")
    return markers, resid, rms


@njit
def nb_valid_points(points: FloatArray, max_abs: float) -> tuple[BoolArray, int]:
    """(valid (N,), invalid count): a point is valid when every coordinate's magnitude is below
    ``max_abs`` (NaN is not)."""
    n = points.shape[0]
    valid = np.empty(n, dtype=np.bool_)
    bad = 0
    for i in range(n):
        ok = abs(points[i, 0]) < max_abs and abs(points[i, 1]) < max_abs and abs(points[i, 2]) < max_abs
        valid[i] = ok
        if not ok:
            bad += 1
    return valid, bad


@njit
def nb_finite_rows(points: FloatArray) -> tuple[BoolArray, int]:
    """(finite (N,), count of rows that are not): a row is finite when all three coordinates are
    (``np.isfinite(points).all(axis=1)``)."""
    n = points.shape[0]
    out = np.empty(n, dtype=np.bool_)
    bad = 0
    for i in range(n):
        ok = np.isfinite(points[i, 0]) and np.isfinite(points[i, 1]) and np.isfinite(points[i, 2])
        out[i] = ok
        if not ok:
            bad += 1
    return out, bad


@njit
def nb_all_finite(q: FloatArray, x: FloatArray) -> bool:
    """Whether every entry of q (D,) and x (M, 3) is finite (``np.isfinite(q).all() and
    np.isfinite(x).all()``)."""
    for i in range(q.shape[0]):
        if not np.isfinite(q[i]):
            return False
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            if not np.isfinite(x[i, j]):
                return False
    return True


@njit
def nb_round1_free(lab: IntArray, miss: IntArray, reacq_after: int) -> IntArray:
    """The markers round 1 assigns: unlabeled and unseen for fewer than ``reacq_after`` frames
    (``np.flatnonzero((lab < 0) & (miss < reacq_after))``)."""
    n = 0
    for k in range(lab.shape[0]):
        if lab[k] < 0 and miss[k] < reacq_after:
            n += 1
    out = np.empty(n, dtype=np.int64)
    j = 0
    for k in range(lab.shape[0]):
        if lab[k] < 0 and miss[k] < reacq_after:
            out[j] = k
            j += 1
    return out


@njit
def nb_round2_split(
    lab: IntArray, amb: BoolArray, forced: IntArray, has_forced: bool, claimed: BoolArray
) -> tuple[IntArray, IntArray]:
    """Which round-1 labels stand (``Labeler.step``): a label kept by its id (``has_forced`` and
    ``lab == forced``) or unambiguous. The others are cleared in ``lab``, the kept points are marked
    in ``claimed``. Returns (a copy of ``lab`` after that, the cleared markers' indices)."""
    m = lab.shape[0]
    redo_mask = np.zeros(m, dtype=np.bool_)
    n_redo = 0
    for k in range(m):
        p = lab[k]
        if p >= 0 and ((has_forced and p == forced[k]) or not amb[k]):
            claimed[p] = True
        else:
            lab[k] = -1
            redo_mask[k] = True
            n_redo += 1
    redo = np.empty(n_redo, dtype=np.int64)
    j = 0
    for k in range(m):
        if redo_mask[k]:
            redo[j] = k
            j += 1
    return lab.copy(), redo


@njit
def nb_same_labels(a: IntArray, b: IntArray) -> bool:
    """``np.array_equal(a, b)`` for two label arrays."""
    if a.shape[0] != b.shape[0]:
        return False
    for k in range(a.shape[0]):  # noqa: SIM110 - numba compiles the explicit loop
        if a[k] != b[k]:
            return False
    return True


@njit
def nb_bad_residuals(lab: IntArray, res: FloatArray, limit: FloatArray) -> tuple[BoolArray, int]:
    """(bad (M,), count): labeled markers whose residual is finite and over its limit
    (``(lab >= 0) & np.isfinite(res) & (res > limit)``)."""
    m = lab.shape[0]
    bad = np.empty(m, dtype=np.bool_)
    n = 0
    for k in range(m):
        b = lab[k] >= 0 and np.isfinite(res[k]) and res[k] > limit[k]
        bad[k] = b
        if b:
            n += 1
    return bad, n


@njit
def nb_any(b: BoolArray) -> bool:
    """``b.any()`` for a small mask (numpy's reduction costs a few µs per call)."""
    for k in range(b.shape[0]):  # noqa: SIM110 - numba compiles the explicit loop
        if b[k]:
            return True
    return False


@njit
def nb_claim(lab: IntArray, claimed: BoolArray, watch: IntArray) -> tuple[int, bool]:
    """``claimed[lab[lab >= 0]] = True`` in place; returns the number of labeled markers and
    whether any marker of ``watch`` (indices) is labeled. A label beyond ``claimed`` raises
    IndexError, as numpy's indexing would (compiled code does not check bounds by itself)."""
    n = 0
    for m in range(lab.shape[0]):
        p = lab[m]
        if p >= 0:
            if p >= claimed.shape[0]:
                raise IndexError("a label beyond the points")
            claimed[p] = True
            n += 1
    seen = False
    for k in range(watch.shape[0]):
        if lab[watch[k]] >= 0:
            seen = True
            break
    return n, seen


@njit
def nb_count_false(b: BoolArray) -> int:
    """``np.count_nonzero(~b)``."""
    n = 0
    for k in range(b.shape[0]):
        if not b[k]:
            n += 1
    return n


@njit
def nb_unclaimed_rows(points: FloatArray, claimed: BoolArray, keep: BoolArray) -> FloatArray:
    """``points[~claimed & keep]``: (K, 3), a new array."""
    n = 0
    for k in range(points.shape[0]):
        if keep[k] and not claimed[k]:
            n += 1
    out = np.empty((n, 3))
    r = 0
    for k in range(points.shape[0]):
        if keep[k] and not claimed[k]:
            out[r, 0] = points[k, 0]
            out[r, 1] = points[k, 1]
            out[r, 2] = points[k, 2]
            r += 1
    return out


@njit
def nb_reacquired(col: IntArray, miss: IntArray, m: IntArray, reacq_after: int) -> tuple[BoolArray, int]:
    """(mask, count) of the round-2 labels that re-acquire a marker: labeled, and marker ``m[i]``
    unseen for at least ``reacq_after`` frames (``(col >= 0) & (miss[m] >= reacq_after)``)."""
    out = np.empty(col.shape[0], dtype=np.bool_)
    n = 0
    for i in range(col.shape[0]):
        r = col[i] >= 0 and miss[m[i]] >= reacq_after
        out[i] = r
        if r:
            n += 1
    return out, n


@njit
def nb_reject_limit(
    base_sigma: FloatArray, resid_ms: FloatArray, rms_ema: float, sigma_tight_mm: float, subject_rms_factor: float,
    resid_factor: float, reject_sigma: float, floor_mm: float,
) -> FloatArray:
    """Every marker's residual limit after the fit: ``np.maximum(reject_sigma * tight sigma,
    floor_mm)`` with the tight sigma of ``nb_tight_sigma`` (NaN stays NaN, as in numpy)."""
    m = base_sigma.shape[0]
    sig = nb_tight_sigma(np.arange(m), base_sigma, resid_ms, rms_ema, sigma_tight_mm, subject_rms_factor,
                         resid_factor)
    out = np.empty(m)
    for k in range(m):
        v = reject_sigma * sig[k]
        out[k] = floor_mm if floor_mm > v else v
    return out


def round1_rows_numpy(
    pred_markers: FloatArray, m: IntArray, base_sigma: FloatArray, any_vouched: bool, vouched: BoolArray,
    resid_ms: FloatArray, sigma_tight_mm: float, miss: IntArray, gap: int, sigma_pred_mm: float, growth_mm: float,
    cap_mm: float, rms_ema: float, subject_rms_factor: float, resid_factor: float, wide_ms: float,
) -> tuple[FloatArray, FloatArray]:
    """Round 1's rows of ``Labeler.step`` for markers m: their predicted positions (k, 3) and gate
    sigmas (k,) (the reference of ``nb_round1_rows``).

    The noise sigma is the marker's own. For a marker a chain search placed (``vouched``, until it
    is next unlabeled) it is widened by twice the part of its residual history above the tight
    floor: a model marker 30 mm off its subject's marker keeps its label through round 1 instead of
    being dropped and pulling its segment away. Any other marker whose residual history (mean
    square, mm²) is above ``wide_ms`` gets at least its round-2 sigma (``nb_tight_sigma``, capped
    as there, so a wrong label's history cannot widen its own gate further than round 2 would):
    the Robo thorax's CLAV, 28 mm off its model marker, is then labeled in round 1, and round 2
    has nothing to add and no fit to redo. ``wide_ms`` is well above the tight floor: a marker
    whose fit was poor for a few frames (a kick, a re-acquisition) keeps its own sigma. The
    prediction's uncertainty is added as ``predict.prediction_sigma`` does, growing with the
    frames unseen (times ``gap``)."""
    b = base_sigma[m]
    v = resid_ms[m] - sigma_tight_mm**2
    if not any_vouched:
        base = b
        vch = np.zeros(m.size, dtype=bool)
    else:
        vch = vouched[m]
        excess = np.where(vch, np.maximum(v, 0.0), 0.0)
        base = np.sqrt(b**2 + 4.0 * excess)
    tight = nb_tight_sigma(np.ascontiguousarray(m, dtype=np.int64), base_sigma, resid_ms, rms_ema, sigma_tight_mm,
                           subject_rms_factor, resid_factor)
    with np.errstate(invalid="ignore"):
        wide = (resid_ms[m] > wide_ms) & ~vch
    base = np.where(wide, np.maximum(b, tight), base)
    unseen = np.minimum(miss[m], 10**4) * gap
    pred = np.minimum(sigma_pred_mm + growth_mm * unseen.astype(np.float64), cap_mm)
    out: FloatArray = np.sqrt(base * base + pred * pred)
    return pred_markers[m], out


@njit
def nb_round1_rows(
    pred_markers: FloatArray, m: IntArray, base_sigma: FloatArray, any_vouched: bool, vouched: BoolArray,
    resid_ms: FloatArray, sigma_tight_mm: float, miss: IntArray, gap: int, sigma_pred_mm: float, growth_mm: float,
    cap_mm: float, rms_ema: float, subject_rms_factor: float, resid_factor: float, wide_ms: float,
) -> tuple[FloatArray, FloatArray]:
    """``round1_rows_numpy`` in one call."""
    k = m.shape[0]
    rows = np.empty((k, 3))
    sig = np.empty(k)
    st2 = sigma_tight_mm * sigma_tight_mm
    for i in range(k):
        j = m[i]
        rows[i, 0] = pred_markers[j, 0]
        rows[i, 1] = pred_markers[j, 1]
        rows[i, 2] = pred_markers[j, 2]
        b = base_sigma[j]
        v = resid_ms[j] - st2
        if any_vouched and vouched[j]:
            e = 0.0 if v < 0.0 else v
            b = np.sqrt(b * b + 4.0 * e)
        elif resid_ms[j] > wide_ms:
            b = max(b, _tight_sigma_one(b, resid_ms[j], rms_ema, sigma_tight_mm, subject_rms_factor, resid_factor))
        p = min(sigma_pred_mm + growth_mm * float(min(miss[j], 10**4) * gap), cap_mm)
        sig[i] = np.sqrt(b * b + p * p)
    return rows, sig


@njit
def nb_observed(lab: IntArray, skip: BoolArray, points: FloatArray) -> FloatArray:
    """The solver's observation (M, 3): labeled markers not in ``skip`` at their points, the rest
    NaN (unseen)."""
    m = lab.shape[0]
    obs = np.full((m, 3), np.nan)
    for k in range(m):
        p = lab[k]
        if p >= 0 and not skip[k]:
            obs[k, 0] = points[p, 0]
            obs[k, 1] = points[p, 1]
            obs[k, 2] = points[p, 2]
    return obs


@njit
def nb_chain_due(
    lab: IntArray, miss: IntArray, seen_frames: IntArray, reacq_after_frames: int, history_frames: int,
    lost_frames: float,
) -> bool:  # pragma: no cover - compiled
    """``Labeler._search_lost_chains``'s first test: is some marker unlabeled, unseen for
    reacq_after_frames, and either never tracked for history_frames or lost for lost_frames?"""
    for k in range(lab.shape[0]):
        if lab[k] < 0 and miss[k] >= reacq_after_frames and (seen_frames[k] < history_frames or miss[k] >= lost_frames):
            return True
    return False


@njit
def nb_chain_groups(
    group_start: IntArray, group_members: IntArray, lab: IntArray, miss: IntArray, seen_frames: IntArray,
    chain_next: IntArray, group_parent: IntArray, frame_index: int, reacq_after_frames: int, history_frames: int,
    lost_frames: float,
) -> tuple[IntArray, IntArray]:  # pragma: no cover - compiled
    """``Labeler._search_lost_chains``'s first tests, per group: (the groups that pass, in order;
    labeled markers per group). A group passes when none of its markers is labeled and all have
    been unseen for reacq_after_frames, its next search is due (chain_next), its parent group (if
    any) has a label, and it was either never tracked for history_frames (some marker) or has
    been lost for lost_frames (every marker)."""
    ng = group_start.shape[0] - 1
    n_lab = np.zeros(ng, dtype=np.int64)
    gmin = np.empty(ng, dtype=np.int64)
    young = np.zeros(ng, dtype=np.bool_)
    for g in range(ng):
        lo = 10**9
        for j in range(group_start[g], group_start[g + 1]):
            k = group_members[j]
            if lab[k] >= 0:
                n_lab[g] += 1
            if miss[k] < lo:
                lo = miss[k]
            if seen_frames[k] < history_frames:
                young[g] = True
        gmin[g] = lo
    out = np.empty(ng, dtype=np.int64)
    n = 0
    for g in range(ng):
        if n_lab[g] != 0 or gmin[g] < reacq_after_frames or frame_index < chain_next[g]:
            continue
        pg = group_parent[g]
        if pg >= 0 and n_lab[pg] == 0:
            continue
        if not young[g] and gmin[g] < lost_frames:
            continue
        out[n] = g
        n += 1
    return out[:n].copy(), n_lab


@njit
def nb_min_joint_cos(seg_R: FloatArray, joint_seg: IntArray, joint_parent: IntArray,
                     rel0: FloatArray) -> float:  # pragma: no cover - compiled
    """``Labeler``'s pose test: the smallest cosine, over the joints j, of the angle by which the
    fit (seg_R (S, 3, 3), segment to world) turns segment joint_seg[j] relative to its parent
    joint_parent[j] away from its reference orientation rel0[j] (parent to segment, (J, 3, 3)):
    (trace(rel0ᵀ · R_parentᵀ · R_segment) − 1) / 2."""
    best = 1.0
    for j in range(joint_seg.shape[0]):
        s = joint_seg[j]
        p = joint_parent[j]
        tr = 0.0
        for a in range(3):
            for b in range(3):
                rel = 0.0
                for k in range(3):
                    rel += seg_R[p, k, a] * seg_R[s, k, b]
                tr += rel0[j, a, b] * rel
        c = (tr - 1.0) / 2.0
        if c < best:
            best = c
    return best


@njit
def nb_swap_due(
    lab: IntArray, miss: IntArray, pair_a: IntArray, pair_b: IntArray, due: BoolArray, period: IntArray,
    next_frame: IntArray, frame_index: int, every: int,
) -> int:  # pragma: no cover - compiled
    """``Labeler._audit_swaps``: the first pair k (both labeled) due for its audit (periodically,
    staggered by 5 frames per pair, but not before ``next_frame[k]``; flagged in ``due``; or both
    back after a miss: one marker coming back next to its tracked partner cannot take the
    partner's point), or −1. A pair with a marker unlabeled now or last frame has its backed-off
    period reset (``period`` 0, ``next_frame`` 0)."""
    for k in range(pair_a.shape[0]):
        a = pair_a[k]
        b = pair_b[k]
        unlabeled = lab[a] < 0 or lab[b] < 0
        if unlabeled or miss[a] > 0 or miss[b] > 0:
            period[k] = 0
            next_frame[k] = 0
        if unlabeled:
            continue
        periodic = (frame_index + 5 * k) % every == 0 and frame_index >= next_frame[k]
        if periodic or due[k] or (miss[a] > 0 and miss[b] > 0):
            return k
    return -1


@njit
def nb_chain_bookkeeping(
    lab: IntArray, seen_frames: IntArray, vouched: BoolArray, chain_fail: IntArray, group_start: IntArray,
    group_members: IntArray,
) -> bool:  # pragma: no cover - compiled
    """``Labeler._update_state``'s chain-search bookkeeping, in place: frames labeled since the boot,
    chain-search vouches dropped for markers not labeled now, and the back-off of groups with a
    label reset. Returns whether any marker is still vouched for."""
    any_vouched = False
    for k in range(lab.shape[0]):
        if lab[k] >= 0:
            seen_frames[k] += 1
            if vouched[k]:
                any_vouched = True
        else:
            vouched[k] = False
    for g in range(group_start.shape[0] - 1):
        if chain_fail[g] == 0:
            continue
        for i in range(group_start[g], group_start[g + 1]):
            if lab[group_members[i]] >= 0:
                chain_fail[g] = 0
                break
    return any_vouched


@njit
def nb_segment_combos(
    cands: IntArray, n_cands: IntArray, pts: FloatArray, model: FloatArray, rel_m: FloatArray, rel_p: FloatArray,
    dm: FloatArray, tol_mm: float, chiral_min: float,
) -> tuple[IntArray, FloatArray, IntArray]:  # pragma: no cover - compiled
    """``reacquire.search_segment``'s enumeration, compiled: every labeling in
    ``itertools.product`` order of the candidate lists (``cands[j, :n_cands[j]]``, −1 = none) with
    at least two markers, no point twice, every pairwise distance within ``tol_mm`` of the model's
    and (three or more markers) not a mirror image (``reacquire.mirrored``). Returns (markers
    labeled, sum of distances to the predictions, labeling) per kept labeling, in order."""
    k = cands.shape[0]
    total = 1
    for j in range(k):
        total *= n_cands[j]
    out_n = np.empty(total, dtype=np.int64)
    out_cost = np.empty(total)
    out_combo = np.empty((total, k), dtype=np.int64)
    idx = np.zeros(k, dtype=np.int64)
    combo = np.empty(k, dtype=np.int64)
    sel = np.empty(k, dtype=np.int64)
    picked = np.empty(k, dtype=np.int64)  # the points of the selected markers, in order
    f = 0
    for t in range(total):
        r = t
        for j in range(k - 1, -1, -1):
            idx[j] = r % n_cands[j]
            r //= n_cands[j]
        ns = np.int64(0)  # not literal 0: see nb_pairwise_sum
        for j in range(k):
            combo[j] = cands[j, idx[j]]
            if combo[j] >= 0:
                sel[ns] = j
                ns += 1
        if ns < 2:
            continue
        dup = False
        for a in range(ns):
            for b in range(a + 1, ns):
                if combo[sel[a]] == combo[sel[b]]:
                    dup = True
        if dup:
            continue
        worst = 0.0
        for a in range(ns):
            pa = combo[sel[a]]
            for b in range(a + 1, ns):
                pb = combo[sel[b]]
                dx = pts[pa, 0] - pts[pb, 0]
                dy = pts[pa, 1] - pts[pb, 1]
                dz = pts[pa, 2] - pts[pb, 2]
                e = abs(np.sqrt(dx * dx + dy * dy + dz * dz) - dm[sel[a], sel[b]])
                if e > worst:
                    worst = e
        if worst > tol_mm:
            continue
        if ns >= 3:
            for a in range(ns):
                picked[a] = combo[sel[a]]
            if _mirror_image(rel_m, sel, rel_p, picked, ns, chiral_min):
                continue
        cost = 0.0
        for a in range(ns):
            m = sel[a]
            p = combo[m]
            dx = pts[p, 0] - model[m, 0]
            dy = pts[p, 1] - model[m, 1]
            dz = pts[p, 2] - model[m, 2]
            cost += np.sqrt(dx * dx + dy * dy + dz * dz)
        out_n[f] = ns
        out_cost[f] = cost
        out_combo[f, :] = combo
        f += 1
    return out_n[:f], out_cost[:f], out_combo[:f]


@njit
def nb_exchanged(a: IntArray, b: IntArray, partner: IntArray) -> int:  # pragma: no cover - compiled
    """Where labelings a and b (K,) differ only by exchanging the points of one swap pair (markers
    x < y with partner[x] == y and partner[y] == x, both labeled): x; else −1."""
    x = -1
    y = -1
    for j in range(a.shape[0]):
        if a[j] != b[j]:
            if x < 0:
                x = j
            elif y < 0:
                y = j
            else:
                return -1
    if y < 0 or partner[x] != y or partner[y] != x:
        return -1
    if a[x] >= 0 and a[y] >= 0 and a[x] == b[y] and a[y] == b[x]:
        return x
    return -1


@njit
def nb_search_segment_ordered(
    centre: FloatArray, model: FloatArray, points: FloatArray, available: BoolArray, tol_mm: float, cos_min: float,
    single_max_mm: float, max_candidates: int, max_combinations: int, distinct_ratio: float, chiral_min: float,
    partner: IntArray,
) -> tuple[IntArray, int]:  # pragma: no cover - compiled
    """``reacquire.search_segment_ordered`` in one compiled call: (labels, tie_at), labels (K,)
    point index per model marker (−1 none) or an empty array where it returns None. partner (K,): each
    marker's swap partner in the segment (a pair a half turn exchanges, ``labeler._swap_pairs``),
    −1 none. When the two nearest labelings with the most markers differ only by exchanging the
    points of a swap pair (and no third comes as close), the points are right and only their order
    is in doubt: the nearer order is returned with tie_at = the pair's first marker (its partner is
    the other), for the pair's swap audit to decide by fit; else tie_at is −1. Any other tie is
    ambiguous. The steps, in the order of ``reacquire.search_segment_ordered``'s numpy reference: the
    shell test (``nb_shell``), at most ``max_candidates`` candidates per marker (nearest to the
    prediction first, ties in index order), a one-marker segment's single candidate within
    ``single_max_mm``, the bound on labelings, the enumeration (``nb_segment_combos``), and of the
    labelings with the most markers the one nearest the prediction unless the second is within
    ``distinct_ratio``."""
    k = model.shape[0]
    empty = np.empty(0, dtype=np.int64)
    if k == 0:
        return empty, -1
    idx, shell, any_shell = nb_shell(centre, model, points, available, tol_mm, cos_min)
    if not any_shell:
        return empty, -1
    n = idx.shape[0]
    pts = np.empty((n, 3))
    rel_p = np.empty((n, 3))
    for i in range(n):
        for c in range(3):
            pts[i, c] = points[idx[i], c]
            rel_p[i, c] = pts[i, c] - centre[c]
    rel_m = np.empty((k, 3))
    for j in range(k):
        for c in range(3):
            rel_m[j, c] = model[j, c] - centre[c]
    table = np.full((k, max_candidates + 1), -1, dtype=np.int64)
    n_cands = np.empty(k, dtype=np.int64)
    for j in range(k):
        cj = np.flatnonzero(shell[j])
        if cj.shape[0] > max_candidates:
            d = np.empty(cj.shape[0])
            for a in range(cj.shape[0]):
                dx = pts[cj[a], 0] - model[j, 0]
                dy = pts[cj[a], 1] - model[j, 1]
                dz = pts[cj[a], 2] - model[j, 2]
                d[a] = np.sqrt(dx * dx + dy * dy + dz * dz)
            cj = cj[np.argsort(d, kind="mergesort")[:max_candidates]]
        for a in range(cj.shape[0]):
            table[j, a] = cj[a]
        n_cands[j] = cj.shape[0] + 1  # and "none"
    if k == 1:
        if n_cands[0] != 2:
            return empty, -1
        p = table[0, 0]
        dx = pts[p, 0] - model[0, 0]
        dy = pts[p, 1] - model[0, 1]
        dz = pts[p, 2] - model[0, 2]
        if np.sqrt(dx * dx + dy * dy + dz * dz) > single_max_mm:
            return empty, -1
        out1 = np.empty(1, dtype=np.int64)
        out1[0] = idx[p]
        return out1, -1
    total = 1
    for j in range(k):
        total *= n_cands[j]
        if total > max_combinations:
            return empty, -1
    dm = np.empty((k, k))
    for a in range(k):
        for b in range(k):
            dx = model[a, 0] - model[b, 0]
            dy = model[a, 1] - model[b, 1]
            dz = model[a, 2] - model[b, 2]
            dm[a, b] = np.sqrt(dx * dx + dy * dy + dz * dz)
    n_sel, costs, combos = nb_segment_combos(table, n_cands, pts, model, rel_m, rel_p, dm, tol_mm, chiral_min)
    if n_sel.shape[0] == 0:
        return empty, -1
    top = n_sel.max()
    b1 = -1
    b2 = -1
    b3 = -1
    for f in range(n_sel.shape[0]):  # the three nearest with the most markers, ties in order (a stable sort)
        if n_sel[f] != top:
            continue
        if b1 < 0 or costs[f] < costs[b1]:
            b3 = b2
            b2 = b1
            b1 = f
        elif b2 < 0 or costs[f] < costs[b2]:
            b3 = b2
            b2 = f
        elif b3 < 0 or costs[f] < costs[b3]:
            b3 = f
    tie = -1
    if b2 >= 0 and costs[b1] > distinct_ratio * costs[b2]:
        # two labelings fit the segment's shape equally well: ambiguous, unless they differ only
        # in the order of a swap pair's two points and no third comes as close
        tie = nb_exchanged(combos[b1], combos[b2], partner)
        if tie < 0 or (b3 >= 0 and costs[b1] > distinct_ratio * costs[b3]):
            return empty, -1
    out = np.empty(k, dtype=np.int64)
    for j in range(k):
        c = combos[b1, j]
        out[j] = idx[c] if c >= 0 else -1
    return out, tie


@njit
def _joint_centre(s: int, parent: IntArray, pre_t: FloatArray, seg_R: FloatArray, seg_t: FloatArray,
                  out: FloatArray) -> None:  # pragma: no cover - compiled
    """World position of segment s's joint centre (its PRE-POSITION in the parent's frame)."""
    p = parent[s]
    for i in range(3):
        if p < 0:
            out[i] = pre_t[s, i]
        else:
            out[i] = seg_t[p, i] + (seg_R[p, i, 0] * pre_t[s, 0] + seg_R[p, i, 1] * pre_t[s, 1]
                                    + seg_R[p, i, 2] * pre_t[s, 2])


@njit
def nb_search_lost_segments(
    group_start: IntArray, group_members: IntArray, group_seg: IntArray, parent: IntArray, pre_t: FloatArray,
    marker_segment: IntArray, seg_R: FloatArray, seg_t: FloatArray, model: FloatArray, dof_start: IntArray,
    dof_count: IntArray, determined: BoolArray, points: FloatArray, lab: IntArray, taken: BoolArray, miss: IntArray,
    pose_doubt: BoolArray,
    frame_index: int, reacq_after_frames: int, long_lost_frames: int, long_lost_every: int, audit_frames: int,
    eager: bool, tol_mm: float, cos_min: float, single_max_mm: float, single_far_mm: float, max_candidates: int,
    max_combinations: int, distinct_ratio: float, chiral_min: float, swap_partner: IntArray, order_tie: BoolArray,
) -> IntArray:  # pragma: no cover - compiled
    """``Labeler._search_lost_segments`` in one compiled call (``_search_lost_segments_numpy`` is the
    reference): the groups of ``nb_group_selection``, the mirror test of the checked ones, then
    for every lost, audited or mirrored group in order a ``nb_search_segment_ordered`` about its joint
    centre among the points not taken (its own and other groups' lone labels competing), its
    labels replaced when the search explains more. determined (D,): the fit's ``dof_determined``
    (``nb_group_selection``). lab, taken, miss and pose_doubt are updated in place. swap_partner
    (M,): each marker's swap partner (−1 none); a group found with a swap pair's order in doubt
    (``nb_search_segment_ordered``) has both markers set in order_tie (M,). A one-marker group's
    single candidate must lie within single_max_mm of its prediction, or within single_far_mm once
    the marker has been unseen for long_lost_frames and its parent or the parent's parent has a
    marker labeled (``LabelerConfig.single_search_far_mm``).
    Returns the counts (audit relabels, lone labels taken, groups found, orders in doubt)."""
    counts = np.zeros(4, dtype=np.int64)
    lost, audit, add_only, mirror, n_lab = nb_group_selection(
        group_start, group_members, group_seg, parent, dof_start, dof_count, determined, miss, lab, frame_index,
        reacq_after_frames, long_lost_frames, long_lost_every, audit_frames, eager)
    ng = group_start.shape[0] - 1
    any_sel = False
    for g in range(ng):
        if lost[g] or audit[g] or mirror[g]:
            any_sel = True
            break
    if not any_sel:
        return counts
    centre = np.empty(3)
    flip = np.zeros(ng, dtype=np.bool_)
    for g in range(ng):
        if not mirror[g]:
            continue
        a, b = group_start[g], group_start[g + 1]
        _joint_centre(group_seg[g], parent, pre_t, seg_R, seg_t, centre)
        nl = 0
        for j in range(a, b):
            if lab[group_members[j]] >= 0:
                nl += 1
        rel_m = np.empty((nl, 3))
        rel_p = np.empty((nl, 3))
        r = 0
        for j in range(a, b):
            m = group_members[j]
            if lab[m] >= 0:
                for c in range(3):
                    rel_m[r, c] = model[m, c] - centre[c]
                    rel_p[r, c] = points[lab[m], c] - centre[c]
                r += 1
        flip[g] = nb_mirrored(rel_m, rel_p, chiral_min)
    n_pts = points.shape[0]
    avail = np.empty(n_pts, dtype=np.bool_)
    for g in range(ng):
        if not (lost[g] or audit[g] or flip[g]):
            continue
        a, b = group_start[g], group_start[g + 1]
        size = b - a
        had = np.empty(size, dtype=np.int64)
        gm = np.empty((size, 3))
        partner = np.full(size, -1, dtype=np.int64)  # swap partners, as positions in the group
        for j in range(size):
            m = group_members[a + j]
            had[j] = lab[m]
            for c in range(3):
                gm[j, c] = model[m, c]
            for j2 in range(size):
                if group_members[a + j2] == swap_partner[m]:
                    partner[j] = j2
        for i in range(n_pts):
            avail[i] = not taken[i]
        for j in range(size):
            if had[j] >= 0:
                avail[had[j]] = True  # this group's current picks compete in the search
        # points held by the lone label of another group compete too (see the reference)
        lone = nb_lone_labels(group_start, group_members, lab, g)
        for i in range(lone.shape[0]):
            avail[lab[lone[i]]] = True
        _joint_centre(group_seg[g], parent, pre_t, seg_R, seg_t, centre)
        smax = single_max_mm
        if size == 1 and miss[group_members[a]] >= long_lost_frames and single_far_mm > single_max_mm:
            # its joint centre placed: a marker labeled on its parent or the parent's parent
            p = parent[group_seg[g]]
            pp = parent[p] if p >= 0 else -1
            for m in range(lab.shape[0]):
                if lab[m] >= 0 and p >= 0 and (marker_segment[m] == p or marker_segment[m] == pp):
                    smax = single_far_mm
                    break
        found, tie = nb_search_segment_ordered(centre, gm, points, avail, tol_mm, cos_min, smax,
                                               max_candidates, max_combinations, distinct_ratio, chiral_min, partner)
        if found.shape[0] == 0:
            continue
        n_found = 0
        for j in range(size):
            if found[j] >= 0:
                n_found += 1
        if flip[g]:
            if n_found < n_lab[g]:
                continue  # a mirrored labeling is replaced by a proper one with as many markers
        elif not lost[g]:
            if n_found <= n_lab[g]:
                continue  # an audit keeps the current labels unless the search explains more markers
            if add_only[g]:
                moved = False
                for j in range(size):
                    if had[j] >= 0 and found[j] != had[j]:
                        moved = True
                if moved:
                    continue  # an audit between the audit frames only adds markers to the labels it has
        robbed = np.zeros(lone.shape[0], dtype=np.bool_)
        n_robbed = 0
        for i in range(lone.shape[0]):
            p = lab[lone[i]]  # a lone label: a point, never -1
            for j in range(size):
                if found[j] == p:
                    robbed[i] = True
                    n_robbed += 1
                    break
        if n_robbed and n_found < min(3, size):
            continue  # only a rigid labeling of the whole group or of three markers outranks a lone label
        if not lost[g]:
            for j in range(size):
                if had[j] >= 0 and found[j] != had[j]:
                    counts[0] += 1
                    break
        if n_robbed:
            for i in range(lone.shape[0]):
                if robbed[i]:
                    m = lone[i]
                    lab[m] = -1
                    if miss[m] < reacq_after_frames:
                        miss[m] = reacq_after_frames
                    pose_doubt[marker_segment[m]] = True
            counts[1] += n_robbed
        for j in range(size):
            if had[j] >= 0:
                taken[had[j]] = False
        for j in range(size):
            lab[group_members[a + j]] = found[j]
            if found[j] >= 0:
                taken[found[j]] = True
        counts[2] += 1
        if tie >= 0:
            counts[3] += 1
            order_tie[group_members[a + tie]] = True
            order_tie[group_members[a + partner[tie]]] = True
    return counts
