"""Re-acquisition of a lost segment: search around its joint centre, pose-independently.

A segment whose markers have all been unlabeled for a while is posed by the prior and the chain,
so its predicted marker positions can be far off; its *joint centre* (from the parent's pose) is
much better known. Turning about that centre keeps each marker's distance to it, so a point can
only be marker m if ``| |p − c| − r_m | < tol`` (a spherical shell). Among the shell candidates,
the labeling kept is the one with the most markers whose pairwise distances match the model's
(rigid consistency), ties broken by the distance to the predicted positions; a tie between two
different labelings is ambiguous and nothing is taken. A single-marker segment is taken only
when exactly one candidate lies in its shell and on the predicted side of the joint.

Free-jointed (root) segments are not searched here: losing one means re-initialising the subject.
"""

from __future__ import annotations

import itertools

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

#: Bound on the labelings tried per segment (product of candidate counts).
MAX_COMBINATIONS = 2000
#: Bound on shell candidates kept per marker (nearest to the prediction first).
MAX_CANDIDATES = 6


def search_segment(
    centre: FloatArray,
    model: FloatArray,
    points: FloatArray,
    available: BoolArray,
    *,
    tol_mm: float,
    max_angle_rad: float = 1.6,
) -> IntArray | None:
    """Labels (K,) (point index or -1) for a segment's K model markers (K, 3) about ``centre``.

    model: the markers' predicted positions (their distances to ``centre`` are the radii).
    Returns None when nothing consistent (and unambiguous) is found.
    """
    k = model.shape[0]
    idx = np.flatnonzero(available)
    if k == 0 or idx.size == 0:
        return None
    pts = points[idx]
    rel_m = model - centre
    r_m = np.linalg.norm(rel_m, axis=1)
    rel_p = pts - centre
    r_p = np.linalg.norm(rel_p, axis=1)
    shell = np.abs(r_p[None, :] - r_m[:, None]) < tol_mm  # (K, N)
    cosang = (rel_m @ rel_p.T) / np.maximum(r_m[:, None] * r_p[None, :], 1e-9)
    shell &= (cosang > np.cos(max_angle_rad)) | (r_m[:, None] <= 1e-6)
    if not shell.any():
        return None
    cands: list[list[int]] = []
    for j in range(k):
        c = np.flatnonzero(shell[j])
        if c.size > MAX_CANDIDATES:
            d = np.linalg.norm(pts[c] - model[j], axis=1)
            c = c[np.argsort(d)[:MAX_CANDIDATES]]
        cands.append([int(x) for x in c] + [-1])
    if k == 1:
        real = cands[0][:-1]
        if len(real) != 1:
            return None
        return np.array([idx[real[0]]], dtype=np.int64)
    total = 1
    for cl in cands:
        total *= len(cl)
    if total > MAX_COMBINATIONS:
        return None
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
        found.append((len(sel), float(np.sum(np.linalg.norm(p - model[sel], axis=1))), combo))
    if not found:
        return None
    top = max(f[0] for f in found)
    best_set = [f for f in found if f[0] == top]
    if len({f[2] for f in best_set}) > 1:
        return None  # two different labelings explain the segment equally well: ambiguous
    best_lab = best_set[0][2]
    return np.array([idx[c] if c >= 0 else -1 for c in best_lab], dtype=np.int64)
