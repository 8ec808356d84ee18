"""Forward kinematics for a batch of joint states (pure numpy reference path).

``forward(skel, q)`` with q of shape (D,) or (B, D) gives every segment's world pose and every
marker's world position. The loop over segments runs in topological order; everything inside
is vectorised over the batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vststream.geometry.rotations import helical_to_matrix
from vststream.kinematics.tree import JointType, Skeleton

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True, kw_only=True)
class Poses:
    """Result of forward kinematics for B joint states.

    seg2world_R: (B, S, 3, 3); seg2world_t: (B, S, 3) mm.
    joint2world_R: (B, S, 3, 3) the joint frame *before* the joint motion (parent · Pre), whose
        axes the joint's rotation DOFs turn about; joint2world_t: (B, S, 3) the joint centre.
    markers: (B, M, 3) mm world.
    """

    seg2world_R: FloatArray
    seg2world_t: FloatArray
    joint2world_R: FloatArray
    joint2world_t: FloatArray
    markers: FloatArray


def joint_motion(skel: Skeleton, s: int, qs: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The joint motion of segment s for a batch of its own states qs (B, dof) -> R (B,3,3), t (B,3)."""
    jt = int(skel.joint_type[s])
    b = qs.shape[0]
    t = np.zeros((b, 3))
    if jt == JointType.DUMMY:
        r = np.broadcast_to(np.eye(3), (b, 3, 3)).copy()
    elif jt == JointType.HINGE:
        r = helical_to_matrix(skel.axes[s, 0][None, :] * qs[:, 0:1])
    elif jt == JointType.HARDYSPICER:
        r = helical_to_matrix(skel.axes[s, 0][None, :] * qs[:, 0:1]) @ helical_to_matrix(
            skel.axes[s, 1][None, :] * qs[:, 1:2]
        )
    elif jt == JointType.BALL:
        r = helical_to_matrix(qs[:, 0:3])
    elif jt == JointType.FREE:
        r = helical_to_matrix(qs[:, 0:3])
        t = qs[:, 3:6].copy()
    else:  # pragma: no cover - compile() only produces the five types
        raise ValueError(f"unknown joint type {jt}")
    return r, t


def seg2parent(skel: Skeleton, seg_R: FloatArray, seg_t: FloatArray) -> tuple[FloatArray, FloatArray]:
    """World segment poses (S, 3, 3), (S, 3) -> poses relative to the parent (roots: world)."""
    rel_R = seg_R.copy()
    rel_t = seg_t.copy()
    for s in range(skel.n_segments):
        p = int(skel.parent[s])
        if p >= 0:
            rel_R[s] = seg_R[p].T @ seg_R[s]
            rel_t[s] = seg_R[p].T @ (seg_t[s] - seg_t[p])
    return rel_R, rel_t


def forward(skel: Skeleton, q: npt.ArrayLike) -> Poses:
    """World poses of every segment and marker. q: (D,) or (B, D); the result has a batch axis."""
    qa = np.asarray(q, dtype=np.float64)
    if qa.ndim == 1:
        qa = qa[None, :]
    if qa.shape[1] != skel.n_dof:
        raise ValueError(f"joint state has {qa.shape[1]} entries, the skeleton {skel.n_dof}")
    b = qa.shape[0]
    n = skel.n_segments
    seg_r = np.empty((b, n, 3, 3))
    seg_t = np.empty((b, n, 3))
    jnt_r = np.empty((b, n, 3, 3))
    jnt_t = np.empty((b, n, 3))
    for s in range(n):
        p = int(skel.parent[s])
        if p < 0:
            pr = skel.pre_R[s][None]
            pt = skel.pre_t[s][None]
            jr = np.broadcast_to(pr, (b, 3, 3))
            jt_ = np.broadcast_to(pt, (b, 3))
        else:
            jr = seg_r[:, p] @ skel.pre_R[s]
            jt_ = seg_t[:, p] + np.einsum("bij,j->bi", seg_r[:, p], skel.pre_t[s])
        jnt_r[:, s] = jr
        jnt_t[:, s] = jt_
        d0 = int(skel.dof_start[s])
        mr, mt = joint_motion(skel, s, qa[:, d0 : d0 + int(skel.dof_count[s])])
        mr_w = jr @ mr
        mt_w = jt_ + np.einsum("bij,bj->bi", jr, mt)
        seg_r[:, s] = mr_w @ skel.post_R[s]
        seg_t[:, s] = mt_w + np.einsum("bij,j->bi", mr_w, skel.post_t[s])
    ms = skel.marker_segment
    markers = seg_t[:, ms] + np.einsum("bmij,mj->bmi", seg_r[:, ms], skel.marker_local)
    return Poses(seg2world_R=seg_r, seg2world_t=seg_t, joint2world_R=jnt_r, joint2world_t=jnt_t, markers=markers)
