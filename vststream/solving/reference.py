"""The numpy reference of ``kernels.nb_fit``: the same algorithm, step by step, with numpy.

Slow (≈ ms per frame) and meant for tests: the numba kernel must give the same numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.linalg import solve_triangular

from vststream.kinematics.forward import Poses, forward
from vststream.kinematics.jacobian import (
    TangentLayout,
    canonical_state,
    marker_jacobian,
    retract,
    state_jacobian,
)
from vststream.kinematics.tree import Skeleton
from vststream.solving.kernels import (
    LAMBDA0,
    LAMBDA_DOWN,
    LAMBDA_MAX,
    LAMBDA_MIN,
    LAMBDA_UP,
    N_STATS,
    STAT_CONVERGED,
    STAT_COST,
    STAT_FRAC_DETERMINED,
    STAT_ITERATIONS,
    STAT_N_USED,
    STAT_RMS,
)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, slots=True, kw_only=True)
class Constants:
    """Per-solver constants shared by both backends (see ``Solver``)."""

    w_local: FloatArray  # (M, 3, 3) marker weight · (COVARIANCE + noise² I)⁻¹, segment frame
    free: BoolArray  # (D,)
    lock_value: FloatArray  # (D,)
    q_default: FloatArray  # (D,) replaces non-finite warm-start entries
    prior_info: FloatArray  # (D, D) prior information, zero on locked rows/columns
    prior_mean: FloatArray  # (D,)
    hold_info: FloatArray  # (D,) information of the pull towards the warm start on undetermined DOFs
    damp_floor: FloatArray  # (D,) constant added to the damped diagonal
    step_scale: FloatArray  # (D,) 1 for angles, 1 / length scale for translations
    step_limit: FloatArray  # (D,) largest step entry
    ridge: FloatArray  # (D,) ridge of the determinacy test
    det_var_max: FloatArray  # (D,) largest data-only variance of a determined DOF
    own_needed: IntArray  # (S,) own markers a segment must show to count as seen


def cholesky(a: FloatArray, pivot_floor: FloatArray, clamp: bool) -> FloatArray | None:
    """Column Cholesky with the same pivot rule as ``kernels.nb_cholesky`` (None = failure)."""
    n = a.shape[0]
    lo = np.zeros((n, n))
    for j in range(n):
        s = a[j, j] - lo[j, :j] @ lo[j, :j]
        if clamp:
            if not s >= pivot_floor[j]:
                s = pivot_floor[j]
        elif not (s > 0.0) or not np.isfinite(s):
            return None
        lo[j, j] = np.sqrt(s)
        lo[j + 1 :, j] = (a[j + 1 :, j] - lo[j + 1 :, :j] @ lo[j, :j]) / lo[j, j]
    return lo


def _huber_scale(r: FloatArray, robust: float) -> tuple[FloatArray, FloatArray]:
    """Per marker: (cost factor, IRLS weight) of the Huber loss on |r| (mm)."""
    e2 = np.sum(r * r, axis=1)
    if robust <= 0.0:
        one = np.ones(r.shape[0])
        return one, one
    big = e2 > robust * robust
    safe = np.where(big, e2, 1.0)
    cost_f = np.where(big, (2.0 * robust * np.sqrt(safe) - robust * robust) / safe, 1.0)
    irls = np.where(big, robust / np.sqrt(safe), 1.0)
    return cost_f, irls


def _world_weights(skel: Skeleton, poses: Poses, k: Constants, user_w: FloatArray) -> FloatArray:
    r = poses.seg2world_R[0][skel.marker_segment]
    out: FloatArray = user_w[:, None, None] * (r @ k.w_local @ np.swapaxes(r, 1, 2))
    return out


def _cost(skel: Skeleton, poses: Poses, q: FloatArray, qs: FloatArray, k: Constants, obs: FloatArray,
          used: BoolArray, user_w: FloatArray, hold: FloatArray, robust: float) -> float:
    r = obs - poses.markers[0]
    rl = np.einsum("mji,mj->mi", poses.seg2world_R[0][skel.marker_segment], r)
    data = np.einsum("mi,mij,mj->m", rl, k.w_local, rl) * user_w * _huber_scale(r, robust)[0]
    c = float(data[used].sum())
    e = np.where(k.free, q - k.prior_mean, 0.0)
    h = q - qs
    c += float(e @ k.prior_info @ e) + float(np.sum(np.where(k.free, hold * h * h, 0.0)))
    return c


def _build(skel: Skeleton, lay: TangentLayout, poses: Poses, q: FloatArray, qs: FloatArray, k: Constants,
           obs: FloatArray, used: BoolArray, user_w: FloatArray,
           hold: FloatArray, robust: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """H, g and the unweighted H_geo = Σ JᵀJ."""
    jac = marker_jacobian(skel, q, lay)[used]  # (U, 3, D)
    r = (obs - poses.markers[0])[used]
    ww = _world_weights(skel, poses, k, user_w)[used] * _huber_scale(r, robust)[1][:, None, None]
    h_data = np.einsum("mia,mij,mjb->ab", jac, ww, jac)
    h_geo = np.einsum("mia,mib->ab", jac, jac)
    g = np.einsum("mia,mij,mj->a", jac, ww, r)
    p = state_jacobian(skel, q, lay)
    lam = k.prior_info + np.diag(hold)
    ge = k.prior_info @ (q - k.prior_mean) + hold * (q - qs)
    h = h_data + p.T @ lam @ p
    g = g - p.T @ ge
    return h, g, h_geo


def fit_reference(skel: Skeleton, lay: TangentLayout, k: Constants, observed: FloatArray, user_w: FloatArray,
                  q0: FloatArray, max_iter: int, tol: float, max_abs: float,
                  robust: float = 0.0) -> dict[str, npt.NDArray[Any]]:
    """One fit, numpy. Returns the kernel's outputs by name (q, seg_R, ..., stats)."""
    d, n_seg = skel.n_dof, skel.n_segments
    free = k.free
    q = np.where(np.isfinite(q0), q0, k.q_default)
    q = np.where(free, q, k.lock_value)
    qs = q.copy()
    with np.errstate(invalid="ignore"):
        used = (user_w > 0.0) & np.isfinite(user_w) & np.all(np.abs(observed) <= max_abs, axis=1)
    obs = np.where(used[:, None], observed, 0.0)
    uw = np.where(used, user_w, 0.0)
    poses = forward(skel, q)
    no_hold = np.zeros(d)
    h, g, h_geo = _build(skel, lay, poses, q, qs, k, obs, used, uw, no_hold, robust)
    ff = np.outer(free, free)
    # factorised in the kernel's order (lay.elim_order: every segment after its subtree)
    e = lay.elim_order
    ee = np.ix_(e, e)
    a = np.where(ff, h_geo, 0.0)
    a[np.diag_indices(d)] = np.where(free, np.diag(a) + k.ridge, 1.0)
    lo_c = cholesky(a[ee], k.ridge[e], True)
    assert lo_c is not None
    linv = solve_triangular(lo_c, np.eye(d), lower=True, check_finite=False) if d else np.zeros((0, 0))
    var = np.empty(d)
    var[e] = np.sum(linv * linv, axis=0)
    determined = ~free | (var <= k.det_var_max)
    hold = np.where(determined, 0.0, k.hold_info)
    p = state_jacobian(skel, q, lay)
    h = h + p.T @ np.diag(hold) @ p
    cost = _cost(skel, poses, q, qs, k, obs, used, uw, hold, robust)
    lam = LAMBDA0
    it = 0
    converged = False
    while it < max_iter:
        it += 1
        a = np.where(ff, h, 0.0)
        a[np.diag_indices(d)] = np.where(free, np.diag(a) + lam * np.diag(h) + k.damp_floor, 1.0)
        rhs = np.where(free, g, 0.0)
        lo = cholesky(a[ee], k.ridge[e], False)
        delta = None
        if lo is not None:
            y = solve_triangular(lo, rhs[e], lower=True, check_finite=False)
            delta = np.empty(d)
            delta[e] = solve_triangular(lo.T, y, lower=False, check_finite=False)
            if not np.all(np.isfinite(delta)):
                delta = None
        if delta is None:
            lam *= LAMBDA_UP
            if lam > LAMBDA_MAX:
                break
            continue
        factor = 1.0
        for i in range(d):
            ad = abs(delta[i])
            if ad * factor > k.step_limit[i]:
                factor = k.step_limit[i] / ad
        delta = delta * factor
        snorm = float(np.max(np.abs(delta) * k.step_scale)) if d else 0.0
        qn = retract(skel, q, delta, lay)
        qn = np.where(free, qn, k.lock_value)
        pn = forward(skel, qn)
        cost_new = _cost(skel, pn, qn, qs, k, obs, used, uw, hold, robust)
        if np.isfinite(cost_new) and cost_new <= cost:
            q, poses, cost = qn, pn, cost_new
            lam = max(lam * LAMBDA_DOWN, LAMBDA_MIN)
            if snorm < tol:
                converged = True
                break
            if it < max_iter:
                h, g, _ = _build(skel, lay, poses, q, qs, k, obs, used, uw, hold, robust)
        else:
            if snorm < tol:
                converged = True
                break
            lam *= LAMBDA_UP
            if lam > LAMBDA_MAX:
                break
    q = canonical_state(skel, q, lay)  # steps keep q continuous (retract); given with norms <= π
    markers = poses.markers[0]
    seg_r, seg_t = poses.seg2world_R[0], poses.seg2world_t[0]
    r = observed - markers
    resid = np.where(used, np.sqrt(np.sum(np.where(used[:, None], r, 0.0) ** 2, axis=1)), np.nan)
    own = np.bincount(skel.marker_segment[used], minlength=n_seg)
    occluded = np.zeros(n_seg, dtype=bool)
    loc_r = np.empty((n_seg, 3, 3))
    loc_t = np.empty((n_seg, 3))
    for s in range(n_seg):
        d0, c = int(skel.dof_start[s]), int(skel.dof_count[s])
        par = int(skel.parent[s])
        occluded[s] = bool(own[s] < k.own_needed[s]) or not bool(determined[d0 : d0 + c].all()) or (
            par >= 0 and bool(occluded[par])
        )
        if par < 0:
            loc_r[s], loc_t[s] = seg_r[s], seg_t[s]
        else:
            loc_r[s] = seg_r[par].T @ seg_r[s]
            loc_t[s] = seg_r[par].T @ (seg_t[s] - seg_t[par])
    n_used = int(used.sum())
    n_free = int(free.sum())
    stats = np.zeros(N_STATS)
    stats[STAT_ITERATIONS] = it
    stats[STAT_CONVERGED] = float(converged)
    stats[STAT_COST] = cost
    stats[STAT_N_USED] = n_used
    stats[STAT_FRAC_DETERMINED] = ((float(determined[free].sum()) / n_free) if n_free else 1.0) if n_used else 0.0
    stats[STAT_RMS] = float(np.sqrt(np.nansum(resid**2) / n_used)) if n_used else np.nan
    return {
        "q": q, "seg_R": seg_r, "seg_t": seg_t, "loc_R": loc_r, "loc_t": loc_t, "markers": markers,
        "resid": resid, "used": used, "determined": determined, "occluded": occluded, "stats": stats,
    }


__all__ = ["Constants", "cholesky", "fit_reference"]
