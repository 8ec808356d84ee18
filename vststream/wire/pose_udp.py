"""UDP output datagrams "VSTU" v1 (PROTOCOLS.md section 3): encoder and reference decoder.

Sans-I/O and pure. Two datagram kinds share one 8-byte prefix (magic ``VSTU``, u8 version = 1,
u8 kind, u16 subject index). Byte tables in docs/protocols.md ("UDP output").

Pose datagram (kind 1), one per subject per frame::

    0  4s  magic "VSTU"          4  u8  version = 1        5  u8  kind = 1
    6  u16 subject index         8  u32 frame number       12 u64 t_capture_us
    20 u64 t_publish_us          28 u32 topology id        32 u16 n_segments
    34 u16 flags (bit 0: subject lost)                    36 f32 quality
    40 f32 residual_mm (NaN = none)
    44 n_segments × 32: u16 segment index, u8 flags (bit 0 occluded), u8 reserved,
       3 f32 position (mm, world), 4 f32 quaternion (x, y, z, w)

Topology datagram (kind 2), per subject, at start, on change and at least once a second::

    0  4s  magic "VSTU"          4  u8  version = 1        5  u8  kind = 2
    6  u16 subject index         8  u16 subject count      10 u16 n_segments
    12 u32 topology id           16 u8 name length, name (UTF-8)
    then n_segments × (u16 parent index (0xFFFF = root), u8 name length, name (UTF-8))

A receiver keys names by (subject index, topology id); a pose datagram whose topology id it has
not seen yet is held back until the topology arrives (a second at most).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vststream.frames import SubjectPose
from vststream.geometry.rotations import matrix_to_quat

MAGIC = b"VSTU"
VERSION = 1
KIND_POSE = 1
KIND_TOPOLOGY = 2
NO_PARENT = 0xFFFF
#: Largest UDP payload over IPv4.
MAX_DATAGRAM = 65507
#: Largest segment count per subject that fits one datagram (44 + 32 · n <= MAX_DATAGRAM).
MAX_SEGMENTS = (MAX_DATAGRAM - 44) // 32

PREFIX = struct.Struct("<4sBBH")
POSE_HEAD = struct.Struct("<4sBBHIQQIHHff")
TOPO_HEAD = struct.Struct("<4sBBHHHI")
SEG_DTYPE = np.dtype(
    [("index", "<u2"), ("flags", "u1"), ("reserved", "u1"), ("p", "<f4", 3), ("q", "<f4", 4)]
)
assert POSE_HEAD.size == 44 and SEG_DTYPE.itemsize == 32 and TOPO_HEAD.size == 16

FloatArray = npt.NDArray[np.float64]


def encode_pose(
    pose: SubjectPose,
    *,
    subject_index: int,
    frame: int,
    t_capture_us: int,
    t_publish_us: int,
    topology_id: int,
) -> bytes:
    n = min(len(pose.segment_names), MAX_SEGMENTS)
    seg = np.zeros(n, dtype=SEG_DTYPE)
    if n:
        seg["index"] = np.arange(n, dtype=np.uint16)
        seg["flags"] = pose.occluded[:n].astype(np.uint8)
        seg["p"] = pose.seg2world_t[:n]
        seg["q"] = matrix_to_quat(pose.seg2world_R[:n])
    flags = 1 if pose.quality <= 0.0 else 0
    head = POSE_HEAD.pack(
        MAGIC,
        VERSION,
        KIND_POSE,
        subject_index & 0xFFFF,
        frame & 0xFFFFFFFF,
        max(0, t_capture_us),
        max(0, t_publish_us),
        topology_id & 0xFFFFFFFF,
        n,
        flags,
        float(pose.quality),
        float(pose.residual_mm),
    )
    return head + seg.tobytes()


def encode_topology(
    *,
    subject_index: int,
    subject_count: int,
    topology_id: int,
    name: str,
    segments: tuple[tuple[str, str | None], ...],
) -> bytes:
    segs = segments[:MAX_SEGMENTS]
    index = {s: i for i, (s, _) in enumerate(segs)}
    out = [
        TOPO_HEAD.pack(MAGIC, VERSION, KIND_TOPOLOGY, subject_index, subject_count, len(segs), topology_id)
    ]
    nb = name.encode("utf-8")[:255]
    out.append(bytes([len(nb)]) + nb)
    for s, parent in segs:
        sb = s.encode("utf-8")[:255]
        pidx = NO_PARENT if parent is None else index.get(parent, NO_PARENT)
        out.append(struct.pack("<HB", pidx, len(sb)) + sb)
    data = b"".join(out)
    if len(data) > MAX_DATAGRAM:
        raise ValueError(f"topology of subject {name!r} needs {len(data)} bytes, over one datagram")
    return data


@dataclass(frozen=True, slots=True, kw_only=True)
class PoseDatagram:
    subject_index: int
    frame: int
    t_capture_us: int
    t_publish_us: int
    topology_id: int
    lost: bool
    quality: float
    residual_mm: float | None
    segment_index: npt.NDArray[np.int64]
    occluded: npt.NDArray[np.bool_]
    p: FloatArray  # (n, 3) mm
    q: FloatArray  # (n, 4) x, y, z, w


@dataclass(frozen=True, slots=True, kw_only=True)
class TopologyDatagram:
    subject_index: int
    subject_count: int
    topology_id: int
    name: str
    segments: tuple[tuple[str, str | None], ...]


class UdpDecodeError(ValueError):
    """Not a well-formed VSTU v1 datagram (a receiver counts it and goes on)."""


def decode(data: bytes) -> PoseDatagram | TopologyDatagram:
    """Decode one datagram; raise ``UdpDecodeError`` for anything malformed."""
    if len(data) < PREFIX.size:
        raise UdpDecodeError(f"datagram of {len(data)} bytes is too short")
    magic, version, kind, _ = PREFIX.unpack_from(data, 0)
    if magic != MAGIC or version != VERSION:
        raise UdpDecodeError(f"not a VSTU v1 datagram (magic {magic!r}, version {version})")
    if kind == KIND_POSE:
        return _decode_pose(data)
    if kind == KIND_TOPOLOGY:
        return _decode_topology(data)
    raise UdpDecodeError(f"unknown datagram kind {kind}")


def _decode_pose(data: bytes) -> PoseDatagram:
    if len(data) < POSE_HEAD.size:
        raise UdpDecodeError("pose datagram shorter than its header")
    _, _, _, sidx, frame, t_cap, t_pub, topo, n, flags, quality, resid = POSE_HEAD.unpack_from(data, 0)
    if len(data) != POSE_HEAD.size + n * SEG_DTYPE.itemsize:
        raise UdpDecodeError(f"pose datagram of {len(data)} bytes does not hold {n} segments")
    seg = np.frombuffer(data, dtype=SEG_DTYPE, count=n, offset=POSE_HEAD.size)
    return PoseDatagram(
        subject_index=sidx,
        frame=frame,
        t_capture_us=t_cap,
        t_publish_us=t_pub,
        topology_id=topo,
        lost=bool(flags & 1),
        quality=quality,
        residual_mm=None if math.isnan(resid) else resid,
        segment_index=seg["index"].astype(np.int64),
        occluded=(seg["flags"] & 1).astype(bool),
        p=seg["p"].astype(np.float64),
        q=seg["q"].astype(np.float64),
    )


def _decode_topology(data: bytes) -> TopologyDatagram:
    if len(data) < TOPO_HEAD.size + 1:
        raise UdpDecodeError("topology datagram shorter than its header")
    _, _, _, sidx, count, n, topo = TOPO_HEAD.unpack_from(data, 0)
    off = TOPO_HEAD.size
    try:
        nl = data[off]
        name = data[off + 1 : off + 1 + nl].decode("utf-8")
        off += 1 + nl
        raw: list[tuple[str, int]] = []
        for _ in range(n):
            pidx, sl = struct.unpack_from("<HB", data, off)
            off += 3
            sname = data[off : off + sl].decode("utf-8")
            if len(sname.encode("utf-8")) != sl:
                raise UdpDecodeError("segment name runs past the datagram")
            off += sl
            raw.append((sname, pidx))
    except (IndexError, struct.error, UnicodeDecodeError) as exc:
        raise UdpDecodeError(f"malformed topology datagram at byte {off}: {exc}") from None
    if off != len(data):
        raise UdpDecodeError(f"{len(data) - off} trailing bytes after the topology datagram")
    segments: list[tuple[str, str | None]] = []
    for sname, pidx in raw:
        if pidx == NO_PARENT:
            segments.append((sname, None))
        elif pidx < len(raw):
            segments.append((sname, raw[pidx][0]))
        else:
            raise UdpDecodeError(f"segment {sname!r} has parent index {pidx} out of range")
    return TopologyDatagram(
        subject_index=sidx, subject_count=count, topology_id=topo, name=name, segments=tuple(segments)
    )
