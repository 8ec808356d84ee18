"""``SkeletonBuilder``: resolved numbers in, a validated ``Skeleton`` out.

Used by ``vststream.kinematics.compile`` (template model -> Skeleton) and by tests and tools
that need a skeleton without a file. Segments may be added in any order as long as a parent is
added before its children; the builder keeps that (topological) order.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vststream.geometry.rotations import helical_to_matrix
from vststream.kinematics.tree import JOINT_DOF, JointType, Skeleton

FloatArray = npt.NDArray[np.float64]

_DEFAULT_SD = {  # prior standard deviations when a joint gives no COVARIANCE
    "rot": 1.0,  # rad
    "trans": 1000.0,  # mm
}


@dataclass(slots=True)
class _Seg:
    name: str
    parent: int
    joint: JointType
    joint_name: str
    pre_R: FloatArray
    pre_t: FloatArray
    post_R: FloatArray
    post_t: FloatArray
    axes: FloatArray
    mean: FloatArray
    cov: FloatArray
    locked: npt.NDArray[np.bool_]
    lock_value: FloatArray


@dataclass(slots=True)
class _Marker:
    name: str
    segment: int
    local: FloatArray
    cov: FloatArray
    weight: float
    status: str


def _vec(v: Sequence[float] | npt.ArrayLike | None, n: int, what: str) -> FloatArray:
    if v is None:
        return np.zeros(n)
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape[0] != n:
        raise ValueError(f"{what}: expected {n} numbers, got {a.shape[0]}")
    return a


def _rot(r: npt.ArrayLike | None, what: str) -> FloatArray:
    """A rotation given as a helical 3-vector or a 3x3 matrix (None = identity)."""
    if r is None:
        return np.eye(3)
    a = np.asarray(r, dtype=np.float64)
    if a.shape == (3,):
        return helical_to_matrix(a)
    if a.shape == (3, 3):
        return a.copy()
    raise ValueError(f"{what}: a rotation is a helical 3-vector or a 3x3 matrix, got shape {a.shape}")


class SkeletonBuilder:
    """Accumulates segments and markers, then ``build()`` checks and packs them."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._segs: list[_Seg] = []
        self._index: dict[str, int] = {}
        self._markers: list[_Marker] = []
        self._mindex: dict[str, int] = {}
        self._sticks: list[tuple[str, str]] = []

    def add_segment(
        self,
        name: str,
        parent: str | None,
        joint: JointType | str,
        *,
        joint_name: str | None = None,
        pre_position: npt.ArrayLike | None = None,
        pre_orientation: npt.ArrayLike | None = None,
        post_position: npt.ArrayLike | None = None,
        post_orientation: npt.ArrayLike | None = None,
        axis: npt.ArrayLike | None = None,
        axis_pair: npt.ArrayLike | None = None,
        mean: npt.ArrayLike | None = None,
        covariance: npt.ArrayLike | None = None,
        t: Sequence[float | None] | None = None,
    ) -> SkeletonBuilder:
        """Add one segment.

        pre_*: parent frame -> joint frame (position mm, orientation helical or 3x3).
        post_*: moved joint frame -> segment frame (already inverted if the file stores the inverse).
        t: T-pose entries, a number locks that DOF at that value, None frees it.
        """
        if name in self._index:
            raise ValueError(f"duplicate segment {name!r}")
        if parent is None:
            pidx = -1
        elif parent not in self._index:
            raise ValueError(f"segment {name!r}: parent {parent!r} is not defined (yet)")
        else:
            pidx = self._index[parent]
        jt = JointType[joint.upper()] if isinstance(joint, str) else JointType(joint)
        dof = JOINT_DOF[jt]
        axes = np.zeros((2, 3))
        if jt == JointType.HINGE:
            a = _vec(axis if axis is not None else (1.0, 0.0, 0.0), 3, f"segment {name!r} AXIS")
            axes[0] = a
        elif jt == JointType.HARDYSPICER:
            ap = _vec(axis_pair if axis_pair is not None else (1.0, 0.0, 0.0, 0.0, 1.0, 0.0), 6, f"segment {name!r} AXIS-PAIR")
            axes[0], axes[1] = ap[:3], ap[3:]
        for k in range(2):
            n = float(np.linalg.norm(axes[k]))
            if (jt == JointType.HINGE and k == 0) or jt == JointType.HARDYSPICER:
                if n == 0.0:
                    raise ValueError(f"segment {name!r}: joint axis {k} is zero")
                axes[k] /= n
        m = _vec(mean, dof, f"segment {name!r} MEAN")
        if covariance is None:
            sd = np.full(dof, _DEFAULT_SD["rot"])
            if jt == JointType.FREE:
                sd[3:] = _DEFAULT_SD["trans"]
            cov = np.diag(sd**2)
        else:
            c = np.asarray(covariance, dtype=np.float64)
            if c.size != dof * dof:
                raise ValueError(f"segment {name!r}: COVARIANCE needs {dof * dof} numbers for a {jt.name} joint, got {c.size}")
            cov = c.reshape(dof, dof)
        locked = np.zeros(dof, dtype=bool)
        lock_value = np.zeros(dof)
        if t is not None:
            if len(t) != dof:
                raise ValueError(f"segment {name!r}: T needs {dof} entries, got {len(t)}")
            for i, v in enumerate(t):
                if v is not None:
                    locked[i] = True
                    lock_value[i] = float(v)
        self._index[name] = len(self._segs)
        self._segs.append(
            _Seg(
                name=name,
                parent=pidx,
                joint=jt,
                joint_name=joint_name or name,
                pre_R=_rot(pre_orientation, f"segment {name!r} PRE-ORIENTATION"),
                pre_t=_vec(pre_position, 3, f"segment {name!r} PRE-POSITION"),
                post_R=_rot(post_orientation, f"segment {name!r} POST-ORIENTATION"),
                post_t=_vec(post_position, 3, f"segment {name!r} POST-POSITION"),
                axes=axes,
                mean=m,
                cov=cov,
                locked=locked,
                lock_value=lock_value,
            )
        )
        return self

    def add_marker(
        self,
        name: str,
        segment: str,
        position: npt.ArrayLike,
        *,
        covariance: npt.ArrayLike | None = None,
        weight: float = 1.0,
        status: str = "",
    ) -> SkeletonBuilder:
        if name in self._mindex:
            raise ValueError(f"duplicate marker {name!r}")
        if segment not in self._index:
            raise ValueError(f"marker {name!r} refers to unknown segment {segment!r}")
        cov = np.eye(3) if covariance is None else np.asarray(covariance, dtype=np.float64).reshape(3, 3)
        self._mindex[name] = len(self._markers)
        self._markers.append(
            _Marker(
                name=name,
                segment=self._index[segment],
                local=_vec(position, 3, f"marker {name!r} POSITION"),
                cov=cov,
                weight=float(weight),
                status=status,
            )
        )
        return self

    def add_stick(self, m1: str, m2: str) -> SkeletonBuilder:
        for m in (m1, m2):
            if m not in self._mindex:
                raise ValueError(f"stick {m1}-{m2} refers to unknown marker {m!r}")
        self._sticks.append((m1, m2))
        return self

    def build(self) -> Skeleton:
        segs = self._segs
        n = len(segs)
        dof_count = np.array([JOINT_DOF[s.joint] for s in segs], dtype=np.int64)
        dof_start = np.zeros(n, dtype=np.int64)
        if n:
            dof_start[1:] = np.cumsum(dof_count)[:-1]
        d = int(dof_count.sum())
        cov = np.zeros((d, d))
        for i, s in enumerate(segs):
            a, c = int(dof_start[i]), int(dof_count[i])
            cov[a : a + c, a : a + c] = s.cov
        marks = self._markers
        return Skeleton(
            name=self.name,
            segment_names=tuple(s.name for s in segs),
            parent=np.array([s.parent for s in segs], dtype=np.int64),
            joint_type=np.array([int(s.joint) for s in segs], dtype=np.int64),
            joint_names=tuple(s.joint_name for s in segs),
            dof_start=dof_start,
            dof_count=dof_count,
            pre_R=np.array([s.pre_R for s in segs]).reshape(n, 3, 3),
            pre_t=np.array([s.pre_t for s in segs]).reshape(n, 3),
            post_R=np.array([s.post_R for s in segs]).reshape(n, 3, 3),
            post_t=np.array([s.post_t for s in segs]).reshape(n, 3),
            axes=np.array([s.axes for s in segs]).reshape(n, 2, 3),
            dof_locked=np.concatenate([s.locked for s in segs]) if n else np.zeros(0, dtype=bool),
            dof_lock_value=np.concatenate([s.lock_value for s in segs]) if n else np.zeros(0),
            mean=np.concatenate([s.mean for s in segs]) if n else np.zeros(0),
            covariance=cov,
            marker_names=tuple(m.name for m in marks),
            marker_segment=np.array([m.segment for m in marks], dtype=np.int64),
            marker_local=np.array([m.local for m in marks]).reshape(len(marks), 3),
            marker_covariance=np.array([m.cov for m in marks]).reshape(len(marks), 3, 3),
            marker_weight=np.array([m.weight for m in marks], dtype=np.float64),
            marker_status=tuple(m.status for m in marks),
            sticks=np.array(
                [(self._mindex[a], self._mindex[b]) for a, b in self._sticks], dtype=np.int64
            ).reshape(len(self._sticks), 2),
        )
