"""A foot found about the knee while its shank is hidden (pure, synchronous).

A PiG foot (HEE, TOE) hangs from the tibia (TIB) through a Dummy-joined segment (ANK). With TIB
and ANK hidden nothing poses the tibia: its Ball knee is held while the real one swings, and the
held foot drifts 150-340 mm from where its markers are, beyond every gate and search. Where the
foot can be is still bounded: the ankle's joint centre lies at the tibia's fixed length from the
knee's, and each foot marker at its fixed distance from the ankle's. Two free points at the foot
pair's distance that admit such an ankle are a candidate; of several, the one whose markers sit
nearest their neutral angles at the ankle, if clearly so (``find_foot``). Under a Hinge knee (the
demo's) the ankle is bounded further, to the hinge's circle about the knee: its
offset along the knee's axis is fixed (``HangingFoot.axial_mm``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vststream.geometry.rotations import helical_to_matrix, matrix_to_helical
from vststream.kinematics.forward import forward
from vststream.kinematics.tree import JointType, Skeleton
from vststream.labeling.reacquire import CLUSTER_MAX_POINTS

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class HangingFoot:
    """A two-marker segment under one Ball- or Hinge-jointed segment (the shank) and Dummy-joined ones."""

    foot: int  # the foot's segment
    markers: IntArray  # (2,) its markers
    shank: int  # the Ball-jointed segment whose joint is the knee
    anchor: int  # the shank's parent (the thigh)
    between: IntArray  # the markers of the shank and of the Dummy segments down to the foot
    shank_len: float  # knee centre to ankle centre (mm)
    ankle_to: FloatArray  # (2,) ankle centre to each foot marker (mm)
    pair_mm: float  # between the two foot markers (mm)
    ankle_deg: FloatArray  # (2,) at the ankle centre, each marker's angle from the shank's axis (neutral pose)
    between_list: tuple[int, ...] = ()  # ``between`` as ints (checked every frame)
    #: a Hinge knee: the ankle centre turns about the knee's axis, so its offset along that axis
    #: (mm, from the knee) is fixed; None for a Ball knee
    axial_mm: float | None = None


def hanging_feet(skel: Skeleton) -> list[HangingFoot]:
    """Every segment with exactly two markers whose parent chain, through Dummy joints, reaches one
    Ball- or Hinge-jointed segment with markers of its own under a parent with markers (PiG's feet
    under a Ball knee, the demo's under a Hinge)."""
    ref = forward(skel, skel.zero_state())
    seg_R, seg_t = ref.seg2world_R[0], ref.seg2world_t[0]
    mk = ref.markers[0]
    seg = skel.marker_segment
    out = []
    for f in range(skel.n_segments):
        fm = np.flatnonzero(seg == f).astype(np.int64)
        if fm.size != 2 or int(skel.joint_type[f]) not in (JointType.BALL, JointType.HARDYSPICER):
            continue
        chain = []
        s = int(skel.parent[f])
        while s >= 0 and int(skel.joint_type[s]) == JointType.DUMMY:
            chain.append(s)
            s = int(skel.parent[s])
        if s < 0 or int(skel.joint_type[s]) not in (JointType.BALL, JointType.HINGE) or int(skel.parent[s]) < 0:
            continue
        shank, anchor = s, int(skel.parent[s])
        between = np.flatnonzero(np.isin(seg, [shank, *chain])).astype(np.int64)
        if between.size == 0 or not (seg == anchor).any():
            continue
        knee = joint_centre(skel, shank, seg_R, seg_t)
        ankle = joint_centre(skel, f, seg_R, seg_t)
        axial = None
        if int(skel.joint_type[shank]) == JointType.HINGE:
            axial = float((ankle - knee) @ hinge_axis(skel, shank, seg_R[anchor]))
        out.append(HangingFoot(
            foot=f, markers=fm, shank=shank, anchor=anchor, between=between,
            shank_len=float(np.linalg.norm(ankle - knee)),
            ankle_to=np.linalg.norm(mk[fm] - ankle, axis=1),
            pair_mm=float(np.linalg.norm(mk[fm[0]] - mk[fm[1]])),
            ankle_deg=np.array([_angle_deg(knee - ankle, mk[m] - ankle) for m in fm]),
            between_list=tuple(int(m) for m in between),
            axial_mm=axial,
        ))
    return out


def hinge_axis(skel: Skeleton, seg: int, parent_R: FloatArray) -> FloatArray:
    """World direction of the Hinge axis of ``seg`` (a knee's, an elbow's) whose parent has
    orientation ``parent_R`` (the same for every angle of the hinge)."""
    w = parent_R @ skel.pre_R[seg] @ skel.axes[seg, 0]
    out: FloatArray = w / max(float(np.linalg.norm(w)), 1e-12)
    return out


def turn_about(axis: FloatArray, a: FloatArray, b: FloatArray) -> float:
    """The signed angle (rad) that turns ``a`` onto ``b`` about the unit ``axis``, both seen along
    it (their parts across the axis); 0 when either lies on the axis."""
    a_p = a - float(a @ axis) * axis
    b_p = b - float(b @ axis) * axis
    if min(float(np.linalg.norm(a_p)), float(np.linalg.norm(b_p))) < 1e-6:
        return 0.0
    return float(np.arctan2(float(axis @ np.cross(a_p, b_p)), float(a_p @ b_p)))


def joint_centre(skel: Skeleton, s: int, seg_R: FloatArray, seg_t: FloatArray) -> FloatArray:
    """World position of segment ``s``'s joint centre (its joint frame's origin in its parent's
    frame, ``pre_t``) for the segment poses (S, 3, 3), (S, 3): a shank's is the knee, a foot's the
    ankle."""
    p = int(skel.parent[s])
    out: FloatArray = seg_t[p] + seg_R[p] @ skel.pre_t[s]
    return out


def ankle_centres(knee: FloatArray, length: float, p: FloatArray, q: FloatArray, dp: float, dq: float,
                  tol_mm: float) -> list[FloatArray]:
    """Points A with |A - knee| = length, |A - p| = dp, |A - q| = dq (two, one, or none), allowing
    ``tol_mm`` on the knee distance: where the circle of the last two meets the first sphere, or
    the circle's point nearest to meeting it."""
    u = q - p
    dist = float(np.linalg.norm(u))
    if dist < 1e-6:
        return []
    u = u / dist
    a = (dp * dp - dq * dq + dist * dist) / (2.0 * dist)
    r2 = dp * dp - a * a
    if r2 < 0.0:
        if r2 < -(tol_mm * tol_mm):
            return []
        r2 = 0.0
    r = float(np.sqrt(r2))
    c = p + a * u
    w = c - knee
    w_perp = w - float(w @ u) * u
    m = float(np.linalg.norm(w_perp))
    if m < 1e-9 or r < 1e-9:
        return [c] if abs(float(np.linalg.norm(w)) - length) <= tol_mm else []
    e1 = w_perp / m
    e2 = np.cross(u, e1)
    # |X - knee|^2 = |w|^2 + r^2 + 2 r m cos(theta), theta measured from e1
    base = float(w @ w) + r * r
    cos_t = (length * length - base) / (2.0 * r * m)
    if cos_t > 1.0 or cos_t < -1.0:
        edge = 1.0 if cos_t > 1.0 else -1.0
        x = c + r * edge * e1
        if abs(float(np.linalg.norm(x - knee)) - length) > tol_mm:
            return []
        return [x]
    sin_t = float(np.sqrt(max(0.0, 1.0 - cos_t * cos_t)))
    return [c + r * (cos_t * e1 + sin_t * e2), c + r * (cos_t * e1 - sin_t * e2)]


def _angle_deg(u: FloatArray, v: FloatArray) -> float:
    c = float(u @ v) / max(float(np.linalg.norm(u) * np.linalg.norm(v)), 1e-12)
    return float(np.degrees(np.arccos(min(1.0, max(-1.0, c)))))


def find_foot(hf: HangingFoot, knee: FloatArray, near: FloatArray, points: FloatArray, available: BoolArray, *,
              pair_tol_mm: float, reach_tol_mm: float, margin_deg: float = 10.0,
              axis: FloatArray | None = None) -> tuple[IntArray, FloatArray, bool] | None:
    """The labeling (points for the foot's two markers) that a foot hanging from ``knee`` admits
    among the available points, and of the ankle centres it implies the one nearest ``near``.
    Under a Hinge knee (``hf.axial_mm``) with its world ``axis`` given, an ankle centre must also
    lie at its offset along the axis, within ``reach_tol_mm``.
    Distances alone admit the same two points heel for toe as well: of several candidates the one
    whose markers sit at the ankle nearest their neutral angles from the shank's axis is taken, if
    it is nearer by ``margin_deg`` (RMS over the two) than every other; else None. When the one
    within the margin is the same two points in the other order (the demo's heel and toe sit at
    127° and 112° from the shank, so the angles seldom tell), the points are taken with their order
    in doubt, for the pair's swap audit to settle by fit. Returns (points, ankle centre, whether
    the order is in doubt)."""
    idx = np.flatnonzero(available)
    # a point farther from the knee than the shank and a marker's ankle distance together is out
    reach = np.linalg.norm(points[idx] - knee, axis=1)
    keep = reach <= hf.shank_len + float(hf.ankle_to.max()) + reach_tol_mm
    idx, reach = idx[keep], reach[keep]
    if idx.size < 2 or idx.size > CLUSTER_MAX_POINTS:  # a cloud of thousands: not searched
        return None
    pts = points[idx]
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
    ii, jj = np.nonzero(np.abs(d - hf.pair_mm) < pair_tol_mm)
    found: list[tuple[float, int, int, FloatArray]] = []
    for i, j in zip(ii.tolist(), jj.tolist(), strict=True):
        if i == j:
            continue
        if reach[i] > hf.shank_len + hf.ankle_to[0] + reach_tol_mm or reach[j] > hf.shank_len + hf.ankle_to[1] + reach_tol_mm:
            continue
        cands = ankle_centres(knee, hf.shank_len, pts[i], pts[j], float(hf.ankle_to[0]), float(hf.ankle_to[1]),
                              reach_tol_mm)
        if axis is not None and hf.axial_mm is not None:
            cands = [x for x in cands if abs(float((x - knee) @ axis) - hf.axial_mm) <= reach_tol_mm]
        if cands:
            best = min(cands, key=lambda x: float(np.linalg.norm(x - near)))
            up = knee - best  # both centres give the same angles (mirror images about K, p, q)
            dev = np.array([_angle_deg(up, pts[i] - best), _angle_deg(up, pts[j] - best)]) - hf.ankle_deg
            found.append((float(np.sqrt(np.mean(dev * dev))), int(idx[i]), int(idx[j]), best))
    if not found:
        return None
    found.sort(key=lambda x: x[0])
    tie = False
    if len(found) > 1 and found[1][0] - found[0][0] < margin_deg:
        if {found[1][1], found[1][2]} != {found[0][1], found[0][2]}:
            return None  # two sets of points: ambiguous
        if len(found) > 2 and found[2][0] - found[0][0] < margin_deg:
            return None
        tie = True
    _, a, b, ankle = found[0]
    return np.array([a, b], dtype=np.int64), ankle, tie


def other_foot_fits(hf: HangingFoot, knee: FloatArray, pair: FloatArray, tol_mm: float) -> bool:
    """Whether the two points ``pair`` (2, 3) could be foot ``hf``'s, hanging from ``knee``."""
    if abs(float(np.linalg.norm(pair[0] - pair[1])) - hf.pair_mm) >= tol_mm:
        return False
    return bool(ankle_centres(knee, hf.shank_len, pair[0], pair[1], float(hf.ankle_to[0]), float(hf.ankle_to[1]),
                              tol_mm))


def swing_shank(skel: Skeleton, q_ref: FloatArray, hf: HangingFoot, ankle_now: FloatArray, ankle_new: FloatArray,
                knee: FloatArray, anchor_R: FloatArray) -> FloatArray:
    """``q_ref`` with the shank's Ball joint turned by the least rotation about the knee that takes
    its ankle centre from ``ankle_now`` to ``ankle_new``; a Hinge by the angle about its axis
    between the two (seen along the axis)."""
    a = ankle_now - knee
    b = ankle_new - knee
    if hf.axial_mm is not None:
        q = q_ref.copy()
        q[int(skel.dof_start[hf.shank])] += turn_about(hinge_axis(skel, hf.shank, anchor_R), a, b)
        q[skel.dof_locked] = skel.dof_lock_value[skel.dof_locked]
        return q
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    q = q_ref.copy()
    if na < 1e-6 or nb < 1e-6:
        return q
    a, b = a / na, b / nb
    axis = np.cross(a, b)
    s = float(np.linalg.norm(axis))
    c = float(a @ b)
    if s < 1e-9:
        return q
    turn = helical_to_matrix(axis / s * float(np.arctan2(s, c)))
    d0 = int(skel.dof_start[hf.shank])
    jr = anchor_R @ skel.pre_R[hf.shank]
    q[d0 : d0 + 3] = matrix_to_helical(jr.T @ turn @ jr @ helical_to_matrix(q_ref[d0 : d0 + 3]))
    q[skel.dof_locked] = skel.dof_lock_value[skel.dof_locked]
    return q


@dataclass(frozen=True, slots=True)
class HingeRing:
    """A segment with two or more markers on a Hinge joint under a parent with markers (the demo's
    tibia and forearm). Its joint turns it about one axis fixed in the parent, so each of its
    markers runs on a circle about the joint centre: a fixed offset along the axis and a fixed
    distance from it, whatever the angle."""

    seg: int
    parent: int
    markers: IntArray  # (k,) the segment's markers
    axial_mm: FloatArray  # (k,) each marker's offset along the axis from the joint centre
    radius_mm: FloatArray  # (k,) its distance from the axis


def hinge_rings(skel: Skeleton, min_radius_mm: float) -> list[HingeRing]:
    """Every Hinge-jointed segment with two or more markers under a parent with markers; of its
    markers, those at least ``min_radius_mm`` from the axis (nearer, the angle is ill-told)."""
    ref = forward(skel, skel.zero_state())
    seg_R, seg_t = ref.seg2world_R[0], ref.seg2world_t[0]
    mk = ref.markers[0]
    out = []
    for s in range(skel.n_segments):
        p = int(skel.parent[s])
        sm = np.flatnonzero(skel.marker_segment == s).astype(np.int64)
        if (int(skel.joint_type[s]) != JointType.HINGE or p < 0 or sm.size < 2
                or not (skel.marker_segment == p).any() or bool(skel.dof_locked[int(skel.dof_start[s])])):
            continue
        c = joint_centre(skel, s, seg_R, seg_t)
        w = hinge_axis(skel, s, seg_R[p])
        d = mk[sm] - c
        ax = d @ w
        rad = np.linalg.norm(d - ax[:, None] * w[None, :], axis=1)
        keep = rad >= min_radius_mm
        if keep.any():
            out.append(HingeRing(seg=s, parent=p, markers=sm[keep], axial_mm=ax[keep], radius_mm=rad[keep]))
    return out


def find_on_ring(ring: HingeRing, centre: FloatArray, axis: FloatArray, pred: FloatArray, points: FloatArray,
                 available: BoolArray, *, tol_mm: float, max_turn_rad: float) -> tuple[int, int, float] | None:
    """The one available point on one of ``ring``'s circles (within ``tol_mm`` of its offset along
    ``axis`` and of its distance from it), turned at most ``max_turn_rad`` about the axis from where
    that marker is predicted (``pred``, (k, 3)): (marker index in ``ring.markers``, point, angle
    from the prediction to the point). None when no point, or more than one (marker, point) pair,
    qualifies: a single point on a circle is taken only when nothing else could be."""
    idx = np.flatnonzero(available)
    if idx.size == 0 or idx.size > CLUSTER_MAX_POINTS:
        return None
    d = points[idx] - centre
    ax = d @ axis
    radial = d - ax[:, None] * axis[None, :]
    rad = np.sqrt(np.einsum("ij,ij->i", radial, radial))
    on = (np.abs(ax[None, :] - ring.axial_mm[:, None]) <= tol_mm) & (np.abs(rad[None, :] - ring.radius_mm[:, None]) <= tol_mm)
    ks, js = np.nonzero(on)
    hit: tuple[int, int, float] | None = None
    for k, j in zip(ks.tolist(), js.tolist(), strict=True):
        ang = turn_about(axis, pred[k] - centre, radial[j])
        if abs(ang) > max_turn_rad:
            continue
        if hit is not None:
            return None  # two candidates: ambiguous
        hit = (k, int(idx[j]), ang)
    return hit
