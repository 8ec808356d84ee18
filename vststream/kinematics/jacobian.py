"""Analytic marker Jacobians in the solver's tangent space (numpy reference + numba kernels).

The solver does not differentiate with respect to the raw joint state for Ball and Free
rotations: it perturbs them multiplicatively, ``exp(δ) · exp(q_rot)`` (δ in the joint frame
*before* the joint motion, i.e. a left exp-map update), so there is no helical singularity or wrap
inside the solver. Every other entry (hinge and HardySpicer angles, Free translations) is updated
additively. A Ball/Free joint whose rotation entries are only partly locked (``T`` with some
numbers) falls back to the additive helical derivative for that joint, so the locked entries stay
exact.

Per DOF the derivative of a marker ``x`` on a segment in the DOF's subtree is

- rotation DOF, world axis ω, pivot c: ``∂x = ω × (x − c)``;
- translation DOF (Free joints): ``∂x = ω``.

with (``jr``, ``jt``) the joint frame before the motion (``Poses.joint2world_*``):

- Hinge: ω = jr·a, c = jt;
- HardySpicer: ω0 = jr·a0, ω1 = jr·exp(a0 q0)·a1, c = jt;
- Ball (exp-map): ω_k = jr·e_k, c = jt; additive: ω_k = jr·J_l(q)·e_k;
- Free rotation: as Ball but c = jt + jr·t (the moved joint origin); Free translation ω_k = jr·e_k.

``J_l`` is the left Jacobian of SO(3): ``d/dε exp(q + ε v) = [J_l(q) v]× exp(q)``. The prior
(MEAN/COVARIANCE, in raw state coordinates) needs ``∂q/∂δ``: ``J_l(q)⁻¹`` for exp-map blocks,
identity elsewhere (``state_jacobian``).

The numba kernels (``nb_*``) take the skeleton's index arrays plus a ``TangentLayout`` and are
the building blocks of ``vststream.solving.kernels``; they compute the same numbers as the
numpy functions here (tests compare them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vststream.geometry.rotations import helical_to_matrix, helical_to_quat, quat_to_helical, skew
from vststream.jit import njit
from vststream.kinematics.forward import Poses, forward
from vststream.kinematics.tree import JointType, Skeleton

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

# DOF kinds
KIND_HINGE = 0
KIND_HS0 = 1
KIND_HS1 = 2
KIND_ROT_EXP = 3  # Ball / Free rotation, left exp-map perturbation, component dof_comp
KIND_ROT_ADD = 4  # Ball / Free rotation, additive helical derivative (partly locked joints)
KIND_TRANS = 5  # Free translation, component dof_comp

# rotation modes per segment
ROT_NONE = 0
ROT_EXP = 1
ROT_ADD = 2

_SMALL = 1e-6


@dataclass(frozen=True, slots=True, kw_only=True)
class TangentLayout:
    """How each joint-state entry is perturbed, precomputed once per skeleton.

    dof_segment: (D,) owning segment; dof_kind: (D,) KIND_* code; dof_comp: (D,) component 0..2.
    rot_mode: (S,) ROT_NONE / ROT_EXP / ROT_ADD for Ball and Free joints.
    chain: (S, D) int64, padded with -1: the DOFs that move segment s (its own and its
        ancestors'), root first; chain_len: (S,).
    marker_in_subtree: (S, M) bool: marker m rides on segment s or one of its descendants.
    elim_order: (D,) int64, the DOFs with every segment after all of its descendants (a post-order
        of the tree, each subtree contiguous). Two DOFs couple in the normal equations only when
        one's segment is an ancestor of the other's, so in this order the Cholesky factor keeps
        the matrix's zeros (root first, the factor would fill in completely).
    """

    dof_segment: IntArray
    dof_kind: IntArray
    dof_comp: IntArray
    rot_mode: IntArray
    chain: IntArray
    chain_len: IntArray
    marker_in_subtree: BoolArray
    elim_order: IntArray


def _post_order(parent: IntArray) -> list[int]:
    """Segments with each one after all of its descendants; siblings in index order."""
    n = parent.shape[0]
    children: list[list[int]] = [[] for _ in range(n)]
    roots: list[int] = []
    for s in range(n):
        p = int(parent[s])
        (children[p] if p >= 0 else roots).append(s)
    out: list[int] = []
    for r in roots:
        stack = [(r, 0)]
        while stack:
            s, k = stack.pop()
            if k < len(children[s]):
                stack.append((s, k + 1))
                stack.append((children[s][k], 0))
            else:
                out.append(s)
    return out


def tangent_layout(skel: Skeleton) -> TangentLayout:
    n, d = skel.n_segments, skel.n_dof
    dof_segment = np.zeros(d, dtype=np.int64)
    dof_kind = np.zeros(d, dtype=np.int64)
    dof_comp = np.zeros(d, dtype=np.int64)
    rot_mode = np.zeros(n, dtype=np.int64)
    for s in range(n):
        d0, c = int(skel.dof_start[s]), int(skel.dof_count[s])
        jt = int(skel.joint_type[s])
        dof_segment[d0 : d0 + c] = s
        if jt == JointType.HINGE:
            dof_kind[d0] = KIND_HINGE
        elif jt == JointType.HARDYSPICER:
            dof_kind[d0], dof_kind[d0 + 1] = KIND_HS0, KIND_HS1
            dof_comp[d0 + 1] = 1
        elif jt in (JointType.BALL, JointType.FREE):
            exp_ok = not bool(skel.dof_locked[d0 : d0 + 3].any())
            rot_mode[s] = ROT_EXP if exp_ok else ROT_ADD
            for k in range(3):
                dof_kind[d0 + k] = KIND_ROT_EXP if exp_ok else KIND_ROT_ADD
                dof_comp[d0 + k] = k
            if jt == JointType.FREE:
                for k in range(3):
                    dof_kind[d0 + 3 + k] = KIND_TRANS
                    dof_comp[d0 + 3 + k] = k
    chain = np.full((n, max(d, 1)), -1, dtype=np.int64)
    chain_len = np.zeros(n, dtype=np.int64)
    for s in range(n):
        segs = []
        a = s
        while a >= 0:
            segs.append(a)
            a = int(skel.parent[a])
        dofs = [i for a in reversed(segs) for i in range(int(skel.dof_start[a]), int(skel.dof_start[a] + skel.dof_count[a]))]
        chain[s, : len(dofs)] = dofs
        chain_len[s] = len(dofs)
    sub = skel.subtree_mask()
    marker_in_subtree = sub[:, skel.marker_segment] if skel.n_markers else np.zeros((n, 0), dtype=bool)
    return TangentLayout(
        dof_segment=dof_segment,
        dof_kind=dof_kind,
        dof_comp=dof_comp,
        rot_mode=rot_mode,
        chain=chain,
        chain_len=chain_len,
        marker_in_subtree=np.ascontiguousarray(marker_in_subtree),
        elim_order=np.array(
            [i for s in _post_order(skel.parent) for i in range(int(skel.dof_start[s]), int(skel.dof_start[s] + skel.dof_count[s]))],
            dtype=np.int64,
        ),
    )


# ---------------------------------------------------------------------------------------------
# numpy reference


def left_jacobian(v: FloatArray) -> FloatArray:
    """J_l(v) for one helical 3-vector: (3,) -> (3, 3)."""
    th2 = float(v @ v)
    th = np.sqrt(th2)
    k = skew(v)
    if th < _SMALL:
        a, b = 0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0
    else:
        a, b = (1.0 - np.cos(th)) / th2, (th - np.sin(th)) / (th2 * th)
    out: FloatArray = np.eye(3) + a * k + b * (k @ k)
    return out


def left_jacobian_inv(v: FloatArray) -> FloatArray:
    """J_l(v)⁻¹ for one helical 3-vector (finite up to |v| < 2π): (3,) -> (3, 3)."""
    th2 = float(v @ v)
    th = np.sqrt(th2)
    k = skew(v)
    if th < _SMALL:
        c = 1.0 / 12.0 + th2 / 720.0
    else:
        c = 1.0 / th2 - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th))
    out: FloatArray = np.eye(3) - 0.5 * k + c * (k @ k)
    return out


def dof_axes(skel: Skeleton, layout: TangentLayout, q: FloatArray, poses: Poses) -> tuple[FloatArray, FloatArray]:
    """World axis (D, 3) and pivot (D, 3) of every DOF at state q (translation DOFs: pivot unused)."""
    d = skel.n_dof
    axis = np.zeros((d, 3))
    pivot = np.zeros((d, 3))
    for s in range(skel.n_segments):
        d0 = int(skel.dof_start[s])
        jr = poses.joint2world_R[0, s]
        jt_ = poses.joint2world_t[0, s]
        jtype = int(skel.joint_type[s])
        if jtype == JointType.HINGE:
            axis[d0] = jr @ skel.axes[s, 0]
            pivot[d0] = jt_
        elif jtype == JointType.HARDYSPICER:
            axis[d0] = jr @ skel.axes[s, 0]
            axis[d0 + 1] = jr @ helical_to_matrix(skel.axes[s, 0] * q[d0]) @ skel.axes[s, 1]
            pivot[d0 : d0 + 2] = jt_
        elif jtype in (JointType.BALL, JointType.FREE):
            rot = jr if layout.rot_mode[s] == ROT_EXP else jr @ left_jacobian(q[d0 : d0 + 3])
            c = jt_ if jtype == JointType.BALL else jt_ + jr @ q[d0 + 3 : d0 + 6]
            for k in range(3):
                axis[d0 + k] = rot[:, k]
                pivot[d0 + k] = c
            if jtype == JointType.FREE:
                for k in range(3):
                    axis[d0 + 3 + k] = jr[:, k]
                    pivot[d0 + 3 + k] = c
    return axis, pivot


def marker_jacobian(skel: Skeleton, q: npt.ArrayLike, layout: TangentLayout | None = None) -> FloatArray:
    """d(marker world position)/d(tangent step): (M, 3, D) at state q (D,), numpy reference."""
    qa = np.asarray(q, dtype=np.float64).reshape(skel.n_dof)
    lay = layout if layout is not None else tangent_layout(skel)
    poses = forward(skel, qa)
    axis, pivot = dof_axes(skel, lay, qa, poses)
    x = poses.markers[0]
    jac = np.zeros((skel.n_markers, 3, skel.n_dof))
    for i in range(skel.n_dof):
        mask = lay.marker_in_subtree[int(lay.dof_segment[i])]
        if lay.dof_kind[i] == KIND_TRANS:
            jac[mask, :, i] = axis[i]
        else:
            jac[mask, :, i] = np.cross(axis[i], x[mask] - pivot[i])
    return jac


def _quat_mul(a: FloatArray, b: FloatArray) -> FloatArray:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def nearest_helical(v: npt.ArrayLike, ref: npt.ArrayLike) -> FloatArray:
    """The rotation vector of the same rotation as ``v`` nearest to ``ref``: v + 2πk v/|v|, k in
    {-1, 0, 1}. Exp-map coordinates wrap at |v| = π; a step taken near there would otherwise jump
    by almost 2π, and anything measured in q (the solver's hold towards the warm start, the joint
    prior) would see a half-turn where the rotation barely moved."""
    va = np.asarray(v, dtype=np.float64)
    ra = np.asarray(ref, dtype=np.float64)
    th = float(np.sqrt(va @ va))
    best = va
    if th > 1e-12:
        d_best = float(np.sum((va - ra) ** 2))
        for k in (-1.0, 1.0):
            c = va * (1.0 + 2.0 * np.pi * k / th)
            dc = float(np.sum((c - ra) ** 2))
            if dc < d_best:
                best, d_best = c, dc
    return np.array(best, dtype=np.float64)


def retract(skel: Skeleton, q: npt.ArrayLike, delta: npt.ArrayLike, layout: TangentLayout | None = None) -> FloatArray:
    """Apply a tangent step: exp-map blocks q_rot <- log(exp(δ) exp(q_rot)), everything else q + δ.

    The log is taken on the branch continuous with q (``nearest_helical``): a small step gives a
    small change of q, also across |q_rot| = π, so |q_rot| may exceed π by up to the step
    (``canonical_state`` brings it back)."""
    qa = np.array(q, dtype=np.float64).reshape(skel.n_dof)
    da = np.asarray(delta, dtype=np.float64).reshape(skel.n_dof)
    lay = layout if layout is not None else tangent_layout(skel)
    out = qa + da
    for s in range(skel.n_segments):
        if lay.rot_mode[s] == ROT_EXP:
            d0 = int(skel.dof_start[s])
            qq = _quat_mul(helical_to_quat(da[d0 : d0 + 3]), helical_to_quat(qa[d0 : d0 + 3]))
            out[d0 : d0 + 3] = nearest_helical(quat_to_helical(qq), qa[d0 : d0 + 3])
    return out


def canonical_state(skel: Skeleton, q: npt.ArrayLike, layout: TangentLayout | None = None) -> FloatArray:
    """q with every exp-map block of norm above π replaced by the same rotation's vector of norm
    at most π (the others unchanged, bit for bit)."""
    out = np.array(q, dtype=np.float64).reshape(skel.n_dof)
    lay = layout if layout is not None else tangent_layout(skel)
    for s in range(skel.n_segments):
        if lay.rot_mode[s] == ROT_EXP:
            d0 = int(skel.dof_start[s])
            v = out[d0 : d0 + 3]
            if float(np.sqrt(v @ v)) > np.pi:
                out[d0 : d0 + 3] = quat_to_helical(helical_to_quat(v))
    return out


def state_jacobian(skel: Skeleton, q: npt.ArrayLike, layout: TangentLayout | None = None) -> FloatArray:
    """∂q/∂δ at δ = 0: (D, D), block diagonal (J_l(q_rot)⁻¹ for exp-map blocks, identity elsewhere)."""
    qa = np.asarray(q, dtype=np.float64).reshape(skel.n_dof)
    lay = layout if layout is not None else tangent_layout(skel)
    p = np.eye(skel.n_dof)
    for s in range(skel.n_segments):
        if lay.rot_mode[s] == ROT_EXP:
            d0 = int(skel.dof_start[s])
            p[d0 : d0 + 3, d0 : d0 + 3] = left_jacobian_inv(qa[d0 : d0 + 3])
    return p


# ---------------------------------------------------------------------------------------------
# numba kernels (same numbers as above)


@njit
def nb_rodrigues(vx: float, vy: float, vz: float, out: FloatArray) -> None:
    """out (3, 3) = exp([v]×)."""
    th2 = vx * vx + vy * vy + vz * vz
    th = np.sqrt(th2)
    if th < _SMALL:
        s = 1.0 - th2 / 6.0
        c = 0.5 - th2 / 24.0
    else:
        s = np.sin(th) / th
        c = (1.0 - np.cos(th)) / th2
    # I + s K + c K²,  K² = v vᵀ − th² I
    out[0, 0] = 1.0 + c * (vx * vx - th2)
    out[1, 1] = 1.0 + c * (vy * vy - th2)
    out[2, 2] = 1.0 + c * (vz * vz - th2)
    out[0, 1] = -s * vz + c * vx * vy
    out[1, 0] = s * vz + c * vx * vy
    out[0, 2] = s * vy + c * vx * vz
    out[2, 0] = -s * vy + c * vx * vz
    out[1, 2] = -s * vx + c * vy * vz
    out[2, 1] = s * vx + c * vy * vz


@njit
def nb_left_jacobian(vx: float, vy: float, vz: float, inverse: bool, out: FloatArray) -> None:
    """out (3, 3) = J_l(v) (or its inverse)."""
    th2 = vx * vx + vy * vy + vz * vz
    th = np.sqrt(th2)
    if inverse:
        a = -0.5
        if th < _SMALL:
            b = 1.0 / 12.0 + th2 / 720.0
        else:
            b = 1.0 / th2 - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th))
    else:
        if th < _SMALL:
            a = 0.5 - th2 / 24.0
            b = 1.0 / 6.0 - th2 / 120.0
        else:
            a = (1.0 - np.cos(th)) / th2
            b = (th - np.sin(th)) / (th2 * th)
    out[0, 0] = 1.0 + b * (vx * vx - th2)
    out[1, 1] = 1.0 + b * (vy * vy - th2)
    out[2, 2] = 1.0 + b * (vz * vz - th2)
    out[0, 1] = -a * vz + b * vx * vy
    out[1, 0] = a * vz + b * vx * vy
    out[0, 2] = a * vy + b * vx * vz
    out[2, 0] = -a * vy + b * vx * vz
    out[1, 2] = -a * vx + b * vy * vz
    out[2, 1] = a * vx + b * vy * vz


@njit
def nb_forward(
    parent: IntArray,
    joint_type: IntArray,
    dof_start: IntArray,
    pre_R: FloatArray,
    pre_t: FloatArray,
    post_R: FloatArray,
    post_t: FloatArray,
    axes: FloatArray,
    marker_segment: IntArray,
    marker_local: FloatArray,
    q: FloatArray,
    seg_R: FloatArray,
    seg_t: FloatArray,
    jnt_R: FloatArray,
    jnt_t: FloatArray,
    markers: FloatArray,
) -> None:
    """Forward kinematics of one state into preallocated (S,3,3), (S,3), (S,3,3), (S,3), (M,3)."""
    n = parent.shape[0]
    mr = np.empty((3, 3))
    m2 = np.empty((3, 3))
    mw = np.empty((3, 3))
    for s in range(n):
        p = parent[s]
        if p < 0:
            for i in range(3):
                jnt_t[s, i] = pre_t[s, i]
                for j in range(3):
                    jnt_R[s, i, j] = pre_R[s, i, j]
        else:
            for i in range(3):
                acc = seg_t[p, i]
                for k in range(3):
                    acc += seg_R[p, i, k] * pre_t[s, k]
                jnt_t[s, i] = acc
                for j in range(3):
                    acc2 = 0.0
                    for k in range(3):
                        acc2 += seg_R[p, i, k] * pre_R[s, k, j]
                    jnt_R[s, i, j] = acc2
        d0 = dof_start[s]
        jt = joint_type[s]
        tx = 0.0
        ty = 0.0
        tz = 0.0
        if jt == 1:
            nb_rodrigues(axes[s, 0, 0] * q[d0], axes[s, 0, 1] * q[d0], axes[s, 0, 2] * q[d0], mr)
        elif jt == 2:
            nb_rodrigues(axes[s, 0, 0] * q[d0], axes[s, 0, 1] * q[d0], axes[s, 0, 2] * q[d0], mw)
            q1 = q[d0 + 1]
            nb_rodrigues(axes[s, 1, 0] * q1, axes[s, 1, 1] * q1, axes[s, 1, 2] * q1, m2)
            for i in range(3):
                for j in range(3):
                    acc = 0.0
                    for k in range(3):
                        acc += mw[i, k] * m2[k, j]
                    mr[i, j] = acc
        elif jt == 3 or jt == 6:
            nb_rodrigues(q[d0], q[d0 + 1], q[d0 + 2], mr)
            if jt == 6:
                tx = q[d0 + 3]
                ty = q[d0 + 4]
                tz = q[d0 + 5]
        else:
            for i in range(3):
                for j in range(3):
                    mr[i, j] = 1.0 if i == j else 0.0
        # moved joint frame in world: mw = jr · mr, origin = jt + jr · t
        ox = jnt_t[s, 0] + jnt_R[s, 0, 0] * tx + jnt_R[s, 0, 1] * ty + jnt_R[s, 0, 2] * tz
        oy = jnt_t[s, 1] + jnt_R[s, 1, 0] * tx + jnt_R[s, 1, 1] * ty + jnt_R[s, 1, 2] * tz
        oz = jnt_t[s, 2] + jnt_R[s, 2, 0] * tx + jnt_R[s, 2, 1] * ty + jnt_R[s, 2, 2] * tz
        for i in range(3):
            for j in range(3):
                acc = 0.0
                for k in range(3):
                    acc += jnt_R[s, i, k] * mr[k, j]
                mw[i, j] = acc
        for i in range(3):
            for j in range(3):
                acc = 0.0
                for k in range(3):
                    acc += mw[i, k] * post_R[s, k, j]
                seg_R[s, i, j] = acc
        seg_t[s, 0] = ox + mw[0, 0] * post_t[s, 0] + mw[0, 1] * post_t[s, 1] + mw[0, 2] * post_t[s, 2]
        seg_t[s, 1] = oy + mw[1, 0] * post_t[s, 0] + mw[1, 1] * post_t[s, 1] + mw[1, 2] * post_t[s, 2]
        seg_t[s, 2] = oz + mw[2, 0] * post_t[s, 0] + mw[2, 1] * post_t[s, 1] + mw[2, 2] * post_t[s, 2]
    for m in range(marker_segment.shape[0]):
        s = marker_segment[m]
        for i in range(3):
            markers[m, i] = (
                seg_t[s, i]
                + seg_R[s, i, 0] * marker_local[m, 0]
                + seg_R[s, i, 1] * marker_local[m, 1]
                + seg_R[s, i, 2] * marker_local[m, 2]
            )


@njit
def nb_dof_axes(
    joint_type: IntArray,
    dof_start: IntArray,
    axes: FloatArray,
    rot_mode: IntArray,
    q: FloatArray,
    jnt_R: FloatArray,
    jnt_t: FloatArray,
    axis: FloatArray,
    pivot: FloatArray,
) -> None:
    """World axis and pivot of every DOF into (D, 3), (D, 3)."""
    e0 = np.empty((3, 3))
    rot = np.empty((3, 3))
    for s in range(joint_type.shape[0]):
        d0 = dof_start[s]
        jt = joint_type[s]
        if jt == 1 or jt == 2:
            for i in range(3):
                axis[d0, i] = jnt_R[s, i, 0] * axes[s, 0, 0] + jnt_R[s, i, 1] * axes[s, 0, 1] + jnt_R[s, i, 2] * axes[s, 0, 2]
                pivot[d0, i] = jnt_t[s, i]
            if jt == 2:
                nb_rodrigues(axes[s, 0, 0] * q[d0], axes[s, 0, 1] * q[d0], axes[s, 0, 2] * q[d0], e0)
                b0 = e0[0, 0] * axes[s, 1, 0] + e0[0, 1] * axes[s, 1, 1] + e0[0, 2] * axes[s, 1, 2]
                b1 = e0[1, 0] * axes[s, 1, 0] + e0[1, 1] * axes[s, 1, 1] + e0[1, 2] * axes[s, 1, 2]
                b2 = e0[2, 0] * axes[s, 1, 0] + e0[2, 1] * axes[s, 1, 1] + e0[2, 2] * axes[s, 1, 2]
                for i in range(3):
                    axis[d0 + 1, i] = jnt_R[s, i, 0] * b0 + jnt_R[s, i, 1] * b1 + jnt_R[s, i, 2] * b2
                    pivot[d0 + 1, i] = jnt_t[s, i]
        elif jt == 3 or jt == 6:
            if rot_mode[s] == 1:
                for i in range(3):
                    for j in range(3):
                        rot[i, j] = jnt_R[s, i, j]
            else:
                # bool(False): of type bool, not a literal: one nb_left_jacobian for both values
                nb_left_jacobian(q[d0], q[d0 + 1], q[d0 + 2], bool(False), e0)
                for i in range(3):
                    for j in range(3):
                        rot[i, j] = jnt_R[s, i, 0] * e0[0, j] + jnt_R[s, i, 1] * e0[1, j] + jnt_R[s, i, 2] * e0[2, j]
            cx = jnt_t[s, 0]
            cy = jnt_t[s, 1]
            cz = jnt_t[s, 2]
            if jt == 6:
                tx = q[d0 + 3]
                ty = q[d0 + 4]
                tz = q[d0 + 5]
                cx += jnt_R[s, 0, 0] * tx + jnt_R[s, 0, 1] * ty + jnt_R[s, 0, 2] * tz
                cy += jnt_R[s, 1, 0] * tx + jnt_R[s, 1, 1] * ty + jnt_R[s, 1, 2] * tz
                cz += jnt_R[s, 2, 0] * tx + jnt_R[s, 2, 1] * ty + jnt_R[s, 2, 2] * tz
            for k in range(3):
                for i in range(3):
                    axis[d0 + k, i] = rot[i, k]
                pivot[d0 + k, 0] = cx
                pivot[d0 + k, 1] = cy
                pivot[d0 + k, 2] = cz
                if jt == 6:
                    for i in range(3):
                        axis[d0 + 3 + k, i] = jnt_R[s, i, k]
                    pivot[d0 + 3 + k, 0] = cx
                    pivot[d0 + 3 + k, 1] = cy
                    pivot[d0 + 3 + k, 2] = cz


@njit
def nb_marker_jacobian(
    dof_kind: IntArray,
    chain: IntArray,
    chain_len: IntArray,
    marker_segment: IntArray,
    markers: FloatArray,
    axis: FloatArray,
    pivot: FloatArray,
    jac: FloatArray,
) -> None:
    """Dense (M, 3, D) marker Jacobian from the DOF axes (zero where a DOF does not move a marker)."""
    jac[:] = 0.0
    for m in range(marker_segment.shape[0]):
        s = marker_segment[m]
        for a in range(chain_len[s]):
            d = chain[s, a]
            if dof_kind[d] == KIND_TRANS:
                for i in range(3):
                    jac[m, i, d] = axis[d, i]
            else:
                rx = markers[m, 0] - pivot[d, 0]
                ry = markers[m, 1] - pivot[d, 1]
                rz = markers[m, 2] - pivot[d, 2]
                jac[m, 0, d] = axis[d, 1] * rz - axis[d, 2] * ry
                jac[m, 1, d] = axis[d, 2] * rx - axis[d, 0] * rz
                jac[m, 2, d] = axis[d, 0] * ry - axis[d, 1] * rx


def marker_jacobian_numba(skel: Skeleton, q: npt.ArrayLike, layout: TangentLayout | None = None) -> FloatArray:
    """The numba path of ``marker_jacobian`` (same layout): (M, 3, D)."""
    qa = np.ascontiguousarray(np.asarray(q, dtype=np.float64).reshape(skel.n_dof))
    lay = layout if layout is not None else tangent_layout(skel)
    n, m, d = skel.n_segments, skel.n_markers, skel.n_dof
    seg_R, seg_t = np.empty((n, 3, 3)), np.empty((n, 3))
    jnt_R, jnt_t = np.empty((n, 3, 3)), np.empty((n, 3))
    markers = np.empty((m, 3))
    nb_forward(skel.parent, skel.joint_type, skel.dof_start, skel.pre_R, skel.pre_t, skel.post_R, skel.post_t,
               skel.axes, skel.marker_segment, skel.marker_local, qa, seg_R, seg_t, jnt_R, jnt_t, markers)
    axis, pivot = np.zeros((d, 3)), np.zeros((d, 3))
    nb_dof_axes(skel.joint_type, skel.dof_start, skel.axes, lay.rot_mode, qa, jnt_R, jnt_t, axis, pivot)
    jac = np.zeros((m, 3, d))
    nb_marker_jacobian(lay.dof_kind, lay.chain, lay.chain_len, skel.marker_segment, markers, axis, pivot, jac)
    return jac



def forward_markers(skel: Skeleton, q: npt.ArrayLike) -> FloatArray:
    """``forward(skel, q).markers`` through ``nb_forward``, state by state: (B, M, 3) for q (B, D),
    (1, M, 3) for q (D,)."""
    qa = np.ascontiguousarray(np.asarray(q, dtype=np.float64).reshape(-1, skel.n_dof))
    n = skel.n_segments
    seg_R, seg_t = np.empty((n, 3, 3)), np.empty((n, 3))
    jnt_R, jnt_t = np.empty((n, 3, 3)), np.empty((n, 3))
    local = np.ascontiguousarray(skel.marker_local)
    out = np.empty((qa.shape[0], skel.n_markers, 3))
    for b in range(qa.shape[0]):
        nb_forward(skel.parent, skel.joint_type, skel.dof_start, skel.pre_R, skel.pre_t, skel.post_R, skel.post_t,
                   skel.axes, skel.marker_segment, local, qa[b], seg_R, seg_t, jnt_R, jnt_t, out[b])
    return out
