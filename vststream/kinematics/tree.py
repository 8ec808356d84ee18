"""The compiled skeleton: a model reduced to index arrays for the kernels.

A ``Skeleton`` is built once from a resolved template model (``vststream.kinematics.compile``)
and never changes; calibration builds a new one. Segments are in topological order: every
segment's parent index is smaller than its own, roots have parent -1.

Joint composition (docs/conventions.md), per segment s with parent p::

    seg2world[s] = seg2world[p] · Pre[s] · J[s](q) · Post[s]

``Pre`` = (pre_R, pre_t) takes the parent frame to the joint frame (PRE-POSITION /
PRE-ORIENTATION, or legacy POSITION / ORIENTATION); ``J(q)`` is the joint motion in the joint
frame; ``Post`` = (post_R, post_t) takes the moved joint frame to the segment frame (the
inverse of the INVERSE-POST offsets, the POST- offsets of Nexus 1, identity for legacy files).
For roots, ``seg2world[p]`` is the identity (the world).

Joint state layouts (``dof_count``), all angles radians, translations mm:

- Dummy (0): J = identity.
- Hinge (1): J = exp(axes[s, 0] · q0).
- HardySpicer (2): J = exp(axes[s, 0] · q0) · exp(axes[s, 1] · q1) (second axis carried by the first).
- Ball (3): J = exp([q0, q1, q2]) (helical vector in the joint frame).
- Free (6): J = (R = exp([q0, q1, q2]), t = [q3, q4, q5]): rotation first, as in Vicon's COVARIANCE.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


class JointType(IntEnum):
    DUMMY = 0
    HINGE = 1
    HARDYSPICER = 2
    BALL = 3
    FREE = 6

    @property
    def dof(self) -> int:
        return {0: 0, 1: 1, 2: 2, 3: 3, 6: 6}[int(self)]


#: Number of joint-state entries per joint type.
JOINT_DOF = {JointType.DUMMY: 0, JointType.HINGE: 1, JointType.HARDYSPICER: 2, JointType.BALL: 3, JointType.FREE: 6}


@dataclass(frozen=True, slots=True, kw_only=True)
class Skeleton:
    """Index arrays of one subject (S segments, D joint-state entries, M markers).

    segment_names: (S,) topological order.
    parent: (S,) int64, parent segment index, -1 for roots.
    joint_type: (S,) int64, ``JointType`` values.
    joint_names: (S,) names of the joints (the file's joint NAME, or the segment name).
    dof_start, dof_count: (S,) int64: segment s owns q[dof_start[s] : dof_start[s] + dof_count[s]].
    pre_R, pre_t: (S, 3, 3), (S, 3) mm: parent frame -> joint frame.
    post_R, post_t: (S, 3, 3), (S, 3) mm: moved joint frame -> segment frame.
    axes: (S, 2, 3): hinge axis in axes[s, 0]; HardySpicer axes in axes[s, 0], axes[s, 1];
        unit vectors in the joint frame; zero for other joint types.
    dof_locked: (D,) bool: a number in T locks that entry at ``dof_lock_value``.
    dof_lock_value: (D,) the locked value (0 where free).
    mean: (D,) joint MEAN (prior mean).
    covariance: (D, D) block-diagonal joint COVARIANCE (prior), per joint block.
    marker_names: (M,), marker_segment: (M,) int64, marker_local: (M, 3) mm in the segment frame.
    marker_covariance: (M, 3, 3) mm², in the segment frame (identity where the file gives none).
    marker_weight: (M,) (1 where the file gives none).
    marker_status: (M,) "required" | "optional" | "constraint" | "" (unknown).
    sticks: (K, 2) int64 marker indices.
    """

    name: str
    segment_names: tuple[str, ...]
    parent: IntArray
    joint_type: IntArray
    joint_names: tuple[str, ...]
    dof_start: IntArray
    dof_count: IntArray
    pre_R: FloatArray
    pre_t: FloatArray
    post_R: FloatArray
    post_t: FloatArray
    axes: FloatArray
    dof_locked: BoolArray
    dof_lock_value: FloatArray
    mean: FloatArray
    covariance: FloatArray
    marker_names: tuple[str, ...]
    marker_segment: IntArray
    marker_local: FloatArray
    marker_covariance: FloatArray
    marker_weight: FloatArray
    marker_status: tuple[str, ...]
    sticks: IntArray

    @property
    def n_segments(self) -> int:
        return len(self.segment_names)

    @property
    def n_dof(self) -> int:
        return int(self.dof_locked.shape[0])

    @property
    def n_markers(self) -> int:
        return len(self.marker_names)

    def segment_index(self, name: str) -> int:
        return self.segment_names.index(name)

    def marker_index(self, name: str) -> int:
        return self.marker_names.index(name)

    def zero_state(self) -> FloatArray:
        """A joint state at the prior mean with locked entries at their lock values: (D,)."""
        q = self.mean.copy()
        q[self.dof_locked] = self.dof_lock_value[self.dof_locked]
        return q

    def children(self) -> list[list[int]]:
        out: list[list[int]] = [[] for _ in self.segment_names]
        for s, p in enumerate(self.parent):
            if p >= 0:
                out[int(p)].append(s)
        return out

    def subtree_mask(self) -> BoolArray:
        """(S, S) bool: mask[a, b] is True when b is a or a descendant of a."""
        n = self.n_segments
        mask = np.eye(n, dtype=bool)
        for s in range(n - 1, -1, -1):
            p = int(self.parent[s])
            if p >= 0:
                mask[p] |= mask[s]
        return mask
