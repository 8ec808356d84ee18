"""Gated assignment of predicted markers to observed points.

``assign(pred, sigma, points, ...)`` solves, with the method of ``scipy.optimize.linear_sum_assignment``
(compiled here, ``_lsap``), the
problem "each predicted marker takes at most one point, each point goes to at most one marker,
cost = squared Mahalanobis distance", with a *missing* option per marker (a dummy column of
cost ``gate``, so a marker prefers to stay unlabeled over taking a point outside its gate) and
a *ghost* option per point (the problem is rectangular: unassigned points are ghosts). The
gate is the χ²₃ quantile (99.9 % = 16.27) on ``|point − pred|² / sigma²``.

The predicted covariance is isotropic per marker here (``sigma (R,)``, mm): the marker's own
noise plus the prediction uncertainty, which grows while a marker is unseen. Rows may belong
to several subjects at once: a joint assignment is what guarantees that each point is claimed
by at most one subject.

Shapes: pred (R, 3) mm, sigma (R,) mm, points (N, 3) mm. Results index the given arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numba import njit
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

#: χ²₃ quantiles for squared Mahalanobis gates.
CHI2_3_95 = 7.81
CHI2_3_99 = 11.34
CHI2_3_999 = 16.27
#: Above this many points the candidate search uses a k-d tree instead of a dense distance matrix.
DENSE_MAX_POINTS = 256
#: The ambiguity test compares against max(best d², floor): with floor f, a second candidate
#: within sqrt(ratio · f) sigmas is ambiguous however close the best one is (default: pure ratio).
AMBIGUITY_FLOOR = 1e-3
#: Cost of an impossible pairing (finite, so the solver always has a feasible answer).
_BIG = 1.0e9


@dataclass(frozen=True, slots=True, kw_only=True)
class Assignment:
    """Result of one gated assignment.

    col: (R,) int64, the point index each row took, -1 = missing.
    d2: (R,) float64, the squared Mahalanobis distance of that pairing (inf where missing).
    ambiguous: (R,) bool, a second candidate (for the row or for its point) lies within
        ``ratio`` × the chosen distance: the pairing may be a swap or a ghost.
    """

    col: IntArray
    d2: FloatArray
    ambiguous: BoolArray


def _empty(r: int) -> Assignment:
    return Assignment(col=np.full(r, -1, dtype=np.int64), d2=np.full(r, np.inf), ambiguous=np.zeros(r, dtype=bool))


def distance2(pred: FloatArray, sigma: FloatArray, points: FloatArray) -> FloatArray:
    """(R, N) squared Mahalanobis distances (isotropic per row)."""
    diff = pred[:, None, :] - points[None, :, :]
    d2: FloatArray = np.einsum("rnk,rnk->rn", diff, diff)
    d2 /= (sigma * sigma)[:, None]
    return d2


def _candidate_columns(pred: FloatArray, sigma: FloatArray, points: FloatArray, gate: float) -> IntArray:
    """Point indices within some row's gate (k-d tree for large clouds)."""
    radius = float(np.sqrt(gate) * sigma.max())
    tree = cKDTree(points)
    hits = tree.query_ball_point(pred, r=radius)
    if len(hits) == 0:
        return np.zeros(0, dtype=np.int64)
    cols = np.unique(np.concatenate([np.asarray(h, dtype=np.int64) for h in hits] + [np.zeros(0, dtype=np.int64)]))
    return cols


@njit(cache=True)
def _build_numba(
    pred: FloatArray, sigma: FloatArray, points: FloatArray, cand: IntArray, gate: float
) -> tuple[FloatArray, IntArray, IntArray, FloatArray]:  # pragma: no cover - compiled
    r = pred.shape[0]
    k = cand.shape[0]
    d2 = np.empty((r, k))
    row_any = np.zeros(r, dtype=np.bool_)
    col_any = np.zeros(k, dtype=np.bool_)
    for i in range(r):
        inv = 1.0 / (sigma[i] * sigma[i])
        px = pred[i, 0]
        py = pred[i, 1]
        pz = pred[i, 2]
        for c in range(k):
            j = cand[c]
            dx = px - points[j, 0]
            dy = py - points[j, 1]
            dz = pz - points[j, 2]
            v = (dx * dx + dy * dy + dz * dz) * inv
            d2[i, c] = v
            if v < gate:
                row_any[i] = True
                col_any[c] = True
    rows = np.flatnonzero(row_any)
    cols = np.flatnonzero(col_any)
    nr = rows.shape[0]
    nc = cols.shape[0]
    cost = np.full((nr, nc + nr), _BIG)
    for a in range(nr):
        for b in range(nc):
            v = d2[rows[a], cols[b]]
            if v < gate:
                cost[a, b] = v
        cost[a, nc + a] = gate
    return d2, rows, cols, cost


def _build_numpy(
    pred: FloatArray, sigma: FloatArray, points: FloatArray, cand: IntArray, gate: float
) -> tuple[FloatArray, IntArray, IntArray, FloatArray]:
    """Reference path of ``_build_numba`` (same results)."""
    d2 = distance2(pred, sigma, points[cand])
    inside = d2 < gate
    rows = np.flatnonzero(inside.any(axis=1)).astype(np.int64)
    cols = np.flatnonzero(inside.any(axis=0)).astype(np.int64)
    nr, nc = rows.size, cols.size
    cost = np.full((nr, nc + nr), _BIG)
    sub = d2[np.ix_(rows, cols)]
    cost[:, :nc] = np.where(sub < gate, sub, _BIG)
    cost[np.arange(nr), nc + np.arange(nr)] = gate
    return d2, rows, cols, cost


def assign(
    pred: FloatArray,
    sigma: FloatArray,
    points: FloatArray,
    *,
    gate: float = CHI2_3_999,
    ratio: float = 4.0,
    available: BoolArray | None = None,
    backend: str = "numba",
    floor: float = AMBIGUITY_FLOOR,
) -> Assignment:
    """Gated optimal assignment of rows (predicted markers) to points.

    available: (N,) bool, points that may be taken (others are already claimed).
    ratio, floor: the ambiguity test, second-best d² < ratio · max(best d², floor) (ratio 0: no test).
    backend: "numba" or "numpy" (reference).
    """
    r = pred.shape[0]
    n = points.shape[0]
    if r == 0 or n == 0:
        return _empty(r)
    if backend == "numba" and n <= DENSE_MAX_POINTS:
        # the usual frame: one compiled call (dispatching the four kernels cost more than them)
        avail = np.ones(n, dtype=np.bool_) if available is None else np.ascontiguousarray(available, dtype=np.bool_)
        out_col, out_d2, amb = _assign_dense(
            np.ascontiguousarray(pred, dtype=np.float64), np.ascontiguousarray(sigma, dtype=np.float64),
            np.ascontiguousarray(points, dtype=np.float64), avail, float(gate), float(ratio), float(floor))
        return Assignment(col=out_col, d2=out_d2, ambiguous=amb)
    if available is None:
        cand = np.arange(n, dtype=np.int64)
    else:
        cand = np.flatnonzero(available).astype(np.int64)
    if cand.size == 0:
        return _empty(r)
    if cand.size > DENSE_MAX_POINTS:
        sub = _candidate_columns(pred, sigma, points[cand], gate)
        cand = cand[sub]
        if cand.size == 0:
            return _empty(r)
    build = _build_numba if backend == "numba" else _build_numpy
    _d2, rows, cols, cost = build(
        np.ascontiguousarray(pred, dtype=np.float64), np.ascontiguousarray(sigma, dtype=np.float64),
        np.ascontiguousarray(points, dtype=np.float64), cand, float(gate),
    )
    if rows.size == 0:
        return _empty(r)
    if backend == "numba":
        ri, ci = _solve(cost, cols.size, float(gate))
        out_col, out_d2, amb = _finish_numba(cost, ri, ci, rows, cols, cand, r, float(gate), float(ratio), float(floor))
    else:
        ri, ci = linear_sum_assignment(cost)  # the reference: scipy on the whole block
        out_col, out_d2, amb = _finish_numpy(cost, ri, ci, rows, cols, cand, r, float(gate), float(ratio), float(floor))
    return Assignment(col=out_col, d2=out_d2, ambiguous=amb)


@njit(cache=True)
def _assign_dense(
    pred: FloatArray, sigma: FloatArray, points: FloatArray, available: BoolArray, gate: float, ratio: float,
    floor: float,
) -> tuple[IntArray, FloatArray, BoolArray]:  # pragma: no cover - compiled
    """``assign`` on a dense cloud in one call: build, solve, finish (the same kernels)."""
    r = pred.shape[0]
    cand = np.flatnonzero(available).astype(np.int64)
    if cand.shape[0] == 0:
        return np.full(r, -1, dtype=np.int64), np.full(r, np.inf), np.zeros(r, dtype=np.bool_)
    _d2, rows, cols, cost = _build_numba(pred, sigma, points, cand, gate)
    if rows.shape[0] == 0:
        return np.full(r, -1, dtype=np.int64), np.full(r, np.inf), np.zeros(r, dtype=np.bool_)
    ri, ci = _solve(cost, cols.shape[0], gate)
    return _finish_numba(cost, ri, ci, rows, cols, cand, r, gate, ratio, floor)


@njit(cache=True)
def _split_isolated(cost: FloatArray, nc: int, gate: float) -> tuple[IntArray, IntArray, IntArray, IntArray, FloatArray]:
    """The gated graph's isolated pairs (a row whose only gated column has no other gated row),
    and the rest of the problem: (pair rows, pair columns, rest rows, rest columns, rest cost
    with its own dummy columns). An isolated pair is a component of its own, and taking it
    (cost < gate) beats leaving both out (gate), so every optimum contains it."""
    nr = cost.shape[0]
    row_n = np.zeros(nr, dtype=np.int64)
    row_c = np.full(nr, -1, dtype=np.int64)
    col_n = np.zeros(nc, dtype=np.int64)
    for a in range(nr):
        for b in range(nc):
            if cost[a, b] < gate:
                row_n[a] += 1
                row_c[a] = b
                col_n[b] += 1
    iso = np.zeros(nr, dtype=np.bool_)
    col_taken = np.zeros(nc, dtype=np.bool_)
    n_iso = 0
    for a in range(nr):
        if row_n[a] == 1 and col_n[row_c[a]] == 1:
            iso[a] = True
            col_taken[row_c[a]] = True
            n_iso += 1
    pr = np.empty(n_iso, dtype=np.int64)
    pc = np.empty(n_iso, dtype=np.int64)
    rr = np.empty(nr - n_iso, dtype=np.int64)
    k = 0
    e = 0
    for a in range(nr):
        if iso[a]:
            pr[k] = a
            pc[k] = row_c[a]
            k += 1
        else:
            rr[e] = a
            e += 1
    rc = np.flatnonzero(~col_taken).astype(np.int64)
    n_rr = rr.shape[0]
    n_rc = rc.shape[0]
    sub = np.full((n_rr, n_rc + n_rr), _BIG)
    for x in range(n_rr):
        for y in range(n_rc):
            sub[x, y] = cost[rr[x], rc[y]]
        sub[x, n_rc + x] = cost[rr[x], nc + rr[x]]
    return pr, pc, rr, rc, sub


@njit(cache=True)
def _augment(cost: FloatArray, u: FloatArray, v: FloatArray, path: IntArray, row4col: IntArray,
             spc: FloatArray, i: int, sr: BoolArray, sc: BoolArray, remaining: IntArray) -> tuple[int, float]:
    """One shortest augmenting path from row i (``_lsap``): (sink column or -1, its reduced cost)."""
    nc = cost.shape[1]
    min_val = 0.0
    num_remaining = nc
    for it in range(nc):
        remaining[it] = nc - it - 1
    sr[:] = False
    sc[:] = False
    spc[:] = np.inf
    sink = -1
    while sink == -1:
        index = -1
        lowest = np.inf
        sr[i] = True
        for it in range(num_remaining):
            j = remaining[it]
            r = min_val + cost[i, j] - u[i] - v[j]
            if r < spc[j]:
                path[j] = i
                spc[j] = r
            if spc[j] < lowest or (spc[j] == lowest and row4col[j] == -1):
                lowest = spc[j]
                index = it
        min_val = lowest
        if min_val == np.inf:
            return -1, min_val
        j = remaining[index]
        if row4col[j] == -1:
            sink = j
        else:
            i = row4col[j]
        sc[j] = True
        num_remaining -= 1
        remaining[index] = remaining[num_remaining]
    return sink, min_val


@njit(cache=True)
def _lsap(cost: FloatArray) -> IntArray:
    """Minimum-cost assignment of every row of cost (R, C), R <= C, finite: the column of each
    row. The shortest-augmenting-path method scipy's ``linear_sum_assignment`` uses (Crouse,
    2016), in the same order, so it gives scipy's answer (tests/test_labeling_kernels.py)."""
    nr, nc = cost.shape
    u = np.zeros(nr)
    v = np.zeros(nc)
    spc = np.empty(nc)
    path = np.full(nc, -1, dtype=np.int64)
    col4row = np.full(nr, -1, dtype=np.int64)
    row4col = np.full(nc, -1, dtype=np.int64)
    sr = np.zeros(nr, dtype=np.bool_)
    sc = np.zeros(nc, dtype=np.bool_)
    remaining = np.empty(nc, dtype=np.int64)
    for cur in range(nr):
        sink, min_val = _augment(cost, u, v, path, row4col, spc, cur, sr, sc, remaining)
        if sink < 0:
            return np.full(nr, -1, dtype=np.int64)  # infeasible (never: finite costs, R <= C)
        u[cur] += min_val
        for i in range(nr):
            if sr[i] and i != cur:
                u[i] += min_val - spc[col4row[i]]
        for j in range(nc):
            if sc[j]:
                v[j] -= min_val - spc[j]
        j = sink
        while True:
            i = path[j]
            row4col[j] = i
            k = col4row[i]
            col4row[i] = j
            j = k
            if i == cur:
                break
    return col4row


@njit(cache=True)
def _solve(cost: FloatArray, nc: int, gate: float) -> tuple[IntArray, IntArray]:
    """``linear_sum_assignment(cost)`` (rows, columns of the block [real | one dummy per row]),
    with the isolated pairs taken directly and the contested rest (usually a few rows or none:
    a marker in its own gate, nobody else's) solved by ``_lsap``."""
    pr, pc, rr, rc, sub = _split_isolated(cost, nc, gate)
    n_rr = rr.shape[0]
    n_rc = rc.shape[0]
    ri = np.empty(pr.shape[0] + n_rr, dtype=np.int64)
    ci = np.empty(pr.shape[0] + n_rr, dtype=np.int64)
    ri[: pr.shape[0]] = pr
    ci[: pr.shape[0]] = pc
    if n_rr:
        sj = _lsap(sub)
        for x in range(n_rr):
            ri[pr.shape[0] + x] = rr[x]
            # dummy column y of the rest is its row rr[y]'s dummy
            ci[pr.shape[0] + x] = rc[sj[x]] if sj[x] < n_rc else nc + rr[sj[x] - n_rc]
    return ri, ci


@njit(cache=True)
def _finish_numba(
    cost: FloatArray, ri: IntArray, ci: IntArray, rows: IntArray, cols: IntArray, cand: IntArray, r: int,
    gate: float, ratio: float, floor: float,
) -> tuple[IntArray, FloatArray, BoolArray]:  # pragma: no cover - compiled
    """The assignment's pairs inside the gate and their ambiguity, in one pass (``_finish_numpy``)."""
    out_col = np.full(r, -1, dtype=np.int64)
    out_d2 = np.full(r, np.inf)
    amb = np.zeros(r, dtype=np.bool_)
    nr = rows.shape[0]
    nc = cols.shape[0]
    # the accepted pairs (a real column, inside the gate): their row -> column in the block
    pick = np.full(nr, -1, dtype=np.int64)
    for k in range(ri.shape[0]):
        a = ri[k]
        b = ci[k]
        if b < nc and cost[a, b] < gate:
            pick[a] = b
            out_col[rows[a]] = cand[cols[b]]
            out_d2[rows[a]] = cost[a, b]
    if ratio > 0.0:
        for a in range(nr):
            b = pick[a]
            if b < 0:
                continue
            second = _BIG
            for c in range(nc):
                if c != b and cost[a, c] < second:
                    second = cost[a, c]
            for e in range(nr):
                if e != a and cost[e, b] < second:
                    second = cost[e, b]
            amb[rows[a]] = second < ratio * max(cost[a, b], floor)
    return out_col, out_d2, amb


def _finish_numpy(
    cost: FloatArray, ri: IntArray, ci: IntArray, rows: IntArray, cols: IntArray, cand: IntArray, r: int,
    gate: float, ratio: float, floor: float,
) -> tuple[IntArray, FloatArray, BoolArray]:
    """Reference path of ``_finish_numba`` (same results)."""
    out_col = np.full(r, -1, dtype=np.int64)
    out_d2 = np.full(r, np.inf)
    amb = np.zeros(r, dtype=bool)
    nc = cols.size
    take = ci < nc
    ri = ri[take]
    ci = ci[take]
    if ri.size == 0:
        return out_col, out_d2, amb
    block = cost[:, :nc]
    chosen = block[ri, ci]
    ok = chosen < gate
    ri = ri[ok]
    ci = ci[ok]
    chosen = chosen[ok]
    g_rows = rows[ri]
    out_col[g_rows] = cand[cols[ci]]
    out_d2[g_rows] = chosen
    if ratio > 0.0 and ri.size:
        # the second-best gated candidate of the row, and of the point, against the chosen one
        row_vals = block[ri].copy()
        row_vals[np.arange(ri.size), ci] = _BIG
        col_vals = block[:, ci].copy()
        col_vals[ri, np.arange(ri.size)] = _BIG
        second = np.minimum(row_vals.min(axis=1), col_vals.min(axis=0))
        amb[g_rows] = second < ratio * np.maximum(chosen, floor)
    return out_col, out_d2, amb


def kabsch(src: FloatArray, dst: FloatArray, *, yaw_only: bool = False, up_axis: int = 2) -> tuple[FloatArray, FloatArray]:
    """Rigid (R, t) minimising |R·src + t − dst|² over corresponding rows (K, 3), K ≥ 1.

    yaw_only: rotation restricted to turns about the world ``up_axis`` (for standing subjects).
    """
    cs = src.mean(axis=0)
    cd = dst.mean(axis=0)
    a = src - cs
    b = dst - cd
    if yaw_only or src.shape[0] < 3:
        i, j = [k for k in range(3) if k != up_axis]
        sxx = float(np.sum(a[:, i] * b[:, i] + a[:, j] * b[:, j]))
        sxy = float(np.sum(a[:, i] * b[:, j] - a[:, j] * b[:, i]))
        th = float(np.arctan2(sxy, sxx))
        rot = np.eye(3)
        c, s = np.cos(th), np.sin(th)
        rot[i, i] = c
        rot[i, j] = -s
        rot[j, i] = s
        rot[j, j] = c
    else:
        h = a.T @ b
        u, _, vt = np.linalg.svd(h)
        dsign = np.sign(np.linalg.det(vt.T @ u.T))
        if dsign == 0:
            dsign = 1.0
        rot = vt.T @ np.diag([1.0, 1.0, dsign]) @ u.T
    t = cd - rot @ cs
    return rot, t
