"""Re-acquisition of a lost *chain* of segments (an arm: clavicle, humerus, forearm, hand) by a
beam search scored by the kinematic fit.

``reacquire.search_segment`` finds one lost segment about its joint centre, which the parent's
pose fixes. When the parent is lost too (a whole arm unseen since the boot, the subject standing
in a pose far from the model's neutral one), there is no joint centre to search about, and a
model that is 20–40 mm off its subject (an uncalibrated or roughly calibrated subject file) puts
the predicted markers out of every gate. This search walks the chain from its anchored end
(proximal first): for each segment in turn, the points on the shell about its joint centre (as
the best chains found so far place it) are candidates, a segment with several markers keeps only
candidate tuples (of two markers at least) whose distances match its rigid body, a segment is
labeled only in states that labeled its parent (a foot never takes a shank's points), and every
hypothesis is scored by a fit of the whole subject with the hypothesis added, from a warm start
with the segment's joint turned towards its candidates (``_swing``). The ``beam`` best partial
labelings go on to the next segment. Score = sum of squared residuals over all labeled markers
(each capped at ``cap_mm``), plus each unlabeled chain marker's miss cost squared (``miss_mm``,
per marker from the labeler): a marker is worth labeling when its residual, and what it does to
the rest of the fit, stays under its miss cost.

The result is taken when every labeled chain marker ends within its bound (``accept_mm`` and its
miss cost) and no labeling of the chain with a *different set of points* scores within
``distinct_mm2`` of it (two candidate points for one hand: ambiguous, nothing is taken).
Labelings of the same points in another order (two wrist markers exchanged) that score within
``distinct_mm2`` of each other are decided by the joint prior (``prior_mm2``): the forearm turned
less from its mean. The prior never decides whether to label.

Cost: one fit (≈ 50 µs + 20 µs per iteration on the demo model) per hypothesis, at most
``beam × (max_hypotheses + 1)`` per segment of the chain: 0.1–7 ms a search on this machine. The
labeler runs it for limbs lost for good only (``Labeler._search_lost_chains``).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from vststream.kinematics.tree import Skeleton
from vststream.labeling.kernels import nb_prior_dev2

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, slots=True, kw_only=True)
class ChainConfig:
    #: a point is a candidate for marker m when | |p − c| − r_m | is below this (mm).
    shell_mm: float = 40.0
    #: a candidate tuple of one rigid segment keeps its model distances within this (mm).
    rigid_mm: float = 25.0
    #: the residual (mm) a chain marker left unlabeled is charged in the score.
    miss_mm: float = 50.0
    #: a residual counts at most this (mm) in the score.
    cap_mm: float = 80.0
    #: the result stands only when every labeled chain marker is this close to its model marker (mm).
    accept_mm: float = 50.0
    #: a labeling with other points scoring within this (mm²) of the best makes the search ambiguous.
    distinct_mm2: float = 300.0
    beam: int = 3
    #: hypotheses per state and segment (best pre-scores first), "none" not counted.
    max_hypotheses: int = 8
    #: shell candidates kept per marker (smallest shell error first).
    max_candidates: int = 6
    #: weight (mm²) of one squared standard deviation of the chain joints' prior: of two labelings
    #: of the same points that fit alike (two wrist markers placed symmetric about the forearm,
    #: which a half turn of the forearm swaps exactly) the one nearer the joint MEAN wins. It never
    #: decides whether to label (a raised arm is far from its mean and still there).
    prior_mm2: float = 300.0
    #: fit iterations per hypothesis.
    iterations: int = 15


def group_parents(skel: Skeleton, groups: list[tuple[int, IntArray]]) -> IntArray:
    """(G,) for each rigid group, the group of its nearest ancestor segment that owns one, or −1
    when a segment without a group (a Free-jointed body: pelvis, thorax) comes first."""
    owner = {int(s): g for g, (s, _) in enumerate(groups)}
    covered = np.full(skel.n_segments, -1, dtype=np.int64)
    for g, (_, mk) in enumerate(groups):
        covered[np.unique(skel.marker_segment[mk])] = g
    out = np.full(len(groups), -1, dtype=np.int64)
    for g, (s, _) in enumerate(groups):
        p = int(skel.parent[s])
        while p >= 0:
            if p in owner:
                out[g] = owner[p]
                break
            if covered[p] >= 0 and covered[p] != g:  # a Dummy-attached segment of another group
                out[g] = int(covered[p])
                break
            if int(skel.joint_type[p]) == 6 or int((skel.marker_segment == p).sum()) > 0:
                break  # a Free body (or any marked segment outside the groups) anchors the chain
            p = int(skel.parent[p])
    return out


@dataclass(slots=True)
class _State:
    lab: IntArray
    fit: Any
    score: float
    prior: float = 0.0  # the prior term alone (mm²): it decides between permutations only


def prior_dofs(skel: Skeleton, segments: IntArray) -> tuple[IntArray, FloatArray, FloatArray]:
    """The free rotational DOFs of ``segments`` (non-root joints), their prior means and variances."""
    dofs: list[int] = []
    for s in segments.tolist():
        if int(skel.parent[s]) < 0 or int(skel.joint_type[s]) == 6:
            continue
        a = int(skel.dof_start[s])
        dofs.extend(d for d in range(a, a + int(skel.dof_count[s])) if not bool(skel.dof_locked[d]))
    idx = np.asarray(dofs, dtype=np.int64)
    var = np.diag(skel.covariance)[idx] if idx.size else np.zeros(0)
    var = np.where(np.isfinite(var) & (var > 1e-6), var, 1.0)
    return idx, np.asarray(skel.mean, dtype=np.float64)[idx], var


def score_labels(
    fit: Any, lab: IntArray, chain_markers: IntArray, cfg: ChainConfig,
    prior: tuple[IntArray, FloatArray, FloatArray] | None = None, miss_mm: FloatArray | None = None,
) -> float:
    """mm²: capped squared residuals of the labeled markers, the miss cost² of every unlabeled chain
    marker (``miss_mm`` (M,) per marker, else ``cfg.miss_mm``), and ``prior_mm2`` per unit of the
    chain joints' squared prior deviation (in standard deviations)."""
    res = np.asarray(fit.residuals, dtype=np.float64)
    used = (lab >= 0) & np.isfinite(res)
    r = np.minimum(res[used], cfg.cap_mm)
    missing = chain_markers[lab[chain_markers] < 0]
    miss = np.full(missing.size, cfg.miss_mm) if miss_mm is None else np.asarray(miss_mm, dtype=np.float64)[missing]
    out = float(np.sum(r * r)) + float(np.sum(miss * miss))
    if prior is not None:
        out += prior_cost(fit, prior, cfg)
    return out


def prior_cost(fit: Any, prior: tuple[IntArray, FloatArray, FloatArray], cfg: ChainConfig) -> float:
    """``prior_mm2`` per squared standard deviation of the joints' distance from their prior mean."""
    if not prior[0].size:
        return 0.0
    # an angle's deviation wraps: a forearm turned by 2π is not turned at all
    return cfg.prior_mm2 * nb_prior_dev2(np.ascontiguousarray(fit.q, dtype=np.float64), *prior)


def _hypotheses(
    centre: FloatArray, model: FloatArray, points: FloatArray, avail: BoolArray, cfg: ChainConfig
) -> list[tuple[float, tuple[int, ...]]]:
    """Candidate labelings (pre-score, point index per marker or −1) of one rigid group."""
    k = model.shape[0]
    idx = np.flatnonzero(avail)
    if idx.size == 0:
        return []
    r_m = np.linalg.norm(model - centre, axis=1)
    r_p = np.linalg.norm(points[idx] - centre, axis=1)
    err = np.abs(r_p[None, :] - r_m[:, None])  # (K, N)
    cands: list[list[int]] = []
    for j in range(k):
        ok = np.flatnonzero(err[j] < cfg.shell_mm)
        ok = ok[np.argsort(err[j][ok])[: cfg.max_candidates]]
        cands.append([int(x) for x in ok] + [-1])
    dm = np.linalg.norm(model[:, None, :] - model[None, :, :], axis=2)
    out: list[tuple[float, tuple[int, ...]]] = []
    for combo in itertools.product(*cands):
        sel = [j for j in range(k) if combo[j] >= 0]
        if not sel or (k >= 2 and len(sel) < 2):
            continue  # a group of several markers is taken with two at least (its rigid shape confirms them)
        used = [combo[j] for j in sel]
        if len(set(used)) != len(used):
            continue
        pre = float(sum(err[j, combo[j]] for j in sel))
        if len(sel) >= 2:
            p = points[idx[used]]
            dp = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
            rig = float(np.abs(dp - dm[np.ix_(sel, sel)]).max())
            if rig > cfg.rigid_mm:
                continue
            pre += rig
        pre += (k - len(sel)) * cfg.shell_mm  # fuller labelings first
        out.append((pre, tuple(int(idx[c]) if c >= 0 else -1 for c in combo)))
    out.sort(key=lambda h: h[0])
    return out[: cfg.max_hypotheses]


#: Starting angles (rad) tried per DOF of a Hinge or Hardy-Spicer joint by ``_swing``.
SWING_GRID = np.linspace(-np.pi, np.pi, 12, endpoint=False)
#: grid angles whose squared marker error is within this fraction (and mm²) of the best are a tie.
SWING_TIE = 1e-9
SWING_TIE_MM2 = 1e-6


def _swing(skel: Skeleton, s: int, q: FloatArray, seg_R: FloatArray, centre: FloatArray, model: FloatArray,
           pts: FloatArray) -> FloatArray:
    """The warm start of a hypothesis: the segment's joint turned about its centre so that its
    markers point at their candidate points (LM from a hand hanging down would need many iterations
    to swing it up, and can stop on the wrong side). Ball: the shortest turn (one marker) or the
    best rotation (several). Hinge / Hardy-Spicer: the best of a grid of joint angles (the group's
    markers turn rigidly about the centre: ``x(q) = c + F·J(q)·J(q_now)ᵀ·Fᵀ·(x_now − c)`` with F the
    joint frame), kept only when it beats the current angles."""
    from vststream.geometry.rotations import helical_to_matrix, matrix_to_helical
    from vststream.labeling.assign import kabsch

    jt = int(skel.joint_type[s])
    if model.shape[0] == 0 or jt not in (1, 2, 3):
        return q
    p = int(skel.parent[s])
    j2w = (seg_R[p] if p >= 0 else np.eye(3)) @ skel.pre_R[s]
    k = int(skel.dof_start[s])
    a = model - centre
    b = pts - centre
    out = q.copy()
    if jt == 3:  # Ball
        if model.shape[0] == 1:
            u = a[0] / max(float(np.linalg.norm(a[0])), 1e-9)
            v = b[0] / max(float(np.linalg.norm(b[0])), 1e-9)
            axis = np.cross(u, v)
            sn = float(np.linalg.norm(axis))
            if sn < 1e-9:
                return q
            d_R = helical_to_matrix(axis / sn * float(np.arctan2(sn, float(u @ v))))
        else:
            d_R, _ = kabsch(a, b)
        j_new = j2w.T @ d_R @ j2w @ helical_to_matrix(q[k:k + 3])
        out[k:k + 3] = matrix_to_helical(j_new)
        return out
    locked = skel.dof_locked[k:k + (1 if jt == 1 else 2)]
    if jt == 1:
        grid = SWING_GRID[:, None]
    else:
        g0, g1 = np.meshgrid(SWING_GRID, SWING_GRID, indexing="ij")
        grid = np.stack([g0.ravel(), g1.ravel()], axis=1)
    cur = q[k:k + grid.shape[1]]
    grid = np.where(locked[None, :], cur[None, :], grid)
    grid = np.vstack([cur[None, :], grid])

    def joint_R(qs: FloatArray) -> FloatArray:
        r = helical_to_matrix(skel.axes[s, 0][None, :] * qs[:, 0:1])
        if jt == 2:
            r = r @ helical_to_matrix(skel.axes[s, 1][None, :] * qs[:, 1:2])
        return np.asarray(r, dtype=np.float64)

    j_now = joint_R(cur[None, :])[0]
    local = (j2w @ j_now).T @ a.T  # (3, K): the markers in the moved joint frame
    x = np.einsum("ij,bjk,kl->bil", j2w, joint_R(grid), local)  # (B, 3, K)
    err = np.sum((x - b.T[None, :, :]) ** 2, axis=(1, 2))
    best = int(np.argmin(err))
    # grid angles that fit equally (a Hardy-Spicer joint at (a, b) and at (a + π, π − b) differs by a
    # half turn about the segment's axis, which maps markers placed symmetric about it onto each
    # other): the one nearest the joint's prior mean, never the last bits of the sums (the current
    # angles, entry 0, stay when they are among them)
    tie = np.flatnonzero(err <= err[best] * (1.0 + SWING_TIE) + SWING_TIE_MM2)
    if tie[0] == 0:
        best = 0
    elif tie.size > 1:
        mean = np.asarray(skel.mean, dtype=np.float64)[k:k + grid.shape[1]]
        dev = np.angle(np.exp(1j * (grid[tie] - mean[None, :])))
        best = int(tie[int(np.argmin(np.sum(dev * dev, axis=1)))])
    if best == 0:
        return q
    out[k:k + grid.shape[1]] = grid[best]
    return out


def _prune(states: list[_State], chain_markers: IntArray, cfg: ChainConfig) -> list[_State]:
    """The ``beam`` best states by score; of states labeling the same points in another order whose
    scores are within ``distinct_mm2``, only the one with the lowest score + prior stays (two wrist
    markers exchanged: the forearm turned less from its mean)."""
    states = sorted(states, key=lambda st: st.score)
    kept: list[_State] = []
    for st in states:
        c = st.lab[chain_markers]
        key = frozenset(c[c >= 0].tolist())
        clash = None
        for j, o in enumerate(kept):
            oc = o.lab[chain_markers]
            if frozenset(oc[oc >= 0].tolist()) == key and not np.array_equal(oc, c) \
                    and st.score - o.score < cfg.distinct_mm2:
                clash = j
                break
        if clash is None:
            kept.append(st)
        elif st.score + st.prior < kept[clash].score + kept[clash].prior:
            kept[clash] = st
    kept.sort(key=lambda st: st.score)
    return kept[: max(cfg.beam, 1)]


def search_chain(
    skel: Skeleton,
    groups: list[tuple[int, IntArray]],
    chain: list[int],
    lab: IntArray,
    points: FloatArray,
    avail: BoolArray,
    fit_fn: Callable[[IntArray, FloatArray], Any],
    base_fit: Any,
    cfg: ChainConfig,
    miss_mm: FloatArray | None = None,
    parents: IntArray | None = None,
) -> tuple[IntArray, Any, float] | None:
    """Labels for the chain's groups (the rest of ``lab`` unchanged), the fit and its score, or None.

    lab: (M,) the subject's current labels (the chain's markers unlabeled); avail: (N,) points
    free to take; fit_fn(labels, q0) fits the subject; base_fit: the fit of ``lab``; miss_mm: (M,)
    per marker, the residual it may keep (its miss cost and acceptance bound), else ``cfg.miss_mm``;
    parents: (G,) ``group_parents``: a group is labeled only in states that labeled its parent group
    (when that is in the chain), so that a foot never takes the points of a shank left unlabeled.
    """
    miss = np.full(lab.shape[0], cfg.miss_mm) if miss_mm is None else np.asarray(miss_mm, dtype=np.float64)
    chain_markers = np.concatenate([groups[g][1] for g in chain]).astype(np.int64)
    prior = prior_dofs(skel, np.unique(skel.marker_segment[chain_markers]))
    start = _State(lab=lab.copy(), fit=base_fit, score=score_labels(base_fit, lab, chain_markers, cfg, None, miss))
    beam = [start]
    for g in chain:
        s, sm = groups[g]
        nxt: list[_State] = []
        pg = int(parents[g]) if parents is not None else -1
        for st in beam:
            nxt.append(st)  # "none": the group stays unlabeled
            if pg in chain and not bool((st.lab[groups[pg][1]] >= 0).any()):
                continue  # the parent group is unlabeled in this state: nothing to hang this one on
            seg_R = np.asarray(st.fit.seg2world_R, dtype=np.float64)
            seg_t = np.asarray(st.fit.seg2world_t, dtype=np.float64)
            p = int(skel.parent[s])
            centre = skel.pre_t[s].copy() if p < 0 else seg_t[p] + seg_R[p] @ skel.pre_t[s]
            model = np.asarray(st.fit.model_markers, dtype=np.float64)[sm]
            free = avail.copy()
            free[st.lab[st.lab >= 0]] = False
            for _, combo in _hypotheses(centre, model, points, free, cfg):
                lab2 = st.lab.copy()
                lab2[sm] = np.asarray(combo, dtype=np.int64)
                sel = np.asarray(combo) >= 0
                q0 = _swing(skel, s, np.asarray(st.fit.q, dtype=np.float64), seg_R, centre, model[sel],
                            points[np.asarray(combo)[sel]])
                fit = fit_fn(lab2, q0)
                q = np.asarray(fit.q)
                if not np.all(np.isfinite(q)):
                    continue
                nxt.append(_State(lab=lab2, fit=fit, score=score_labels(fit, lab2, chain_markers, cfg, None, miss),
                                  prior=prior_cost(fit, prior, cfg)))
        beam = _prune(nxt, chain_markers, cfg)

    best = beam[0]
    # labelings of the same points in another order (two wrist markers exchanged) that fit about as
    # well: the joint prior decides (the forearm turned less from its mean)
    pts0 = frozenset(best.lab[chain_markers][best.lab[chain_markers] >= 0].tolist())
    perms = [st for st in beam if frozenset(st.lab[chain_markers][st.lab[chain_markers] >= 0].tolist()) == pts0
             and int((st.lab[chain_markers] >= 0).sum()) == len(pts0) and st.score - best.score < cfg.distinct_mm2]
    best = min(perms, key=lambda st: st.score + st.prior)
    new = best.lab[chain_markers]
    if not (new >= 0).any():
        return None
    res = np.asarray(best.fit.residuals, dtype=np.float64)[chain_markers]
    bound = np.minimum(miss[chain_markers], cfg.accept_mm)
    if bool(np.any((new >= 0) & ~(np.nan_to_num(res, nan=np.inf) <= bound))):
        return None
    for other in beam[1:]:
        o = other.lab[chain_markers]
        both = (o >= 0) & (new >= 0)
        clash = bool((o[both] != new[both]).any()) or bool(
            np.isin(o[(o >= 0) & (new < 0)], new[new >= 0]).any() or np.isin(new[(new >= 0) & (o < 0)], o[o >= 0]).any()
        )
        if clash and other.score - best.score < cfg.distinct_mm2 and \
                frozenset(o[o >= 0].tolist()) != frozenset(new[new >= 0].tolist()):
            return None  # another set of points explains the chain about as well: ambiguous
    return best.lab, best.fit, best.score
