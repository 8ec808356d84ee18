"""The numba fit kernel: Levenberg–Marquardt on one subject's joint state, all in one call.

``nb_fit`` runs FK, the analytic Jacobian (``vststream.kinematics.jacobian``), the normal
equations with per-marker 3×3 weights and the MAP prior, a damped Cholesky solve, the exp-map
update, the accept/reject test and finally the per-DOF determinacy test, without returning to
Python. ``vststream.solving.reference`` is the same algorithm in numpy; the tests compare them.

Algorithm (both backends):

- cost(q) = Σ_m u_m r_mᵀ W_m r_m + eᵀ Λ e + Σ_i h_i (q_i − q0_i)², r_m = observed − model,
  W_m = R_s W_local,m R_sᵀ, e = q − MEAN, Λ = prior information, h = hold information, applied
  only to the DOFs the seen markers do not determine (so it never biases a seen segment);
  with ``robust`` > 0 (mm) a marker's term is Huber's: quadratic up to ``robust`` mm of
  residual, linear beyond (IRLS weight robust / |r| in the normal equations).
- step: (H + λ diag(H) + floor) δ = g with H = Jᵀ W J + Pᵀ (Λ + diag h) P,
  g = Jᵀ W r − Pᵀ (Λ e + h ∘ (q − q0)), P = ∂q/∂δ; locked DOFs are removed (identity rows).
- the step is scaled so no entry exceeds ``step_limit``; a step that does not lower the cost is
  rejected (λ × 10) and the state is kept, so the cost never rises; accepted steps lower λ.
- converged when the largest scaled step entry (radians, or mm / length scale) < tolerance.
- the exp-map update takes the log on the branch continuous with the current state, so a step
  across |q_rot| = π moves q by the step, not by almost 2π (the hold and the prior are measured in
  q); the result is given with norms ≤ π.
- determinacy, at the warm start: the marginal variance of every free DOF for unit marker noise,
  diag((Σ JᵀJ + ridge)⁻¹) over the used markers, against ``det_var_max``; a segment is occluded when one of its free DOFs is not determined, its
  parent is occluded, or fewer of its own markers than ``min_own`` are seen.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from vststream.jit import njit
from vststream.kinematics.jacobian import (
    KIND_TRANS,
    nb_dof_axes,
    nb_forward,
    nb_left_jacobian,
)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

LAMBDA0 = 1e-3
LAMBDA_MIN = 1e-7
LAMBDA_MAX = 1e10
LAMBDA_DOWN = 0.3
LAMBDA_UP = 10.0
_SMALL = 1e-6

#: stats vector written by the kernels
STAT_ITERATIONS, STAT_CONVERGED, STAT_COST, STAT_N_USED, STAT_FRAC_DETERMINED, STAT_RMS = range(6)
N_STATS = 6


@njit
def nb_cost(
    marker_segment: IntArray,
    seg_R: FloatArray,
    markers: FloatArray,
    observed: FloatArray,
    used: BoolArray,
    user_w: FloatArray,
    w_local: FloatArray,
    q: FloatArray,
    qs: FloatArray,
    free: BoolArray,
    prior_info: FloatArray,
    prior_mean: FloatArray,
    hold_info: FloatArray,
    robust: float,
) -> float:
    c = 0.0
    for m in range(marker_segment.shape[0]):
        if not used[m]:
            continue
        s = marker_segment[m]
        r0 = observed[m, 0] - markers[m, 0]
        r1 = observed[m, 1] - markers[m, 1]
        r2 = observed[m, 2] - markers[m, 2]
        # residual in the segment frame
        l0 = seg_R[s, 0, 0] * r0 + seg_R[s, 1, 0] * r1 + seg_R[s, 2, 0] * r2
        l1 = seg_R[s, 0, 1] * r0 + seg_R[s, 1, 1] * r1 + seg_R[s, 2, 1] * r2
        l2 = seg_R[s, 0, 2] * r0 + seg_R[s, 1, 2] * r1 + seg_R[s, 2, 2] * r2
        acc = 0.0
        acc += l0 * (w_local[m, 0, 0] * l0 + w_local[m, 0, 1] * l1 + w_local[m, 0, 2] * l2)
        acc += l1 * (w_local[m, 1, 0] * l0 + w_local[m, 1, 1] * l1 + w_local[m, 1, 2] * l2)
        acc += l2 * (w_local[m, 2, 0] * l0 + w_local[m, 2, 1] * l1 + w_local[m, 2, 2] * l2)
        if robust > 0.0:
            e2 = r0 * r0 + r1 * r1 + r2 * r2
            if e2 > robust * robust:  # Huber: linear beyond the threshold
                acc *= (2.0 * robust * np.sqrt(e2) - robust * robust) / e2
        c += user_w[m] * acc
    d = q.shape[0]
    for i in range(d):
        if not free[i]:
            continue
        ei = q[i] - prior_mean[i]
        acc = 0.0
        for j in range(d):
            if prior_info[i, j] != 0.0:
                acc += prior_info[i, j] * (q[j] - prior_mean[j])
        c += ei * acc
        h = q[i] - qs[i]
        c += hold_info[i] * h * h
    return c


@njit
def nb_build(
    parent: IntArray,
    joint_type: IntArray,
    dof_start: IntArray,
    dof_count: IntArray,
    rot_mode: IntArray,
    dof_kind: IntArray,
    chain: IntArray,
    chain_len: IntArray,
    marker_segment: IntArray,
    seg_R: FloatArray,
    markers: FloatArray,
    axis: FloatArray,
    pivot: FloatArray,
    observed: FloatArray,
    used: BoolArray,
    user_w: FloatArray,
    w_local: FloatArray,
    q: FloatArray,
    qs: FloatArray,
    free: BoolArray,
    prior_info: FloatArray,
    prior_mean: FloatArray,
    hold_info: FloatArray,
    H: FloatArray,
    g: FloatArray,
    H_geo: FloatArray,
    want_geo: bool,
    robust: float,
) -> None:
    """Normal equations at the current state into H (D, D), g (D,); with want_geo also the
    unweighted data-only H_geo = Σ Jᵀ J over the used markers (for the determinacy test).

    A marker x's Jacobian column for DOF k is c_k(x) = e_k − [x]× a_k (rotation about a_k
    through p_k: e_k = p_k × a_k; translation along a_k: e_k = a_k, and a_k taken as 0), so
    Σ_m c_aᵀ W_m c_b over the markers below DOF a's segment needs only that subtree's moments
    S0 = Σ W, S1 = Σ W [x]×, S2 = Σ [x]×ᵀ W [x]× (and Σ W r, Σ [x]×ᵀ W r for g): one pass over
    the markers, one up the tree, then 6 products per DOF pair instead of 3 per pair per marker.
    Positions are taken about the first used marker (smaller moments, less cancellation).
    """
    d = q.shape[0]
    n_seg = joint_type.shape[0]
    H[:] = 0.0
    g[:] = 0.0
    if want_geo:
        H_geo[:] = 0.0
    o0 = 0.0
    o1 = 0.0
    o2 = 0.0
    for m in range(marker_segment.shape[0]):
        if used[m]:
            o0 = markers[m, 0]
            o1 = markers[m, 1]
            o2 = markers[m, 2]
            break
    # subtree moments: S0, S1, S2 (row-major 3x3 each), Σ W r, Σ [x]xᵀ W r; geo: count, Σ x, Σ [x]xᵀ [x]x
    mom = np.zeros((n_seg, 27))
    vec = np.zeros((n_seg, 6))
    geo = np.zeros((n_seg, 13)) if want_geo else np.zeros((0, 13))
    ww = np.empty((3, 3))
    tmp = np.empty((3, 3))
    wx = np.empty((3, 3))
    for m in range(marker_segment.shape[0]):
        if not used[m]:
            continue
        s = marker_segment[m]
        u = user_w[m]
        r0 = observed[m, 0] - markers[m, 0]
        r1 = observed[m, 1] - markers[m, 1]
        r2 = observed[m, 2] - markers[m, 2]
        if robust > 0.0:  # IRLS weight of the Huber loss
            en = np.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
            if en > robust:
                u *= robust / en
        # ww = u · R W_local Rᵀ
        for i in range(3):
            for j in range(3):
                tmp[i, j] = seg_R[s, i, 0] * w_local[m, 0, j] + seg_R[s, i, 1] * w_local[m, 1, j] + seg_R[s, i, 2] * w_local[m, 2, j]
        for i in range(3):
            for j in range(3):
                ww[i, j] = u * (tmp[i, 0] * seg_R[s, j, 0] + tmp[i, 1] * seg_R[s, j, 1] + tmp[i, 2] * seg_R[s, j, 2])
        x0 = markers[m, 0] - o0
        x1 = markers[m, 1] - o1
        x2 = markers[m, 2] - o2
        # wx = ww [x]x, [x]x = [[0, -x2, x1], [x2, 0, -x0], [-x1, x0, 0]]
        for i in range(3):
            wx[i, 0] = ww[i, 1] * x2 - ww[i, 2] * x1
            wx[i, 1] = ww[i, 2] * x0 - ww[i, 0] * x2
            wx[i, 2] = ww[i, 0] * x1 - ww[i, 1] * x0
        ms = mom[s]
        for i in range(3):
            for j in range(3):
                ms[3 * i + j] += ww[i, j]
                ms[9 + 3 * i + j] += wx[i, j]
        for j in range(3):  # S2 += [x]xᵀ wx, [x]xᵀ = −[x]x
            ms[18 + j] += x2 * wx[1, j] - x1 * wx[2, j]
            ms[21 + j] += x0 * wx[2, j] - x2 * wx[0, j]
            ms[24 + j] += x1 * wx[0, j] - x0 * wx[1, j]
        wr0 = ww[0, 0] * r0 + ww[0, 1] * r1 + ww[0, 2] * r2
        wr1 = ww[1, 0] * r0 + ww[1, 1] * r1 + ww[1, 2] * r2
        wr2 = ww[2, 0] * r0 + ww[2, 1] * r1 + ww[2, 2] * r2
        vs = vec[s]
        vs[0] += wr0
        vs[1] += wr1
        vs[2] += wr2
        vs[3] += x2 * wr1 - x1 * wr2  # [x]xᵀ wr = wr × x
        vs[4] += x0 * wr2 - x2 * wr0
        vs[5] += x1 * wr0 - x0 * wr1
        if want_geo:
            gs = geo[s]
            gs[0] += 1.0
            gs[1] += x0
            gs[2] += x1
            gs[3] += x2
            # [x]xᵀ [x]x = |x|² I − x xᵀ
            xx = x0 * x0 + x1 * x1 + x2 * x2
            gs[4] += xx - x0 * x0
            gs[5] -= x0 * x1
            gs[6] -= x0 * x2
            gs[7] -= x1 * x0
            gs[8] += xx - x1 * x1
            gs[9] -= x1 * x2
            gs[10] -= x2 * x0
            gs[11] -= x2 * x1
            gs[12] += xx - x2 * x2
    for s in range(n_seg - 1, -1, -1):  # a parent's index is smaller than its children's
        p = parent[s]
        if p >= 0:
            for i in range(27):
                mom[p, i] += mom[s, i]
            for i in range(6):
                vec[p, i] += vec[s, i]
            if want_geo:
                for i in range(13):
                    geo[p, i] += geo[s, i]
    # e_k and a_k of every DOF, about the origin
    ek = np.empty((d, 3))
    ak = np.zeros((d, 3))
    for k in range(d):
        if dof_kind[k] == KIND_TRANS:
            ek[k, 0] = axis[k, 0]
            ek[k, 1] = axis[k, 1]
            ek[k, 2] = axis[k, 2]
        else:
            p0 = pivot[k, 0] - o0
            p1 = pivot[k, 1] - o1
            p2 = pivot[k, 2] - o2
            ek[k, 0] = p1 * axis[k, 2] - p2 * axis[k, 1]
            ek[k, 1] = p2 * axis[k, 0] - p0 * axis[k, 2]
            ek[k, 2] = p0 * axis[k, 1] - p1 * axis[k, 0]
            ak[k, 0] = axis[k, 0]
            ak[k, 1] = axis[k, 1]
            ak[k, 2] = axis[k, 2]
    pv = np.empty(3)
    qv = np.empty(3)
    pg = np.empty(3)
    qg = np.empty(3)
    for s in range(n_seg):
        n = chain_len[s]
        own0 = dof_start[s]
        ms = mom[s]
        for a in range(n):
            ka = chain[s, a]
            if ka < own0:
                continue  # an ancestor's DOF: its own segment's subtree holds these markers too
            e0 = ek[ka, 0]
            e1 = ek[ka, 1]
            e2 = ek[ka, 2]
            a0 = ak[ka, 0]
            a1 = ak[ka, 1]
            a2 = ak[ka, 2]
            # P = S0 e − S1 a, Q = S1ᵀ e − S2 a
            for i in range(3):
                pv[i] = ms[3 * i] * e0 + ms[3 * i + 1] * e1 + ms[3 * i + 2] * e2 - (
                    ms[9 + 3 * i] * a0 + ms[9 + 3 * i + 1] * a1 + ms[9 + 3 * i + 2] * a2)
                qv[i] = ms[9 + i] * e0 + ms[12 + i] * e1 + ms[15 + i] * e2 - (
                    ms[18 + 3 * i] * a0 + ms[18 + 3 * i + 1] * a1 + ms[18 + 3 * i + 2] * a2)
            vs = vec[s]
            g[ka] = e0 * vs[0] + e1 * vs[1] + e2 * vs[2] - (a0 * vs[3] + a1 * vs[4] + a2 * vs[5])
            if want_geo:
                gs = geo[s]
                c = gs[0]
                y0 = gs[1]
                y1 = gs[2]
                y2 = gs[3]
                # G1 = Σ [x]x (from Σ x), G2 = Σ [x]xᵀ [x]x; P = n e − G1 a, Q = G1ᵀ e − G2 a
                ga0 = y1 * a2 - y2 * a1  # G1 a = (Σ x) × a
                ga1 = y2 * a0 - y0 * a2
                ga2 = y0 * a1 - y1 * a0
                pg[0] = c * e0 - ga0
                pg[1] = c * e1 - ga1
                pg[2] = c * e2 - ga2
                qg[0] = e1 * y2 - e2 * y1 - (gs[4] * a0 + gs[5] * a1 + gs[6] * a2)  # G1ᵀ e = e × Σ x
                qg[1] = e2 * y0 - e0 * y2 - (gs[7] * a0 + gs[8] * a1 + gs[9] * a2)
                qg[2] = e0 * y1 - e1 * y0 - (gs[10] * a0 + gs[11] * a1 + gs[12] * a2)
            for b in range(a + 1):
                kb = chain[s, b]
                H[ka, kb] = (ek[kb, 0] * pv[0] + ek[kb, 1] * pv[1] + ek[kb, 2] * pv[2]
                             - (ak[kb, 0] * qv[0] + ak[kb, 1] * qv[1] + ak[kb, 2] * qv[2]))
                if want_geo:
                    H_geo[ka, kb] = (ek[kb, 0] * pg[0] + ek[kb, 1] * pg[1] + ek[kb, 2] * pg[2]
                                     - (ak[kb, 0] * qg[0] + ak[kb, 1] * qg[1] + ak[kb, 2] * qg[2]))
    # chains are in increasing DOF order, so only the lower triangle was filled
    for i in range(d):
        for j in range(i):
            H[j, i] = H[i, j]
            if want_geo:
                H_geo[j, i] = H_geo[i, j]
    # prior: per joint block, P = ∂q/∂δ (J_l⁻¹ on exp-map rotation blocks)
    p = np.empty((6, 6))
    lp = np.empty((6, 6))
    jl = np.empty((3, 3))
    ge = np.empty(6)
    for s in range(joint_type.shape[0]):
        nd = dof_count[s]
        if nd == 0:
            continue
        d0 = dof_start[s]
        for i in range(nd):
            for j in range(nd):
                p[i, j] = 1.0 if i == j else 0.0
        if rot_mode[s] == 1:
            nb_left_jacobian(q[d0], q[d0 + 1], q[d0 + 2], bool(True), jl)
            for i in range(3):
                for j in range(3):
                    p[i, j] = jl[i, j]
        # lp = (Λ + diag h) P ; ge = Λ e + h (q − qs)
        for i in range(nd):
            acc = hold_info[d0 + i] * (q[d0 + i] - qs[d0 + i])
            for j in range(nd):
                acc += prior_info[d0 + i, d0 + j] * (q[d0 + j] - prior_mean[d0 + j])
            ge[i] = acc
            for j in range(nd):
                acc2 = hold_info[d0 + i] * p[i, j]
                for k in range(nd):
                    acc2 += prior_info[d0 + i, d0 + k] * p[k, j]
                lp[i, j] = acc2
        for i in range(nd):
            acc = 0.0
            for k in range(nd):
                acc += p[k, i] * ge[k]
            g[d0 + i] -= acc
            for j in range(nd):
                acc2 = 0.0
                for k in range(nd):
                    acc2 += p[k, i] * lp[k, j]
                H[d0 + i, d0 + j] += acc2


@njit
def nb_add_hold(dof_start: IntArray, dof_count: IntArray, rot_mode: IntArray, q: FloatArray, hold: FloatArray,
                H: FloatArray) -> None:
    """H += Pᵀ diag(hold) P at q (the hold's gradient is zero at the warm start)."""
    jl = np.empty((3, 3))
    for s in range(dof_start.shape[0]):
        d0 = dof_start[s]
        nd = dof_count[s]
        if rot_mode[s] == 1:
            nb_left_jacobian(q[d0], q[d0 + 1], q[d0 + 2], bool(True), jl)
            for i in range(3):
                for j in range(3):
                    acc = 0.0
                    for k in range(3):
                        acc += jl[k, i] * hold[d0 + k] * jl[k, j]
                    H[d0 + i, d0 + j] += acc
            for i in range(3, nd):
                H[d0 + i, d0 + i] += hold[d0 + i]
        else:
            for i in range(nd):
                H[d0 + i, d0 + i] += hold[d0 + i]


@njit
def nb_envelope(a: FloatArray, fst: IntArray) -> None:
    """fst[i] = column of the first non-zero in row i of a (its envelope); the Cholesky factor has
    the same envelope, so the loops below skip the leading zeros (block-diagonal subjects)."""
    n = a.shape[0]
    for i in range(n):
        j = 0
        while j < i and a[i, j] == 0.0:
            j += 1
        fst[i] = j


@njit
def nb_cholesky(a: FloatArray, lo: FloatArray, fst: IntArray, pivot_floor: FloatArray, clamp: bool) -> bool:
    """Lower Cholesky factor of a (D, D) into lo, within the envelope fst. clamp: pivots below
    pivot_floor are raised to it (for the determinacy test); otherwise a non-positive or
    non-finite pivot returns False."""
    n = a.shape[0]
    lo[:] = 0.0
    for j in range(n):
        s = a[j, j]
        for k in range(fst[j], j):
            s -= lo[j, k] * lo[j, k]
        if clamp:
            if not (s >= pivot_floor[j]):
                s = pivot_floor[j]
        elif not (s > 0.0) or not np.isfinite(s):
            return False
        ljj = np.sqrt(s)
        lo[j, j] = ljj
        for i in range(j + 1, n):
            if fst[i] > j:
                continue
            t = a[i, j]
            for k in range(max(fst[i], fst[j]), j):
                t -= lo[i, k] * lo[j, k]
            lo[i, j] = t / ljj
    return True


@njit
def nb_chol_solve(lo: FloatArray, fst: IntArray, b: FloatArray, x: FloatArray) -> None:
    n = b.shape[0]
    for i in range(n):
        t = b[i]
        for k in range(fst[i], i):
            t -= lo[i, k] * x[k]
        x[i] = t / lo[i, i]
    for i in range(n - 1, -1, -1):
        t = x[i]
        for k in range(i + 1, n):
            if fst[k] <= i:
                t -= lo[k, i] * x[k]
        x[i] = t / lo[i, i]


@njit
def nb_retract(dof_start: IntArray, rot_mode: IntArray, q: FloatArray, delta: FloatArray, out: FloatArray) -> None:
    """out = q ⊕ δ: exp-map blocks log(exp(δ) exp(q)) via quaternions, the rest additive."""
    for i in range(q.shape[0]):
        out[i] = q[i] + delta[i]
    for s in range(rot_mode.shape[0]):
        if rot_mode[s] != 1:
            continue
        d0 = dof_start[s]
        # quaternions (x, y, z, w) of δ and q
        ax, ay, az, aw = _hel2quat(delta[d0], delta[d0 + 1], delta[d0 + 2])
        bx, by, bz, bw = _hel2quat(q[d0], q[d0 + 1], q[d0 + 2])
        cx = aw * bx + ax * bw + ay * bz - az * by
        cy = aw * by - ax * bz + ay * bw + az * bx
        cz = aw * bz + ax * by - ay * bx + az * bw
        cw = aw * bw - ax * bx - ay * by - az * bz
        hx, hy, hz = _quat2hel(cx, cy, cz, cw)
        # the branch continuous with q (kinematics.jacobian.nearest_helical): no 2π jump at |q| = π
        th = np.sqrt(hx * hx + hy * hy + hz * hz)
        if th > 1e-12:
            qx = q[d0]
            qy = q[d0 + 1]
            qz = q[d0 + 2]
            best = 1.0
            d_best = (hx - qx) ** 2 + (hy - qy) ** 2 + (hz - qz) ** 2
            for k in (-1.0, 1.0):
                f = 1.0 + 2.0 * np.pi * k / th
                dc = (hx * f - qx) ** 2 + (hy * f - qy) ** 2 + (hz * f - qz) ** 2
                if dc < d_best:
                    best = f
                    d_best = dc
            if best != 1.0:
                hx *= best
                hy *= best
                hz *= best
        out[d0] = hx
        out[d0 + 1] = hy
        out[d0 + 2] = hz


@njit
def _hel2quat(vx: float, vy: float, vz: float) -> tuple[float, float, float, float]:
    th = np.sqrt(vx * vx + vy * vy + vz * vz)
    if th < _SMALL:
        s = 0.5 - th * th / 48.0
    else:
        s = np.sin(0.5 * th) / th
    w = np.cos(0.5 * th)
    if w < 0.0:
        return -vx * s, -vy * s, -vz * s, -w
    return vx * s, vy * s, vz * s, w


@njit
def _quat2hel(x: float, y: float, z: float, w: float) -> tuple[float, float, float]:
    nq = np.sqrt(x * x + y * y + z * z + w * w)
    x /= nq
    y /= nq
    z /= nq
    w /= nq
    if w < 0.0:
        x, y, z, w = -x, -y, -z, -w
    n = np.sqrt(x * x + y * y + z * z)
    if n < _SMALL:
        f = 2.0 / w * (1.0 - (n * n) / (3.0 * w * w))
    else:
        f = 2.0 * np.arctan2(n, w) / n
    return x * f, y * f, z * f


@njit
def nb_fit(
    # skeleton
    parent: IntArray,
    joint_type: IntArray,
    dof_start: IntArray,
    dof_count: IntArray,
    pre_R: FloatArray,
    pre_t: FloatArray,
    post_R: FloatArray,
    post_t: FloatArray,
    axes: FloatArray,
    marker_segment: IntArray,
    marker_local: FloatArray,
    # tangent layout
    dof_kind: IntArray,
    rot_mode: IntArray,
    chain: IntArray,
    chain_len: IntArray,
    elim: IntArray,
    # solver constants
    w_local: FloatArray,
    free: BoolArray,
    lock_value: FloatArray,
    q_default: FloatArray,
    prior_info: FloatArray,
    prior_mean: FloatArray,
    hold_info: FloatArray,
    damp_floor: FloatArray,
    step_scale: FloatArray,
    step_limit: FloatArray,
    ridge: FloatArray,
    det_var_max: FloatArray,
    own_needed: IntArray,
    # this frame
    observed: FloatArray,
    user_w: FloatArray,
    q0: FloatArray,
    max_iter: int,
    tol: float,
    max_abs: float,
    robust: float,
    # outputs
    q: FloatArray,
    seg_R: FloatArray,
    seg_t: FloatArray,
    loc_R: FloatArray,
    loc_t: FloatArray,
    markers: FloatArray,
    resid: FloatArray,
    used: BoolArray,
    determined: BoolArray,
    occluded: BoolArray,
    stats: FloatArray,
) -> None:
    d = q0.shape[0]
    n_seg = parent.shape[0]
    n_mk = marker_segment.shape[0]
    for i in range(d):
        v = q0[i]
        if not np.isfinite(v):
            v = q_default[i]
        if not free[i]:
            v = lock_value[i]
        q[i] = v
    qs = q.copy()
    n_used = 0
    for m in range(n_mk):
        ok = user_w[m] > 0.0 and np.isfinite(user_w[m])
        for i in range(3):
            v = observed[m, i]
            if not (np.abs(v) <= max_abs):  # also false for NaN
                ok = False
        used[m] = ok
        if ok:
            n_used += 1
    jnt_R = np.empty((n_seg, 3, 3))
    jnt_t = np.empty((n_seg, 3))
    c_seg_R = np.empty((n_seg, 3, 3))
    c_seg_t = np.empty((n_seg, 3))
    c_jnt_R = np.empty((n_seg, 3, 3))
    c_jnt_t = np.empty((n_seg, 3))
    c_markers = np.empty((n_mk, 3))
    axis = np.zeros((d, 3))
    pivot = np.zeros((d, 3))
    H = np.empty((d, d))
    g = np.empty(d)
    H_geo = np.empty((d, d))
    a = np.empty((d, d))
    lo = np.zeros((d, d))
    rhs = np.empty(d)
    delta = np.empty(d)
    qn = np.empty(d)

    nb_forward(parent, joint_type, dof_start, pre_R, pre_t, post_R, post_t, axes, marker_segment, marker_local,
               q, seg_R, seg_t, jnt_R, jnt_t, markers)
    hold = np.zeros(d)
    nb_dof_axes(joint_type, dof_start, axes, rot_mode, q, jnt_R, jnt_t, axis, pivot)
    # bool(True), not True: a constant flag is typed as a literal, and numba compiles the callee
    # once per literal value. Both calls here (and both of nb_cholesky's, nb_left_jacobian's)
    # share one machine code: a fresh install compiles nb_build once (6-7 s here), not twice.
    nb_build(parent, joint_type, dof_start, dof_count, rot_mode, dof_kind, chain, chain_len, marker_segment, seg_R,
             markers, axis, pivot, observed, used, user_w, w_local, q, qs, free, prior_info, prior_mean,
             hold, H, g, H_geo, bool(True), robust)
    # The factorisations run in the order elim (every segment after its subtree): a, lo, fst,
    # rhs and dp are in that order, H, g, delta and the rest in the state's.
    fr_e = np.empty(d, dtype=np.bool_)
    ridge_e = np.empty(d)
    for i in range(d):
        fr_e[i] = free[elim[i]]
        ridge_e[i] = ridge[elim[i]]
    dp = np.empty(d)
    # determinacy at the warm start: marginal variance of every free DOF for unit marker noise
    for i in range(d):
        ei = elim[i]
        for j in range(d):
            a[i, j] = H_geo[ei, elim[j]] if (fr_e[i] and fr_e[j]) else 0.0
        if fr_e[i]:
            a[i, i] += ridge_e[i]
        else:
            a[i, i] = 1.0
    fst = np.empty(d, dtype=np.int64)
    nb_envelope(a, fst)
    nb_cholesky(a, lo, fst, ridge_e, bool(True))
    # independent blocks (several roots): block b..e-1 when no row from e on reaches before e
    blk_end = np.empty(d, dtype=np.int64)
    end = d
    low = d
    for r in range(d - 1, -1, -1):
        blk_end[r] = end
        low = min(low, fst[r])
        if low >= r:  # rows r.. do not reach before r: r starts a block
            end = r
    # rows below each column k that reach it (fst[r] <= k), in increasing order
    reach_ptr = np.empty(d + 1, dtype=np.int64)
    reach_row = np.empty(d * (d - 1) // 2, dtype=np.int64)
    c = 0
    for k in range(d):
        reach_ptr[k] = c
        for r in range(k + 1, blk_end[k]):
            if fst[r] <= k:
                reach_row[c] = r
                c += 1
    reach_ptr[d] = c
    n_free = 0
    n_det = 0
    x = np.empty(d)
    for i in range(d):
        ei = elim[i]
        if not fr_e[i]:
            determined[ei] = True
            continue
        # column i of L⁻¹: solve L x = e_i (x_j = 0 for j < i), by columns of L: once x[k] is
        # final it is taken off every later row that reaches column k. Each row gets the same
        # terms in the same order as a row-by-row solve, but the rows' updates do not wait on
        # each other, and a zero x[k] (a row outside the column's ancestors: most of them) adds
        # nothing and is skipped.
        e = blk_end[i]
        for r in range(i, e):
            x[r] = 0.0
        x[i] = 1.0
        var = 0.0
        for k in range(i, e):
            xk = x[k] / lo[k, k]
            x[k] = xk
            var += xk * xk
            if xk == 0.0:
                continue
            for c in range(reach_ptr[k], reach_ptr[k + 1]):
                r = reach_row[c]
                x[r] -= lo[r, k] * xk
        determined[ei] = var <= det_var_max[ei]
        n_free += 1
        if determined[ei]:
            n_det += 1
        else:
            hold[ei] = hold_info[ei]
    nb_add_hold(dof_start, dof_count, rot_mode, q, hold, H)
    cost = nb_cost(marker_segment, seg_R, markers, observed, used, user_w, w_local, q, qs, free,
                   prior_info, prior_mean, hold, robust)
    lam = LAMBDA0
    it = 0
    converged = False
    while it < max_iter:
        it += 1
        for i in range(d):
            ei = elim[i]
            for j in range(d):
                a[i, j] = H[ei, elim[j]] if (fr_e[i] and fr_e[j]) else 0.0
            if fr_e[i]:
                a[i, i] += lam * H[ei, ei] + damp_floor[ei]
                rhs[i] = g[ei]
            else:
                a[i, i] = 1.0
                rhs[i] = 0.0
        nb_envelope(a, fst)
        ok = nb_cholesky(a, lo, fst, ridge_e, bool(False))
        if ok:
            nb_chol_solve(lo, fst, rhs, dp)
            for i in range(d):
                delta[elim[i]] = dp[i]
                if not np.isfinite(dp[i]):
                    ok = False
        if not ok:
            lam *= LAMBDA_UP
            if lam > LAMBDA_MAX:
                break
            continue
        factor = 1.0
        for i in range(d):
            ad = np.abs(delta[i])
            if ad * factor > step_limit[i]:
                factor = step_limit[i] / ad
        snorm = 0.0
        for i in range(d):
            delta[i] *= factor
            v = np.abs(delta[i]) * step_scale[i]
            if v > snorm:
                snorm = v
        nb_retract(dof_start, rot_mode, q, delta, qn)
        for i in range(d):
            if not free[i]:
                qn[i] = lock_value[i]
        nb_forward(parent, joint_type, dof_start, pre_R, pre_t, post_R, post_t, axes, marker_segment,
                   marker_local, qn, c_seg_R, c_seg_t, c_jnt_R, c_jnt_t, c_markers)
        cost_new = nb_cost(marker_segment, c_seg_R, c_markers, observed, used, user_w, w_local, qn, qs, free,
                           prior_info, prior_mean, hold, robust)
        if np.isfinite(cost_new) and cost_new <= cost:
            q[:] = qn
            seg_R[:] = c_seg_R
            seg_t[:] = c_seg_t
            jnt_R[:] = c_jnt_R
            jnt_t[:] = c_jnt_t
            markers[:] = c_markers
            cost = cost_new
            lam = max(lam * LAMBDA_DOWN, LAMBDA_MIN)
            if snorm < tol:
                converged = True
                break
            if it < max_iter:
                nb_dof_axes(joint_type, dof_start, axes, rot_mode, q, jnt_R, jnt_t, axis, pivot)
                nb_build(parent, joint_type, dof_start, dof_count, rot_mode, dof_kind, chain, chain_len, marker_segment,
                         seg_R, markers, axis, pivot, observed, used, user_w, w_local, q, qs, free, prior_info,
                         prior_mean, hold, H, g, H_geo, bool(False), robust)
        else:
            if snorm < tol:
                converged = True
                break
            lam *= LAMBDA_UP
            if lam > LAMBDA_MAX:
                break
    # steps keep the exp-map blocks continuous (nb_retract); the result is given with norms <= π
    for s in range(n_seg):
        if rot_mode[s] == 1:
            d0 = dof_start[s]
            if q[d0] * q[d0] + q[d0 + 1] * q[d0 + 1] + q[d0 + 2] * q[d0 + 2] > np.pi * np.pi:
                ax, ay, az, aw = _hel2quat(q[d0], q[d0 + 1], q[d0 + 2])
                q[d0], q[d0 + 1], q[d0 + 2] = _quat2hel(ax, ay, az, aw)
    own = np.zeros(n_seg, dtype=np.int64)
    ss = 0.0
    for m in range(n_mk):
        if used[m]:
            own[marker_segment[m]] += 1
            r0 = observed[m, 0] - markers[m, 0]
            r1 = observed[m, 1] - markers[m, 1]
            r2 = observed[m, 2] - markers[m, 2]
            e2 = r0 * r0 + r1 * r1 + r2 * r2
            resid[m] = np.sqrt(e2)
            ss += e2
        else:
            resid[m] = np.nan
    for s in range(n_seg):
        occ = own[s] < own_needed[s]
        for k in range(dof_count[s]):
            if not determined[dof_start[s] + k]:
                occ = True
        p = parent[s]
        if p >= 0 and occluded[p]:
            occ = True
        occluded[s] = occ
        # pose relative to the parent (roots: the world)
        if p < 0:
            for i in range(3):
                loc_t[s, i] = seg_t[s, i]
                for j in range(3):
                    loc_R[s, i, j] = seg_R[s, i, j]
        else:
            for i in range(3):
                loc_t[s, i] = (
                    seg_R[p, 0, i] * (seg_t[s, 0] - seg_t[p, 0])
                    + seg_R[p, 1, i] * (seg_t[s, 1] - seg_t[p, 1])
                    + seg_R[p, 2, i] * (seg_t[s, 2] - seg_t[p, 2])
                )
                for j in range(3):
                    loc_R[s, i, j] = seg_R[p, 0, i] * seg_R[s, 0, j] + seg_R[p, 1, i] * seg_R[s, 1, j] + seg_R[p, 2, i] * seg_R[s, 2, j]
    stats[STAT_ITERATIONS] = it
    stats[STAT_CONVERGED] = 1.0 if converged else 0.0
    stats[STAT_COST] = cost
    stats[STAT_N_USED] = n_used
    stats[STAT_FRAC_DETERMINED] = (n_det / n_free if n_free > 0 else 1.0) if n_used > 0 else 0.0
    stats[STAT_RMS] = np.sqrt(ss / n_used) if n_used > 0 else np.nan
