"""Records that flow through the pipeline: ``MarkerFrame`` in, ``PoseFrame`` out.

Conventions (docs/conventions.md): millimetres, world frame of the capture volume, integer
microseconds since the Unix epoch for times, rotation matrices inside, quaternions (x, y, z, w)
only at the wire. Records are frozen, slotted, keyword-only dataclasses; arrays are validated
once at the edge (``MarkerFrame.create``) and trusted afterwards.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: Largest number of points in one capture frame (PROTOCOLS.md section 1).
MAX_POINTS = 4000
#: Value of an id that means "no id" (VSTM v1).
NO_ID = 0xFFFF


def now_us() -> int:
    """Wall-clock time in integer microseconds since the Unix epoch."""
    return time.time_ns() // 1000


@dataclass(frozen=True, slots=True, kw_only=True)
class MarkerFrame:
    """One capture frame of 3D points, labeled or not.

    points: (N, 3) float64, mm, world. Every row is finite (sources drop invalid points).
    ids: (N,) int64 or None; ``NO_ID`` (0xFFFF) marks a point without an id. Present only when
        the source says the ids are meaningful (VSTM flag bit 0, or a labeled C3D replay).
    residuals: (N,) float64 mm or None; NaN = unknown.
    frame: capture frame number from the device (wraps at 2**32 for VSTM).
    t_capture_us: capture time on the device clock, 0 = unknown.
    t_receive_us: when the source received it, on this machine's clock.
    source_id: which source produced it (its URL or name).
    labels: optional names for ids (id -> marker name), e.g. from a labeled C3D.
    """

    points: FloatArray
    ids: IntArray | None = None
    residuals: FloatArray | None = None
    frame: int = 0
    t_capture_us: int = 0
    t_receive_us: int = 0
    source_id: str = ""
    labels: tuple[str, ...] | None = None

    @property
    def n(self) -> int:
        return int(self.points.shape[0])

    @classmethod
    def create(
        cls,
        points: npt.ArrayLike,
        *,
        ids: npt.ArrayLike | None = None,
        residuals: npt.ArrayLike | None = None,
        frame: int = 0,
        t_capture_us: int = 0,
        t_receive_us: int | None = None,
        source_id: str = "",
        labels: tuple[str, ...] | None = None,
    ) -> MarkerFrame:
        """Validate at the edge: shape (N, 3), N <= MAX_POINTS, non-finite rows removed."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.size == 0:
            pts = pts.reshape(0, 3)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
        if pts.shape[0] > MAX_POINTS:
            raise ValueError(f"{pts.shape[0]} points is over the limit of {MAX_POINTS}")
        keep = np.isfinite(pts).all(axis=1)
        ids_arr = None if ids is None else np.asarray(ids, dtype=np.int64).reshape(-1)
        res_arr = None if residuals is None else np.asarray(residuals, dtype=np.float64).reshape(-1)
        if ids_arr is not None and ids_arr.shape[0] != pts.shape[0]:
            raise ValueError("ids must have one entry per point")
        if res_arr is not None and res_arr.shape[0] != pts.shape[0]:
            raise ValueError("residuals must have one entry per point")
        if not keep.all():
            pts = pts[keep]
            ids_arr = None if ids_arr is None else ids_arr[keep]
            res_arr = None if res_arr is None else res_arr[keep]
        return cls(
            points=np.ascontiguousarray(pts),
            ids=ids_arr,
            residuals=res_arr,
            frame=int(frame),
            t_capture_us=int(t_capture_us),
            t_receive_us=now_us() if t_receive_us is None else int(t_receive_us),
            source_id=source_id,
            labels=labels,
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class SubjectPose:
    """The solved pose of one subject in one frame.

    segment_names: (S,) names in the model's topological order.
    seg2world_R: (S, 3, 3) rotation of each segment frame in world.
    seg2world_t: (S, 3) mm, origin of each segment frame in world.
    seg2parent_R / seg2parent_t: the same relative to the parent segment (root: relative to world).
    occluded: (S,) bool: too few markers to determine the segment; its pose is predicted.
    q: (D,) joint state vector (layout: ``vststream.kinematics.Skeleton``).
    marker_names: (M,) template marker names.
    markers: (M, 3) mm world, the labeled point for each marker, NaN rows where not seen.
    residuals: (M,) mm, distance from each labeled point to the model's marker, NaN where not seen.
    quality: in [0, 1], 0 = lost.
    residual_mm: RMS marker residual of the fit (NaN when nothing was fitted).
    """

    name: str
    segment_names: tuple[str, ...]
    segment_parents: tuple[str | None, ...]
    seg2world_R: FloatArray
    seg2world_t: FloatArray
    seg2parent_R: FloatArray
    seg2parent_t: FloatArray
    occluded: npt.NDArray[np.bool_]
    q: FloatArray
    marker_names: tuple[str, ...]
    markers: FloatArray
    residuals: FloatArray
    quality: float
    residual_mm: float


@dataclass(frozen=True, slots=True, kw_only=True)
class PoseFrame:
    """Everything published for one capture frame.

    latency_us: per-stage durations in µs (``ingest``, ``label``, ``solve``, ``publish``,
        ``total``); stages add their own entry.
    unlabeled: (K, 3) mm world, points no subject claimed.
    """

    frame: int
    t_capture_us: int
    t_receive_us: int
    subjects: tuple[SubjectPose, ...]
    unlabeled: FloatArray
    latency_us: dict[str, int] = field(default_factory=dict)
    source_id: str = ""
