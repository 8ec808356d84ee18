"""Re-acquisition of a lost segment: search around its joint centre, pose-independently.

A segment whose markers have all been unlabeled for a while is posed by the prior and the chain,
so its predicted marker positions can be far off; its *joint centre* (from the parent's pose) is
much better known. Turning about that centre keeps each marker's distance to it, so a point can
only be marker m if ``| |p − c| − r_m | < tol`` (a spherical shell). Among the shell candidates,
the labeling kept is the one with the most markers whose pairwise distances match the model's
(rigid consistency), ties broken by the distance to the predicted positions; a tie between two
different labelings is ambiguous and nothing is taken, unless the two differ only in the order of
a swap pair's two points (``search_segment_ordered``: the points are taken, the fit decides the order). Distances cannot tell a labeling from its
mirror image (two wrist markers swapped): a labeling of three or more markers whose handedness about
the joint centre differs from the model's (``mirrored``) is refused. A single-marker segment is taken only
when exactly one candidate lies in its shell and on the predicted side of the joint.

Free-jointed (root) segments are not searched here: losing one means re-initialising the subject.
"""

from __future__ import annotations

import itertools

import numpy as np
import numpy.typing as npt

from vststream.kinematics.tree import JointType, Skeleton
from vststream.labeling.kernels import nb_search_segment_ordered

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

#: Bound on the labelings tried per segment (product of candidate counts).
MAX_COMBINATIONS = 2000
#: Of two rigidly consistent labelings, the best is taken only when its distance to the
#: prediction is below this fraction of the second's.
DISTINCT_RATIO = 0.6
#: Bound on shell candidates kept per marker (nearest to the prediction first).
MAX_CANDIDATES = 6
#: Widest angle (rad) about the joint centre between a marker's predicted direction and a candidate's.
SEARCH_MAX_ANGLE_RAD = 1.6


def search_segment(
    centre: FloatArray,
    model: FloatArray,
    points: FloatArray,
    available: BoolArray,
    *,
    tol_mm: float,
    max_angle_rad: float = SEARCH_MAX_ANGLE_RAD,
    single_max_mm: float = float("inf"),
    backend: str = "numba",
) -> IntArray | None:
    """Labels (K,) (point index or -1) for a segment's K model markers (K, 3) about ``centre``.

    model: the markers' predicted positions (their distances to ``centre`` are the radii).
    single_max_mm: a one-marker segment's only shell candidate must also lie this close to its
    prediction (a shell alone is a weak test). Returns None when nothing consistent (and
    unambiguous) is found. backend: "numba" runs the whole search in one compiled call
    (``kernels.nb_search_segment_ordered``: the same steps, order and tests), "numpy" in Python
    (the reference). It is ``search_segment_ordered`` with no swap pairs, so every tie is ambiguous.
    """
    return search_segment_ordered(centre, model, points, available, tol_mm=tol_mm, max_angle_rad=max_angle_rad,
                                  single_max_mm=single_max_mm, backend=backend)[0]


def search_segment_ordered(
    centre: FloatArray,
    model: FloatArray,
    points: FloatArray,
    available: BoolArray,
    *,
    tol_mm: float,
    max_angle_rad: float = SEARCH_MAX_ANGLE_RAD,
    single_max_mm: float = float("inf"),
    partner: IntArray | None = None,
    backend: str = "numba",
) -> tuple[IntArray | None, int]:
    """``search_segment`` that may break one tie: (labels or None, tie_at).

    partner (K,): each marker's swap partner in the segment (two markers a half turn about the
    joint centre exchanges, such as a wrist bar's two ends), −1 none. Such a pair's two orders
    keep every distance, so the search cannot tell them apart; but when the two nearest labelings
    with the most markers differ only in that order (and no third comes as close), their points are
    right. The nearer order is returned with tie_at = the pair's first marker (the caller has the
    fit decide the order, ``Labeler._audit_swaps``); otherwise tie_at is −1 and a tie is ambiguous
    (None), as in ``search_segment``.
    """
    k = model.shape[0]
    part = np.full(k, -1, dtype=np.int64) if partner is None else np.ascontiguousarray(partner, dtype=np.int64)
    if k == 0:
        return None, -1
    if backend == "numba":
        out, tie = nb_search_segment_ordered(
            np.ascontiguousarray(centre, dtype=np.float64), np.ascontiguousarray(model, dtype=np.float64),
            np.ascontiguousarray(points, dtype=np.float64), np.ascontiguousarray(available, dtype=np.bool_),
            float(tol_mm), float(np.cos(max_angle_rad)), float(single_max_mm), MAX_CANDIDATES, MAX_COMBINATIONS,
            DISTINCT_RATIO, CHIRAL_MIN, part)
        return (out if out.shape[0] else None), int(tie)
    idx = np.flatnonzero(available)
    if idx.size == 0:
        return None, -1
    pts = points[idx]
    rel_m = model - centre
    r_m = np.linalg.norm(rel_m, axis=1)
    rel_p = pts - centre
    r_p = np.linalg.norm(rel_p, axis=1)
    shell = np.abs(r_p[None, :] - r_m[:, None]) < tol_mm  # (K, N)
    cosang = (rel_m @ rel_p.T) / np.maximum(r_m[:, None] * r_p[None, :], 1e-9)
    shell &= (cosang > np.cos(max_angle_rad)) | (r_m[:, None] <= 1e-6)
    if not shell.any():
        return None, -1
    cands: list[list[int]] = []
    for j in range(k):
        c = np.flatnonzero(shell[j])
        if c.size > MAX_CANDIDATES:
            d = np.linalg.norm(pts[c] - model[j], axis=1)
            c = c[np.argsort(d, kind="stable")[:MAX_CANDIDATES]]
        cands.append([int(x) for x in c] + [-1])
    if k == 1:
        real = cands[0][:-1]
        if len(real) != 1 or float(np.linalg.norm(pts[real[0]] - model[0])) > single_max_mm:
            return None, -1
        return np.array([idx[real[0]]], dtype=np.int64), -1
    total = 1
    for cl in cands:
        total *= len(cl)
    if total > MAX_COMBINATIONS:
        return None, -1
    dm = np.linalg.norm(model[:, None, :] - model[None, :, :], axis=2)
    found: list[tuple[int, float, tuple[int, ...]]] = []
    for combo in itertools.product(*cands):
        sel = [j for j in range(k) if combo[j] >= 0]
        used = [combo[j] for j in sel]
        if len(used) < 2 or len(set(used)) != len(used):
            continue
        p = pts[used]
        dp = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
        if float(np.abs(dp - dm[np.ix_(sel, sel)]).max()) > tol_mm:
            continue
        if len(sel) >= 3 and mirrored(rel_m[sel], rel_p[used]):
            continue  # the right distances but a mirror image (two wrist markers swapped)
        found.append((len(sel), float(np.sum(np.linalg.norm(p - model[sel], axis=1))), combo))
    if not found:
        return None, -1
    top = max(f[0] for f in found)
    best_set = sorted((f for f in found if f[0] == top), key=lambda f: f[1])
    tie = -1
    if len(best_set) > 1 and best_set[0][1] > DISTINCT_RATIO * best_set[1][1]:
        # two labelings (a symmetric head turned round, two wrist markers swapped) fit the
        # segment's shape equally well and the prediction does not tell them apart: ambiguous,
        # unless they differ only in the order of a swap pair's points and no third is as near
        tie = _exchanged(best_set[0][2], best_set[1][2], part)
        if tie < 0 or (len(best_set) > 2 and best_set[0][1] > DISTINCT_RATIO * best_set[2][1]):
            return None, -1
    best_lab = best_set[0][2]
    return np.array([idx[c] if c >= 0 else -1 for c in best_lab], dtype=np.int64), tie


def _exchanged(a: tuple[int, ...], b: tuple[int, ...], partner: IntArray) -> int:
    """``kernels.nb_exchanged``: x where labelings a and b differ only by exchanging the points of
    the swap pair (x, partner[x]), both labeled; else −1."""
    diff = [j for j in range(len(a)) if a[j] != b[j]]
    if len(diff) != 2:
        return -1
    x, y = diff
    if int(partner[x]) != y or int(partner[y]) != x or a[x] < 0 or a[y] < 0 or a[x] != b[y] or a[y] != b[x]:
        return -1
    return x


#: A marker triple spans a volume (about the joint centre) when its determinant exceeds this
#: fraction of the product of its radii; flatter triples do not tell a turn from a mirror image.
CHIRAL_MIN = 0.05


def mirrored(rel_m: FloatArray, rel_p: FloatArray) -> bool:
    """Whether points (K, 3) relative to the joint centre are a mirror image of the model's (K, 3):
    pairwise distances and radii cannot tell, the handedness of the widest triple can."""
    best = 0.0
    sign = 0.0
    for a, b, c in itertools.combinations(range(rel_m.shape[0]), 3):
        det_m = float(np.linalg.det(rel_m[[a, b, c]]))
        scale = float(np.prod(np.linalg.norm(rel_m[[a, b, c]], axis=1)))
        if scale > 0 and abs(det_m) / scale > max(best, CHIRAL_MIN):
            best = abs(det_m) / scale
            sign = det_m * float(np.linalg.det(rel_p[[a, b, c]]))
    return sign < 0


def dummy_owner(skel: Skeleton) -> IntArray:
    """Each segment's owner: itself, or the segment it turns with, up through Dummy joints."""
    owner = np.arange(skel.n_segments, dtype=np.int64)
    for s in range(skel.n_segments):  # parents come before their children
        p = int(skel.parent[s])
        if p >= 0 and int(skel.joint_type[s]) == JointType.DUMMY:
            owner[s] = owner[p]
    return owner


def rigid_groups(skel: Skeleton) -> list[tuple[int, IntArray]]:
    """The searchable rigid marker groups: (segment, marker indices) for every segment with a
    Hinge, HardySpicer or Ball joint, its markers joined by those of descendants attached through
    Dummy joints only (they turn with it about the same joint centre, e.g. pyCGM's LANK on
    LeftTibialTorsioned). Groups without markers are left out."""
    n = skel.n_segments
    owner = dummy_owner(skel)
    out: list[tuple[int, IntArray]] = []
    for s in range(n):
        if int(skel.joint_type[s]) in (JointType.DUMMY, JointType.FREE):
            continue
        segs = np.flatnonzero(owner == s)
        mk = np.flatnonzero(np.isin(skel.marker_segment, segs)).astype(np.int64)
        if mk.size:
            out.append((s, mk))
    return out


#: Largest cloud the rigid-cluster match searches (its pair table is N²).
CLUSTER_MAX_POINTS = 400
#: Bound on the anchor triples tried by one rigid-cluster match.
CLUSTER_MAX_TRIPLES = 4000


def _anchor_triple(model: FloatArray) -> tuple[int, int, int]:
    k = model.shape[0]
    best = (0, 1, 2)
    best_area = -1.0
    for a, b, c in itertools.combinations(range(k), 3):
        area = float(np.linalg.norm(np.cross(model[b] - model[a], model[c] - model[a])))
        if area > best_area:
            best_area = area
            best = (a, b, c)
    return best


def cluster_match(
    model: FloatArray, points: FloatArray, available: BoolArray, *, tol_mm: float, max_results: int = 8
) -> list[tuple[int, float, IntArray]]:
    """Rigid-cluster matching of one segment's K ≥ 3 markers (positions in any common frame).

    Anchor triple = the model's widest triangle; every triple of available points whose three
    distances match it within ``tol_mm`` gives a rigid pose (Kabsch), under which the other
    markers take their nearest point within ``tol_mm``. Returns up to ``max_results`` distinct
    labelings as (markers matched, RMS mm, labels (K,) point index or -1), best first.
    """
    from vststream.labeling.assign import kabsch

    k = model.shape[0]
    idx = np.flatnonzero(available)
    if k < 3 or idx.size < 3 or idx.size > CLUSTER_MAX_POINTS:
        return []
    pts = points[idx]
    a, b, c = _anchor_triple(model)
    d_ab = float(np.linalg.norm(model[a] - model[b]))
    d_ac = float(np.linalg.norm(model[a] - model[c]))
    d_bc = float(np.linalg.norm(model[b] - model[c]))
    dist = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
    pa, pb = np.nonzero(np.abs(dist - d_ab) < tol_mm)
    out: list[tuple[int, float, IntArray]] = []
    seen: set[tuple[int, ...]] = set()
    tried = 0
    for i, j in zip(pa.tolist(), pb.tolist(), strict=True):
        if i == j:
            continue
        ks = np.flatnonzero((np.abs(dist[i] - d_ac) < tol_mm) & (np.abs(dist[j] - d_bc) < tol_mm))
        for kk in ks.tolist():
            if kk in (i, j):
                continue
            tried += 1
            if tried > CLUSTER_MAX_TRIPLES:
                break
            rot, tr = kabsch(model[[a, b, c]], pts[[i, j, kk]])
            x = model @ rot.T + tr
            d = np.linalg.norm(x[:, None, :] - pts[None, :, :], axis=2)
            near = d.argmin(axis=1)
            ok = d[np.arange(k), near] < tol_mm
            lab = np.where(ok, near, -1)
            lab[[a, b, c]] = [i, j, kk]
            used = lab[lab >= 0]
            if len(set(used.tolist())) != used.size:
                continue
            key = tuple(lab.tolist())
            if key in seen:
                continue
            seen.add(key)
            sel = lab >= 0
            rms = float(np.sqrt(np.mean(np.sum((x[sel] - pts[lab[sel]]) ** 2, axis=1))))
            out.append((int(sel.sum()), rms, np.where(sel, idx[np.maximum(lab, 0)], -1).astype(np.int64)))
        if tried > CLUSTER_MAX_TRIPLES:
            break
    out.sort(key=lambda r: (-r[0], r[1]))
    return out[:max_results]
