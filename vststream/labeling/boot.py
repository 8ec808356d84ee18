"""Boot from nothing: find a subject standing near a reference pose anywhere, any heading.

1. Candidate body centres: mean-shift of the free points with a horizontal window as wide as
   the reference marker cloud (one candidate per body-sized cluster, best-populated first).
2. Heading hypotheses: ``n_headings`` turns about the vertical axis at every centre.
3. For each hypothesis a gated ICP: assignment (``linear_sum_assignment`` with a missing option
   per marker) → rigid fit (yaw only first, then full Kabsch) with a shrinking radius; its cost
   is Σ min(d², r²) over all markers, so a hypothesis that explains more markers wins.
4. The best hypothesis becomes the root pose of the reference joint state, then a few rounds of
   assignment + full kinematic fit with shrinking gates pull the limbs in.
5. Accepted when enough markers are labeled with a small residual; otherwise ``None``.

The reference poses are the model's neutral state (``skel.zero_state()``) and, for a
re-initialisation, the subject's last fitted pose (its root is replaced by each hypothesis).

``warm_boot`` is the same ICP from a tracked subject's last pose only, about where it was: after
frames it never saw (the labeler's ``gap_boots``), a few hypotheses instead of the full search.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from vststream.geometry.rotations import helical_to_matrix, matrix_to_helical
from vststream.kinematics.forward import forward
from vststream.kinematics.tree import JointType, Skeleton
from vststream.labeling.assign import assign, kabsch
from vststream.labeling.reacquire import (
    CLUSTER_MAX_POINTS,
    cluster_match,
    dummy_owner,
    rigid_groups,
    search_segment,
)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

#: ``_search_unlabeled``: rounds of search and fit at most (a group waits for its parent's fit).
SEARCH_DEPTH = 4


class FitLike(Protocol):
    @property
    def q(self) -> FloatArray: ...
    @property
    def model_markers(self) -> FloatArray: ...
    @property
    def residuals(self) -> FloatArray: ...
    @property
    def rms_mm(self) -> float: ...


class SolverLike(Protocol):
    def fit(self, observed: Any, q0: Any = None, *, weights: Any = None, iterations: int | None = None) -> Any: ...


@dataclass(frozen=True, slots=True, kw_only=True)
class BootConfig:
    n_headings: int = 12
    n_centres: int = 4
    #: ICP radii (mm), widest first.
    icp_radii_mm: tuple[float, ...] = (300.0, 200.0, 120.0, 80.0, 50.0)
    #: gates (mm) of the assign + fit refinement rounds.
    refine_radii_mm: tuple[float, ...] = (80.0, 50.0, 30.0, 20.0, 12.0)
    refine_iterations: int = 6
    #: accept when at least this fraction of the markers (and ``min_markers``) is labeled...
    accept_fraction: float = 0.5
    min_markers: int = 4
    #: ...with an RMS residual at most this (mm).
    accept_rms_mm: float = 12.0
    up_axis: int = 2
    #: seed points tried for the mean-shift centres (bounded work on large clouds).
    max_seeds: int = 24
    #: rigidity tolerance (mm) of the segment search about joint centres.
    search_tol_mm: float = 20.0
    #: an ICP boot labeling this fraction of min(points, markers) is taken without the cluster search.
    good_enough_fraction: float = 0.9
    #: with more than crowd_factor × M points, the ICP refinement keeps the points within
    #: body_window × the reference's horizontal radius of the chosen body centre.
    crowd_factor: float = 1.3
    body_window: float = 1.6
    #: rigid-cluster candidates tried for the root, and label-and-fit passes per candidate.
    cluster_candidates: int = 6
    cluster_passes: int = 4
    #: rigidity tolerance (mm) of the cluster match of Free children (a Thorax's markers vary more).
    child_cluster_tol_mm: float = 30.0
    #: the search of unlabeled groups about their joint centres waits for each group's parent to
    #: be placed by markers of its own (``_search_unlabeled``); False: every group is searched at
    #: once, about where the fit holds its parent (the boot before 2026-12-25, night).
    wait_for_parents: bool = True


@dataclass(frozen=True, slots=True, kw_only=True)
class BootResult:
    labels: IntArray  # (M,) index into the points given, -1 unlabeled
    fit: Any  # the solver's result at the accepted pose
    cost: float
    n_labeled: int


def free_root(skel: Skeleton) -> int:
    """Index of the first root segment with a Free joint, -1 if the subject cannot move freely."""
    for s in range(skel.n_segments):
        if int(skel.parent[s]) < 0 and int(skel.joint_type[s]) == JointType.FREE:
            return s
    return -1


def free_roots(skel: Skeleton) -> list[int]:
    """Every root segment with a Free joint (a model may have several: pyCGM's Pelvis, Thorax, Head)."""
    return [s for s in range(skel.n_segments) if int(skel.parent[s]) < 0 and int(skel.joint_type[s]) == JointType.FREE]


def move_root(skel: Skeleton, q_ref: FloatArray, rot: FloatArray, trans: FloatArray) -> FloatArray:
    """The joint state that is ``q_ref`` moved rigidly by the world transform (rot, trans).

    Every Free root moves; a subject without one cannot move (returned unchanged)."""
    q = q_ref.copy()
    for r in free_roots(skel):
        d0 = int(skel.dof_start[r])
        q[d0 : d0 + 6] = move_root_only(skel, q_ref, r, rot, trans)[d0 : d0 + 6]
    q[skel.dof_locked] = skel.dof_lock_value[skel.dof_locked]
    return q


def move_free_segment(skel: Skeleton, q_ref: FloatArray, seg: int, rot: FloatArray, trans: FloatArray) -> FloatArray:
    """``q_ref`` with the Free-jointed segment ``seg`` (a root, or a child such as pyCGM's Thorax)
    moved rigidly in the world by (rot, trans), its parent unmoved, its Free-jointed children
    (pyCGM's Thorax, Head under a pelvis) left where they are in the world and its Ball-jointed
    ones (the hips, the clavicles) turned as they were in the world.

    A child's state is relative to its parent: moved with the segment alone, a thorax would be
    carried as far as the pelvis is moved, and a turn of the pelvis would swing the legs with it."""
    p0 = forward(skel, q_ref)
    r0 = p0.seg2world_R[0][seg]
    t0 = p0.seg2world_t[0][seg]
    q = q_ref.copy()
    par = int(skel.parent[seg])
    # the segment's joint frame in the world: its parent's frame (the world for a root) and pre
    jr = skel.pre_R[seg] if par < 0 else p0.seg2world_R[0][par] @ skel.pre_R[seg]
    o = skel.pre_t[seg] if par < 0 else p0.seg2world_t[0][par] + p0.seg2world_R[0][par] @ skel.pre_t[seg]
    d0 = int(skel.dof_start[seg])
    q[d0 : d0 + 3] = matrix_to_helical(jr.T @ rot @ jr @ helical_to_matrix(q_ref[d0 : d0 + 3]))
    q[d0 + 3 : d0 + 6] = jr.T @ (rot @ (o + jr @ q_ref[d0 + 3 : d0 + 6]) + trans - o)
    r1 = rot @ r0
    t1 = rot @ t0 + trans
    for c in range(skel.n_segments):
        if int(skel.parent[c]) != seg or int(skel.joint_type[c]) not in (JointType.FREE, JointType.BALL):
            continue
        d0 = int(skel.dof_start[c])
        # the child's moved joint frame in the world (jacobian.nb_forward), kept
        jc = r0 @ skel.pre_R[c]
        jc1 = r1 @ skel.pre_R[c]
        q[d0 : d0 + 3] = matrix_to_helical(jc1.T @ jc @ helical_to_matrix(q_ref[d0 : d0 + 3]))
        if int(skel.joint_type[c]) == JointType.FREE:
            oc = t0 + r0 @ skel.pre_t[c] + jc @ q_ref[d0 + 3 : d0 + 6]
            q[d0 + 3 : d0 + 6] = jc1.T @ (oc - t1 - r1 @ skel.pre_t[c])
    q[skel.dof_locked] = skel.dof_lock_value[skel.dof_locked]
    return q


def move_root_only(skel: Skeleton, q_ref: FloatArray, root: int, rot: FloatArray, trans: FloatArray) -> FloatArray:
    """``q_ref`` with the one Free root ``root`` moved rigidly by the world transform (rot, trans)
    (its children, whatever their joints, move with it)."""
    q = q_ref.copy()
    d0 = int(skel.dof_start[root])
    pre_r = skel.pre_R[root]
    pre_t = skel.pre_t[root]
    rj = helical_to_matrix(q_ref[d0 : d0 + 3])
    tj = q_ref[d0 + 3 : d0 + 6]
    q[d0 : d0 + 3] = matrix_to_helical(pre_r.T @ rot @ pre_r @ rj)
    q[d0 + 3 : d0 + 6] = pre_r.T @ (rot @ (pre_r @ tj + pre_t) + trans - pre_t)
    return q


def _yaw_part(rot: FloatArray, up_axis: int) -> FloatArray:
    """The turn about the vertical axis closest to ``rot``."""
    i, j = [k for k in range(3) if k != up_axis]
    th = float(np.arctan2(rot[j, i] - rot[i, j], rot[i, i] + rot[j, j]))
    return _rot_about(up_axis, th)


def _rot_about(axis: int, theta: float) -> FloatArray:
    v = np.zeros(3)
    v[axis] = theta
    out: FloatArray = helical_to_matrix(v)
    return out


def body_centres(points: FloatArray, radius_mm: float, cfg: BootConfig) -> list[FloatArray]:
    """Mean-shift centres of body-sized clusters, most-populated first (at most ``n_centres``)."""
    k = points.shape[0]
    if k == 0:
        return []
    hz = [a for a in range(3) if a != cfg.up_axis]
    flat = points[:, hz]
    seeds_idx = np.unique(np.linspace(0, k - 1, min(k, cfg.max_seeds)).astype(np.int64))
    centres: list[tuple[int, FloatArray]] = []
    r2 = radius_mm * radius_mm
    for i in seeds_idx:
        c = flat[i].copy()
        members = np.zeros(k, dtype=bool)
        for _ in range(4):
            d2 = np.sum((flat - c) ** 2, axis=1)
            members = d2 < r2
            if not members.any():
                break
            c = flat[members].mean(axis=0)
        if not members.any():
            continue
        centre3 = points[members].mean(axis=0)
        if any(float(np.sum((cc[hz] - centre3[hz]) ** 2)) < (0.25 * radius_mm) ** 2 for _, cc in centres):
            continue
        centres.append((int(members.sum()), centre3))
    centres.sort(key=lambda t: -t[0])
    return [c for _, c in centres[: cfg.n_centres]]


def _icp(
    ref: FloatArray, points: FloatArray, rot: FloatArray, trans: FloatArray, cfg: BootConfig
) -> tuple[float, FloatArray, FloatArray]:
    m = ref.shape[0]
    for k, radius in enumerate(cfg.icp_radii_mm):
        x = ref @ rot.T + trans
        a = assign(x, np.full(m, radius / 4.0), points, gate=16.0, ratio=0.0)
        ok = a.col >= 0
        if int(ok.sum()) < 3:
            return float("inf"), rot, trans
        d_rot, d_t = kabsch(x[ok], points[a.col[ok]], yaw_only=k < 2, up_axis=cfg.up_axis)
        rot = d_rot @ rot
        trans = d_rot @ trans + d_t
    radius = cfg.icp_radii_mm[-1]
    x = ref @ rot.T + trans
    a = assign(x, np.full(m, radius / 4.0), points, gate=16.0, ratio=0.0)
    d2 = np.where(a.col >= 0, np.sum((x - points[np.maximum(a.col, 0)]) ** 2, axis=1), np.inf)
    cost = float(np.sum(np.minimum(d2, radius * radius)))
    return cost, rot, trans


def _search_unlabeled(
    skel: Skeleton, fit: Any, points: FloatArray, labels: IntArray, groups: Sequence[tuple[int, IntArray]],
    tol_mm: float, solver: SolverLike | None = None, iterations: int = 0, wait: bool = True,
) -> Any:
    """Each unlabeled group is searched about its joint centre as ``fit`` places it, once the
    group's parent has a marker of its own labeled. A parent with none is held where the prior
    puts it, which can be tens of mm off (a trunk leaning 8° moves the neck 65 mm), and
    a near-symmetric group then matches its half-turned labeling better than its own (the demo's
    head booted facing backwards, its four markers 20 mm off), or an arm takes points of the
    other arm. A group whose parent is found in the same pass waits for it to be fitted: with a
    ``solver`` the labels found are fitted (``iterations``) and the waiting groups searched, up to
    ``SEARCH_DEPTH`` passes. Returns the last fit (``fit`` itself when nothing waited)."""
    for _ in range(SEARCH_DEPTH):
        waiting = _search_pass(skel, fit, points, labels, groups, tol_mm, wait)
        if solver is None or not waiting:
            break
        ok = labels >= 0
        obs = np.full((skel.n_markers, 3), np.nan)
        obs[ok] = points[labels[ok]]
        fit = solver.fit(obs, np.asarray(fit.q, dtype=np.float64), iterations=iterations)
    return fit


def _search_pass(
    skel: Skeleton, fit: Any, points: FloatArray, labels: IntArray, groups: Sequence[tuple[int, IntArray]],
    tol_mm: float, wait: bool = True,
) -> bool:
    """One pass of ``_search_unlabeled`` (groups in tree order); whether a group waits for a
    parent group found in it. A group whose parent has no marker labeled (its own, or those of
    segments hung on it by Dummy joints) is not searched: the fit holds that parent where the
    prior puts it."""
    seg_R = np.asarray(fit.seg2world_R, dtype=np.float64)
    seg_t = np.asarray(fit.seg2world_t, dtype=np.float64)
    model = np.asarray(fit.model_markers, dtype=np.float64)
    taken = np.zeros(points.shape[0], dtype=bool)
    taken[labels[labels >= 0]] = True
    owner = dummy_owner(skel)
    mk_owner = owner[skel.marker_segment]
    has = np.zeros(skel.n_segments, dtype=bool)
    has[mk_owner] = True
    placed = np.zeros(skel.n_segments, dtype=bool)
    placed[mk_owner[labels >= 0]] = True
    found_now = np.zeros(skel.n_segments, dtype=bool)
    waits = False
    for s, sm in groups:
        if (labels[sm] >= 0).any():
            continue
        p = int(skel.parent[s])
        a = int(owner[p]) if p >= 0 else -1
        while a >= 0 and not has[a]:
            a = int(skel.parent[a])
            a = int(owner[a]) if a >= 0 else -1
        if wait and a >= 0 and found_now[a]:
            waits = True
            continue
        if wait and a >= 0 and not placed[a]:
            continue
        centre = skel.pre_t[s].copy() if p < 0 else seg_t[p] + seg_R[p] @ skel.pre_t[s]
        found = search_segment(centre, model[sm], points, ~taken, tol_mm=tol_mm, max_angle_rad=2.5)
        if found is None:
            continue
        okf = found >= 0
        labels[sm[okf]] = found[okf]
        taken[found[okf]] = True
        found_now[s] = True
    return waits


def boot(
    skel: Skeleton,
    solver: SolverLike,
    points: FloatArray,
    *,
    cfg: BootConfig | None = None,
    references: Sequence[FloatArray] = (),
) -> BootResult | None:
    """Try to find the subject among ``points`` (K, 3); see the module docstring.

    Two hypothesis families compete: the reference pose at every centre and heading (ICP), and
    rigid-cluster matches of the largest Free segment grown segment by segment (for subjects far
    from the reference pose, e.g. a T-pose against an arms-down model). The result labeling the
    most markers wins (then the lower cost)."""
    cfg = cfg or BootConfig()
    a = _boot_icp(skel, solver, points, cfg, references)
    if a is not None and a.n_labeled >= cfg.good_enough_fraction * min(points.shape[0], skel.n_markers):
        return a
    b = _boot_cluster(skel, solver, points, cfg)
    if a is None:
        return b
    if b is None:
        return a
    return b if (b.n_labeled, -b.cost) > (a.n_labeled, -a.cost) else a


def _pred_distance(lab: IntArray, points: FloatArray, pred: FloatArray) -> float:
    """Mean distance of a candidate labeling's points to the predicted markers (front/back of a head)."""
    ok = lab >= 0
    return float(np.mean(np.linalg.norm(points[lab[ok]] - pred[ok], axis=1))) if ok.any() else float("inf")


def _finish(
    skel: Skeleton, solver: SolverLike, points: FloatArray, q: FloatArray, labels: IntArray, cfg: BootConfig,
    searchable: Sequence[tuple[int, IntArray]], need: int, cost: float,
) -> BootResult | None:
    """Final tight labeling + fit + acceptance, shared by both boot paths."""
    m = skel.n_markers
    ok = labels >= 0
    if int(ok.sum()) < 3:
        return None
    obs = np.full((m, 3), np.nan)
    obs[ok] = points[labels[ok]]
    fit = solver.fit(obs, q, iterations=cfg.refine_iterations * 3)
    x = np.asarray(fit.model_markers, dtype=np.float64)
    radius = cfg.refine_radii_mm[-1]
    a = assign(x, np.full(m, radius / 4.0), points, gate=16.0, ratio=0.0)
    labels = a.col
    fit = _search_unlabeled(skel, fit, points, labels, searchable, cfg.search_tol_mm, solver, cfg.refine_iterations,
                            cfg.wait_for_parents)
    ok = labels >= 0
    n_lab = int(ok.sum())
    if n_lab < need:
        return None
    obs = np.full((m, 3), np.nan)
    obs[ok] = points[labels[ok]]
    fit = solver.fit(obs, np.asarray(fit.q, dtype=np.float64), iterations=cfg.refine_iterations * 3)
    rms = float(fit.rms_mm)
    if not np.isfinite(rms) or rms > cfg.accept_rms_mm:
        return None
    return BootResult(labels=labels, fit=fit, cost=cost if np.isfinite(cost) else rms, n_labeled=n_lab)


def _boot_cluster(skel: Skeleton, solver: SolverLike, points: FloatArray, cfg: BootConfig) -> BootResult | None:
    m = skel.n_markers
    need = max(cfg.min_markers, int(np.ceil(cfg.accept_fraction * m)))
    if points.shape[0] < need or points.shape[0] > CLUSTER_MAX_POINTS:
        return None
    counts = np.bincount(skel.marker_segment, minlength=skel.n_segments)
    free_segs = [s for s in range(skel.n_segments) if int(skel.joint_type[s]) == JointType.FREE and counts[s] >= 3]
    roots = [s for s in free_segs if int(skel.parent[s]) < 0]
    if not roots:
        return None
    root = max(roots, key=lambda s: int(counts[s]))
    q_ref = skel.zero_state()
    ref = forward(skel, q_ref).markers[0]
    rm = np.flatnonzero(skel.marker_segment == root)
    searchable = rigid_groups(skel)
    others = sorted((s for s in free_segs if s != root), key=lambda s: -int(counts[s]))
    matches = cluster_match(ref[rm], points, np.ones(points.shape[0], dtype=bool), tol_mm=cfg.search_tol_mm,
                            max_results=cfg.cluster_candidates)
    best: BootResult | None = None
    for n_match, _, lab_r in matches:
        if n_match < 3:
            continue
        labels = np.full(m, -1, dtype=np.int64)
        labels[rm] = lab_r
        ok = lab_r >= 0
        rot, tr = kabsch(ref[rm[ok]], points[lab_r[ok]])
        q = move_root(skel, q_ref, rot, tr)
        fit: Any = None
        for _ in range(cfg.cluster_passes):
            lm = labels >= 0
            obs = np.full((m, 3), np.nan)
            obs[lm] = points[labels[lm]]
            fit = solver.fit(obs, q, iterations=cfg.refine_iterations * 3)
            q = np.asarray(fit.q, dtype=np.float64)
            x = np.asarray(fit.model_markers, dtype=np.float64)
            taken = np.zeros(points.shape[0], dtype=bool)
            taken[labels[labels >= 0]] = True
            for s in others:  # Free children (a pyCGM Thorax or Head): their own rigid cluster
                sm = np.flatnonzero(skel.marker_segment == s)
                if (labels[sm] >= 0).any():
                    continue
                cands = cluster_match(ref[sm], points, ~taken, tol_mm=cfg.child_cluster_tol_mm,
                                      max_results=cfg.cluster_candidates)
                if not cands:
                    continue
                top = cands[0][0]
                near = min((c for c in cands if c[0] == top), key=lambda c: _pred_distance(c[2], points, x[sm]))
                okc = near[2] >= 0
                labels[sm[okc]] = near[2][okc]
                taken[near[2][okc]] = True
            fit = _search_unlabeled(skel, fit, points, labels, searchable, cfg.search_tol_mm, solver,
                                    cfg.refine_iterations, cfg.wait_for_parents)
            q = np.asarray(fit.q, dtype=np.float64)
            x = np.asarray(fit.model_markers, dtype=np.float64)
            # markers close to where the fit puts them
            free_m = np.flatnonzero(labels < 0)
            if free_m.size:
                taken = np.zeros(points.shape[0], dtype=bool)
                taken[labels[labels >= 0]] = True
                a = assign(x[free_m], np.full(free_m.size, cfg.refine_radii_mm[-2] / 4.0), points, gate=16.0, ratio=0.0,
                           available=~taken)
                labels[free_m] = a.col
        res = _finish(skel, solver, points, q, labels, cfg, searchable, need, float("nan"))
        if res is not None and (best is None or (res.n_labeled, -float(res.fit.rms_mm)) > (best.n_labeled, -float(best.fit.rms_mm))):
            best = res
    return best


def _boot_icp(
    skel: Skeleton,
    solver: SolverLike,
    points: FloatArray,
    cfg: BootConfig,
    references: Sequence[FloatArray] = (),
) -> BootResult | None:
    m = skel.n_markers
    k = points.shape[0]
    need = max(cfg.min_markers, int(np.ceil(cfg.accept_fraction * m)))
    if k < need or m == 0:
        return None
    refs = [skel.zero_state(), *references]
    hz = [a for a in range(3) if a != cfg.up_axis]
    best: tuple[float, FloatArray, FloatArray, FloatArray, float, FloatArray] | None = None
    for q_ref in refs:
        q_home = q_ref.copy()
        r = free_root(skel)
        if r >= 0 and q_ref is not refs[0]:
            # a last pose: bring it back to the home position and heading of the root
            poses = forward(skel, q_ref)
            home = forward(skel, skel.zero_state())
            rot_back = home.seg2world_R[0, r] @ poses.seg2world_R[0, r].T
            rot_back = _yaw_part(rot_back, cfg.up_axis)
            t_back = home.seg2world_t[0, r] - rot_back @ poses.seg2world_t[0, r]
            q_home = move_root(skel, q_ref, rot_back, t_back)
        ref = forward(skel, q_home).markers[0]
        c0 = ref.mean(axis=0)
        radius = _body_radius(ref, c0, hz)
        if r < 0:
            cost, rot, trans = _icp(ref, points, np.eye(3), np.zeros(3), cfg)
            if best is None or cost < best[0]:
                best = (cost, rot, trans, q_home, radius, c0)
            continue
        for centre in body_centres(points, radius, cfg):
            for h in range(cfg.n_headings):
                rot0 = _rot_about(cfg.up_axis, 2.0 * np.pi * h / cfg.n_headings)
                trans0 = centre - rot0 @ c0
                cost, rot, trans = _icp(ref, points, rot0, trans0, cfg)
                if best is None or cost < best[0]:
                    best = (cost, rot, trans, q_home, radius, c0)
    if best is None or not np.isfinite(best[0]):
        return None
    cost, rot, trans, q_home, radius, c0 = best
    return _refine_body(skel, solver, points, cfg, q_home, rot, trans, c0, radius, need, cost)


def _body_radius(ref: FloatArray, c0: FloatArray, hz: list[int]) -> float:
    """Horizontal radius of a marker cloud about its centre, plus a margin (mm)."""
    return float(np.sqrt(np.max(np.sum((ref[:, hz] - c0[hz]) ** 2, axis=1)))) + 100.0


def _refine_body(
    skel: Skeleton, solver: SolverLike, points: FloatArray, cfg: BootConfig, q_home: FloatArray, rot: FloatArray,
    trans: FloatArray, c0: FloatArray, radius: float, need: int, cost: float,
) -> BootResult | None:
    """The refinement of an ICP hypothesis; on a crowded cloud, on the points about its body only."""
    m = skel.n_markers
    if points.shape[0] > cfg.crowd_factor * m:
        # more points than one body (a neighbour, ghosts): refine on the points around this body only,
        # so its limbs cannot take a neighbour's markers
        hz = [a for a in range(3) if a != cfg.up_axis]
        centre = rot @ c0 + trans
        near = np.sum((points[:, hz] - centre[hz]) ** 2, axis=1) <= (cfg.body_window * radius) ** 2
        idx = np.flatnonzero(near)
        if idx.size >= need:
            res = _refine_icp(skel, solver, points[idx], cfg, q_home, rot, trans, need, cost)
            if res is None:
                return None
            lab = np.where(res.labels >= 0, idx[np.maximum(res.labels, 0)], -1).astype(np.int64)
            return BootResult(labels=lab, fit=res.fit, cost=res.cost, n_labeled=res.n_labeled)
    return _refine_icp(skel, solver, points, cfg, q_home, rot, trans, need, cost)


def warm_boot(
    skel: Skeleton,
    solver: SolverLike,
    points: FloatArray,
    q_last: FloatArray,
    *,
    reach_mm: float,
    cfg: BootConfig | None = None,
    turns_deg: Sequence[float] = (0.0, 30.0, -30.0),
    max_centres: int = 2,
) -> BootResult | None:
    """Find a subject again about where it was last fitted, after frames it never saw.

    A daemon that fell behind (a boot costs a few hundred ms on a slow machine, and the frames
    that came meanwhile are dropped) or a burst of frames the cameras never delivered leaves the
    subject up to ``reach_mm`` from its last pose, its limbs elsewhere: tracking from the held
    pose with its tight gates labels the rear of the pelvis on where the front was. This is the
    boot's ICP with the last pose as the only reference, kept in place and heading (turned by
    ``turns_deg`` about the vertical), tried at the body centres within ``reach_mm`` of it
    (nearest first, at most ``max_centres``), then the boot's refinement and acceptance. No
    cluster search: a few ICPs instead of the full boot's ``n_centres`` × ``n_headings``."""
    cfg = cfg or BootConfig()
    m = skel.n_markers
    k = points.shape[0]
    need = max(cfg.min_markers, int(np.ceil(cfg.accept_fraction * m)))
    if k < need or m == 0:
        return None
    hz = [a for a in range(3) if a != cfg.up_axis]
    ref = forward(skel, q_last).markers[0]
    c0 = ref.mean(axis=0)
    radius = _body_radius(ref, c0, hz)
    near = np.sum((points[:, hz] - c0[hz]) ** 2, axis=1) <= (reach_mm + radius) ** 2
    if int(near.sum()) < need:
        return None
    centres = [c for c in body_centres(points[near], radius, cfg)
               if float(np.sum((c[hz] - c0[hz]) ** 2)) <= reach_mm * reach_mm]
    centres.sort(key=lambda c: float(np.sum((c[hz] - c0[hz]) ** 2)))
    best: tuple[float, FloatArray, FloatArray] | None = None
    for centre in centres[:max_centres]:
        for turn in turns_deg:
            rot0 = _rot_about(cfg.up_axis, float(np.radians(turn)))
            cost, rot, trans = _icp(ref, points, rot0, centre - rot0 @ c0, cfg)
            if best is None or cost < best[0]:
                best = (cost, rot, trans)
    if best is None or not np.isfinite(best[0]):
        return None
    cost, rot, trans = best
    res = _refine_body(skel, solver, points, cfg, q_last, rot, trans, c0, radius, need, cost)
    if res is None:
        return None
    for r in free_roots(skel):
        rm = skel.marker_segment == r
        if int(rm.sum()) >= 3 and int((res.labels[rm] >= 0).sum()) < 3:
            # a root placed by fewer than three markers (a pelvis with its front marker on the back
            # one's point) is vouched for by nothing rigid, and tracking never searches a root again
            return None
    return res


def _refine_icp(
    skel: Skeleton, solver: SolverLike, points: FloatArray, cfg: BootConfig, q_home: FloatArray, rot: FloatArray,
    trans: FloatArray, need: int, cost: float,
) -> BootResult | None:
    m = skel.n_markers
    q = move_root(skel, q_home, rot, trans)
    x = forward(skel, q).markers[0]
    labels = np.full(m, -1, dtype=np.int64)
    fit: Any = None
    searchable = rigid_groups(skel)
    for radius in cfg.refine_radii_mm:
        a = assign(x, np.full(m, radius / 4.0), points, gate=16.0, ratio=0.0)
        labels = a.col
        ok = labels >= 0
        if int(ok.sum()) < 3:
            return None
        if fit is not None:
            # limbs far from the reference pose (a T-pose against an arms-down model): search each
            # unlabeled segment about its joint centre, proximal first
            _search_unlabeled(skel, fit, points, labels, searchable, cfg.search_tol_mm, wait=cfg.wait_for_parents)
            ok = labels >= 0
        obs = np.full((m, 3), np.nan)
        obs[ok] = points[labels[ok]]
        fit = solver.fit(obs, q, iterations=cfg.refine_iterations)
        q = np.asarray(fit.q, dtype=np.float64)
        x = np.asarray(fit.model_markers, dtype=np.float64)
    return _finish(skel, solver, points, q, labels, cfg, searchable, need, cost)
