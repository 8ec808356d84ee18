"""VSTM over classic CAN (8-byte payloads, 29-bit extended identifiers), sans-I/O.

The layout (docs/protocols.md has the byte table, docs/vststream.dbc the DBC):

extended identifier, 29 bits::

    bits 28..24  prefix   (5 bits)  CAN_ID_PREFIX = 0x1A: marks vststream traffic on a shared bus
    bits 23..22  kind     (2 bits)  0 HEADER, 1 TIME, 2 POINT, 3 IDS
    bits 21..12  frame10  (10 bits) capture frame number mod 1024: in every CAN frame
    bits 11..0   index    (12 bits) point index (POINT), id group (IDS), 0 (HEADER, TIME)

payloads (little-endian)::

    HEADER  u32 frame number, u16 N points (0..4000), u8 flags (bit 0 = ids meaningful), u8 0
    TIME    u64 capture time, µs since the Unix epoch (0 = unknown)
    POINT   one u64: x bits 0..20, y bits 21..41, z bits 42..62, each a signed 21-bit count of
            0.05 mm (range ±52 428.75 mm); bit 63 = 0
    IDS     4 x u16: ids of points 4*index .. 4*index+3 (0xFFFF past N), sent only when flags bit 0

A capture frame is HEADER, TIME, N POINTs and (with ids) ceil(N/4) IDS frames. The assembler emits
it once every piece has arrived (any order). A capture frame that is still incomplete when a newer
one completes, or when more than ``MAX_OPEN_FRAMES`` are open, is dropped and counted in ``lost``;
duplicates are ignored and counted; pieces of an already emitted frame, or of a dropped one whose
HEADER had arrived, are ``stale``. A piece that fails its checks opens no frame, and a dropped frame
that never had a HEADER (perhaps opened by a stray piece) does not hold its frame number back.
Residuals are not carried (they are NaN after CAN).
"""

from __future__ import annotations

import enum
import struct
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from vststream.frames import MAX_POINTS, NO_ID, FloatArray, IntArray

CAN_ID_PREFIX = 0x1A
RESOLUTION_MM = 0.05
COORD_BITS = 21
_COORD_MAX = (1 << (COORD_BITS - 1)) - 1
_COORD_MIN = -(1 << (COORD_BITS - 1))
#: Largest coordinate magnitude a POINT frame can carry.
RANGE_MM = _COORD_MAX * RESOLUTION_MM
FRAME10_MOD = 1 << 10
#: Capture frames assembled at the same time (a late piece of the previous frame still fits).
MAX_OPEN_FRAMES = 3
#: Recently finished frames remembered, so their late duplicates are recognised as stale.
RECENT_FRAMES = 16

_HEADER = struct.Struct("<IHBB")
_TIME = struct.Struct("<Q")
_IDS = struct.Struct("<4H")
_U64 = struct.Struct("<Q")


class Kind(enum.IntEnum):
    HEADER = 0
    TIME = 1
    POINT = 2
    IDS = 3


_HEADER_KIND, _TIME_KIND, _POINT = int(Kind.HEADER), int(Kind.TIME), int(Kind.POINT)


def make_id(kind: Kind, frame: int, index: int = 0) -> int:
    return (CAN_ID_PREFIX << 24) | (int(kind) << 22) | ((frame % FRAME10_MOD) << 12) | (index & 0xFFF)


def split_id(arbitration_id: int) -> tuple[int, Kind, int, int]:
    """(prefix, kind, frame10, index) of an extended identifier."""
    return (
        (arbitration_id >> 24) & 0x1F,
        Kind((arbitration_id >> 22) & 0x3),
        (arbitration_id >> 12) & 0x3FF,
        arbitration_id & 0xFFF,
    )


def pack_point(x_mm: float, y_mm: float, z_mm: float) -> bytes:
    """One POINT payload; ``ValueError`` outside ±RANGE_MM or not finite."""
    word = 0
    for k, v in enumerate((x_mm, y_mm, z_mm)):
        if not np.isfinite(v):
            raise ValueError(f"coordinate {v} is not finite")
        q = round(v / RESOLUTION_MM)
        if not _COORD_MIN <= q <= _COORD_MAX:
            raise ValueError(f"coordinate {v} mm is outside ±{RANGE_MM} mm")
        word |= (q & ((1 << COORD_BITS) - 1)) << (COORD_BITS * k)
    return _U64.pack(word)


def unpack_point(data: bytes) -> tuple[int, int, int]:
    """The three signed 0.05 mm counts of a POINT payload."""
    (word,) = _U64.unpack(data)
    out = []
    for k in range(3):
        q = (word >> (COORD_BITS * k)) & ((1 << COORD_BITS) - 1)
        if q & (1 << (COORD_BITS - 1)):
            q -= 1 << COORD_BITS
        out.append(q)
    return out[0], out[1], out[2]


def unpack_points(payloads: bytes) -> npt.NDArray[np.int64]:
    """(K, 3) signed 0.05 mm counts of K concatenated POINT payloads (vectorised ``unpack_point``)."""
    words = np.frombuffer(payloads, dtype="<u8").view(np.int64)  # bit 63 (reserved) is masked off below
    mask = (1 << COORD_BITS) - 1
    q = np.stack([(words >> (COORD_BITS * k)) & mask for k in range(3)], axis=1)
    return np.where(q & (1 << (COORD_BITS - 1)), q - (1 << COORD_BITS), q)


def quantise(points: npt.ArrayLike) -> FloatArray:
    """What a point becomes after a trip over CAN (for tests and senders)."""
    pts = np.asarray(points, dtype=np.float64)
    return np.round(pts / RESOLUTION_MM) * RESOLUTION_MM


def encode_can(
    points: npt.ArrayLike,
    *,
    frame: int,
    t_capture_us: int = 0,
    ids: npt.ArrayLike | None = None,
) -> list[tuple[int, bytes]]:
    """The CAN frames ``(arbitration_id, 8-byte data)`` of one capture frame, in sending order.

    Points with a non-finite coordinate or outside ±RANGE_MM cannot be carried and are left out.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    ok = np.isfinite(pts).all(axis=1) & (np.abs(np.round(pts / RESOLUTION_MM)) <= _COORD_MAX).all(axis=1)
    ids_arr = None if ids is None else np.asarray(ids, dtype=np.int64).reshape(-1)
    if ids_arr is not None and ids_arr.shape[0] != pts.shape[0]:
        raise ValueError("ids must have one entry per point")
    pts = pts[ok]
    if ids_arr is not None:
        ids_arr = ids_arr[ok]
    n = pts.shape[0]
    if n > MAX_POINTS:
        raise ValueError(f"{n} points is over the limit of {MAX_POINTS}")
    frame &= 0xFFFFFFFF
    flags = 1 if ids_arr is not None else 0
    out = [
        (make_id(Kind.HEADER, frame), _HEADER.pack(frame, n, flags, 0)),
        (make_id(Kind.TIME, frame), _TIME.pack(int(t_capture_us) & (2**64 - 1))),
    ]
    q = np.round(pts / RESOLUTION_MM).astype(np.int64) & ((1 << COORD_BITS) - 1)
    words = q[:, 0] | (q[:, 1] << COORD_BITS) | (q[:, 2] << (2 * COORD_BITS))
    payloads = words.astype("<u8").tobytes()
    for i in range(n):
        out.append((make_id(Kind.POINT, frame, i), payloads[8 * i : 8 * i + 8]))
    if ids_arr is not None:
        padded = np.full(((n + 3) // 4) * 4, NO_ID, dtype=np.int64)
        padded[:n] = np.where((ids_arr < 0) | (ids_arr > NO_ID), NO_ID, ids_arr)
        for g in range(len(padded) // 4):
            out.append((make_id(Kind.IDS, frame, g), _IDS.pack(*(int(v) for v in padded[4 * g : 4 * g + 4]))))
    return out


@dataclass(frozen=True, slots=True, kw_only=True)
class CanAssembled:
    """One capture frame rebuilt from CAN frames. points (N, 3) float64 mm; ids (N,) or None."""

    frame: int
    t_capture_us: int
    points: FloatArray
    ids: IntArray | None


@dataclass(slots=True)
class CanCounters:
    frames: int = 0
    lost: int = 0
    duplicates: int = 0
    stale: int = 0
    foreign: int = 0
    corrupt: int = 0


@dataclass(slots=True)
class _Open:
    frame10: int
    frame: int | None = None
    n: int | None = None
    flags: int = 0
    t_capture_us: int | None = None
    points: dict[int, bytes] = field(default_factory=dict)
    ids: dict[int, tuple[int, int, int, int]] = field(default_factory=dict)

    def complete(self) -> bool:
        if self.n is None or self.t_capture_us is None or len(self.points) != self.n:
            return False
        return not (self.flags & 1) or len(self.ids) == (self.n + 3) // 4


class CanFrameAssembler:
    """Feed CAN frames (``feed(arbitration_id, data, is_extended)``); get whole capture frames."""

    def __init__(self) -> None:
        self.counters = CanCounters()
        self._open: dict[int, _Open] = {}
        self._recent: deque[int] = deque(maxlen=RECENT_FRAMES)

    @property
    def open_frames(self) -> int:
        return len(self._open)

    def feed(
        self, arbitration_id: int, data: bytes | bytearray, is_extended: bool = True
    ) -> list[CanAssembled]:
        c = self.counters
        if not is_extended or (arbitration_id >> 24) & 0x1F != CAN_ID_PREFIX or arbitration_id >> 29:
            c.foreign += 1
            return []
        kind = (arbitration_id >> 22) & 0x3
        frame10 = (arbitration_id >> 12) & 0x3FF
        index = arbitration_id & 0xFFF
        if len(data) != 8:
            c.corrupt += 1
            return []
        if frame10 in self._recent and frame10 not in self._open:
            c.stale += 1
            return []
        payload = bytes(data)
        if kind == _HEADER_KIND:
            frame, n, flags, _ = _HEADER.unpack(payload)
            if n > MAX_POINTS or frame % FRAME10_MOD != frame10 or index != 0:
                c.corrupt += 1  # rejected before it opens a slot: garbage never holds a frame number
                return []
        slot = self._open.get(frame10)
        if slot is None:
            slot = _Open(frame10=frame10)
            self._open[frame10] = slot
            while len(self._open) > MAX_OPEN_FRAMES:
                oldest = next(iter(self._open))
                self._drop(oldest)
        if kind == _POINT:
            if index in slot.points:
                c.duplicates += 1
                return []
            if slot.n is not None and index >= slot.n:
                c.corrupt += 1
                return []
            slot.points[index] = payload
        elif kind == _HEADER_KIND:
            if slot.n is not None:
                c.duplicates += 1
                return []
            if any(i >= n for i in slot.points):
                c.corrupt += 1
                self._drop(frame10)
                return []
            slot.frame, slot.n, slot.flags = frame, n, flags
        elif kind == _TIME_KIND:
            if slot.t_capture_us is not None:
                c.duplicates += 1
                return []
            slot.t_capture_us = _TIME.unpack(payload)[0]
        else:
            if index in slot.ids:
                c.duplicates += 1
                return []
            slot.ids[index] = _IDS.unpack(payload)
        if not slot.complete():
            return []
        # complete: everything opened before it is older and incomplete, so it is lost
        for k in list(self._open):
            if k == frame10:
                break
            self._drop(k)
        del self._open[frame10]
        self._recent.append(frame10)
        c.frames += 1
        return [self._build(slot)]

    def _drop(self, frame10: int) -> None:
        slot = self._open.pop(frame10, None)
        if slot is not None and slot.n is not None:
            # its late pieces are stale; a slot that never had a header may have been opened by a
            # stray piece, and marking its frame10 would turn the next real frame with it away
            self._recent.append(frame10)
        self.counters.lost += 1

    def _build(self, slot: _Open) -> CanAssembled:
        n = slot.n or 0
        q = unpack_points(b"".join([slot.points[i] for i in range(n)])).astype(np.float64)
        ids: IntArray | None = None
        if slot.flags & 1:
            flat = [v for g in range((n + 3) // 4) for v in slot.ids[g]]
            ids = np.array(flat[:n], dtype=np.int64)
        return CanAssembled(
            frame=slot.frame or 0, t_capture_us=slot.t_capture_us or 0, points=q * RESOLUTION_MM, ids=ids
        )
