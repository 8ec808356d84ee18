"""The binary WebSocket frame encoding ("VSTP" v1), chosen with ``{"format": "binary"}``.

Sans-I/O and pure. Names are not repeated per frame: segment and marker order is the order of
the hello's ``segments`` and ``markers`` for that subject. All little-endian; documented with a
byte table in docs/protocols.md (section "Binary frame encoding").

Frame message::

    header (52 B): magic b"VSTP", u8 version=1, u8 kind=1, u8 flags, u8 n_subjects,
                   u32 frame, u64 t_capture_us, u64 t_publish_us,
                   u32 latency ingest, label, solve, publish, total (µs; 0xFFFFFFFF = stage absent),
                   u16 n_unlabeled, u16 reserved
    flags: bit 0 segments present, bit 1 markers present, bit 2 unlabeled present, bit 3 local present
    per subject: u8 name length, name (UTF-8), u16 n_segments, u16 n_markers, f32 quality, f32 residual_mm
                 (NaN = none); if segments: n_segments × (3 f32 p, 4 f32 q (x, y, z, w), u32 flags
                 (bit 0 occluded)); if local: n_segments × (3 f32 p, 4 f32 q) relative to the parent;
                 if markers: n_markers × 3 f32 (NaN = not seen this frame)
    unlabeled: n_unlabeled × 3 f32
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vststream.frames import PoseFrame, SubjectPose
from vststream.geometry.rotations import matrix_to_quat

MAGIC = b"VSTP"
VERSION = 1
KIND_FRAME = 1
FLAG_SEGMENTS = 1
FLAG_MARKERS = 2
FLAG_UNLABELED = 4
FLAG_LOCAL = 8
#: Largest unlabeled count one message can carry (u16).
MAX_UNLABELED = 0xFFFF
LATENCY_STAGES = ("ingest", "label", "solve", "publish", "total")
NO_LATENCY = 0xFFFFFFFF

HEADER = struct.Struct("<4sBBBBIQQ5IHH")
SUBJECT_HEAD = struct.Struct("<HHff")
SEG_DTYPE = np.dtype([("p", "<f4", 3), ("q", "<f4", 4), ("flags", "<u4")])
LOCAL_DTYPE = np.dtype([("p", "<f4", 3), ("q", "<f4", 4)])

FloatArray = npt.NDArray[np.float64]


def _subject_bytes(pose: SubjectPose, flags: int) -> bytes:
    name = pose.name.encode("utf-8")[:255]
    n_seg = len(pose.segment_names)
    n_mk = len(pose.marker_names)
    parts = [
        bytes([len(name)]),
        name,
        SUBJECT_HEAD.pack(n_seg, n_mk, float(pose.quality), float(pose.residual_mm)),
    ]
    if flags & FLAG_SEGMENTS:
        seg = np.zeros(n_seg, dtype=SEG_DTYPE)
        if n_seg:
            seg["p"] = pose.seg2world_t
            seg["q"] = matrix_to_quat(pose.seg2world_R)
            seg["flags"] = pose.occluded.astype(np.uint32)
        parts.append(seg.tobytes())
    if flags & FLAG_LOCAL:
        loc = np.zeros(n_seg, dtype=LOCAL_DTYPE)
        if n_seg:
            loc["p"] = pose.seg2parent_t
            loc["q"] = matrix_to_quat(pose.seg2parent_R)
        parts.append(loc.tobytes())
    if flags & FLAG_MARKERS:
        parts.append(np.ascontiguousarray(pose.markers, dtype="<f4").tobytes())
    return b"".join(parts)


def encode_frame(
    frame: PoseFrame,
    *,
    t_publish_us: int,
    subjects: frozenset[str] | None = None,
    fields: frozenset[str] = frozenset({"segments", "markers", "unlabeled"}),
) -> bytes:
    """One binary frame message for the given subject filter and fields."""
    flags = 0
    if "segments" in fields:
        flags |= FLAG_SEGMENTS
    if "markers" in fields:
        flags |= FLAG_MARKERS
    if "unlabeled" in fields:
        flags |= FLAG_UNLABELED
    if "local" in fields:
        flags |= FLAG_LOCAL
    chosen = [s for s in frame.subjects if subjects is None or s.name in subjects][:255]
    unl = frame.unlabeled[:MAX_UNLABELED] if flags & FLAG_UNLABELED else np.zeros((0, 3))
    lat = [int(frame.latency_us.get(k, NO_LATENCY)) & 0xFFFFFFFF for k in LATENCY_STAGES]
    head = HEADER.pack(
        MAGIC,
        VERSION,
        KIND_FRAME,
        flags,
        len(chosen),
        frame.frame & 0xFFFFFFFF,
        max(0, frame.t_capture_us),
        max(0, t_publish_us),
        *lat,
        unl.shape[0],
        0,
    )
    body = [_subject_bytes(s, flags) for s in chosen]
    return b"".join([head, *body, np.ascontiguousarray(unl, dtype="<f4").tobytes()])


@dataclass(frozen=True, slots=True, kw_only=True)
class BinarySubject:
    name: str
    quality: float
    residual_mm: float
    p: FloatArray | None  # (S, 3)
    q: FloatArray | None  # (S, 4) x, y, z, w
    occluded: npt.NDArray[np.bool_] | None
    local_p: FloatArray | None
    local_q: FloatArray | None
    markers: FloatArray | None  # (M, 3), NaN rows = not seen


@dataclass(frozen=True, slots=True, kw_only=True)
class BinaryFrame:
    frame: int
    t_capture_us: int
    t_publish_us: int
    latency_us: dict[str, int]
    subjects: tuple[BinarySubject, ...]
    unlabeled: FloatArray | None


class BinaryDecodeError(ValueError):
    """A message that is not a well-formed VSTP v1 frame."""


def decode_frame(data: bytes) -> BinaryFrame:
    """Reference decoder: the inverse of ``encode_frame`` (float32 precision)."""
    mv = memoryview(data)
    if len(mv) < HEADER.size:
        raise BinaryDecodeError(f"message of {len(mv)} bytes is shorter than the {HEADER.size}-byte header")
    magic, version, kind, flags, n_sub, frame, t_cap, t_pub, *rest = HEADER.unpack_from(mv, 0)
    lat_raw, n_unl = rest[:5], rest[5]
    if magic != MAGIC or version != VERSION or kind != KIND_FRAME:
        raise BinaryDecodeError(f"not a VSTP v1 frame (magic {magic!r}, version {version}, kind {kind})")
    off = HEADER.size
    subjects = []
    try:
        for _ in range(n_sub):
            nlen = mv[off]
            off += 1
            name = bytes(mv[off : off + nlen]).decode("utf-8")
            off += nlen
            n_seg, n_mk, quality, resid = SUBJECT_HEAD.unpack_from(mv, off)
            off += SUBJECT_HEAD.size
            p = q = occ = lp = lq = mk = None
            if flags & FLAG_SEGMENTS:
                seg = np.frombuffer(mv, dtype=SEG_DTYPE, count=n_seg, offset=off)
                off += n_seg * SEG_DTYPE.itemsize
                p, q = seg["p"].astype(np.float64), seg["q"].astype(np.float64)
                occ = (seg["flags"] & 1).astype(bool)
            if flags & FLAG_LOCAL:
                loc = np.frombuffer(mv, dtype=LOCAL_DTYPE, count=n_seg, offset=off)
                off += n_seg * LOCAL_DTYPE.itemsize
                lp, lq = loc["p"].astype(np.float64), loc["q"].astype(np.float64)
            if flags & FLAG_MARKERS:
                mk = (
                    np.frombuffer(mv, dtype="<f4", count=n_mk * 3, offset=off)
                    .reshape(n_mk, 3)
                    .astype(np.float64)
                )
                off += n_mk * 12
            subjects.append(
                BinarySubject(
                    name=name,
                    quality=quality,
                    residual_mm=resid,
                    p=p,
                    q=q,
                    occluded=occ,
                    local_p=lp,
                    local_q=lq,
                    markers=mk,
                )
            )
        unl = None
        if flags & FLAG_UNLABELED:
            unl = (
                np.frombuffer(mv, dtype="<f4", count=n_unl * 3, offset=off)
                .reshape(n_unl, 3)
                .astype(np.float64)
            )
            off += n_unl * 12
    except (ValueError, IndexError, struct.error, UnicodeDecodeError) as exc:
        raise BinaryDecodeError(f"truncated or malformed VSTP frame at byte {off}: {exc}") from None
    if off != len(mv):
        raise BinaryDecodeError(f"{len(mv) - off} trailing bytes after the VSTP frame")
    latency = {k: int(v) for k, v in zip(LATENCY_STAGES, lat_raw) if v != NO_LATENCY}
    return BinaryFrame(
        frame=frame,
        t_capture_us=t_cap,
        t_publish_us=t_pub,
        latency_us=latency,
        subjects=tuple(subjects),
        unlabeled=unl,
    )
