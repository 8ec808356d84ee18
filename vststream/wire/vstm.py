"""VSTM v1 marker messages (PROTOCOLS.md section 1): decode and encode, sans-I/O.

One message = one capture frame::

    offset 0   4 bytes  magic b"VSTM"
           4   u8       version = 1
           5   u8       flags: bit 0 = the id fields are meaningful
           6   u16      N points (0..4000)
           8   u32      frame number (wraps at 2**32)
          12   u64      capture time, µs since the Unix epoch (0 = unknown)
          20   N x 16   id u16 (0xFFFF none), residual u16 (0.01 mm, 0xFFFF unknown), x y z f32 mm

All little-endian. ``decode`` never raises for bad bytes: it returns a ``Rejected`` carrying the
reason. Points with a non-finite coordinate are dropped and counted in ``Decoded.invalid_points``.
Flag bits other than bit 0 are ignored on decode (a later version may define them) and written 0.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vststream.frames import MAX_POINTS, NO_ID, FloatArray, IntArray, MarkerFrame

MAGIC = b"VSTM"
VERSION = 1
FLAG_IDS = 0x01
HEADER = struct.Struct("<4sBBHIQ")
HEADER_SIZE = HEADER.size  # 20
POINT_SIZE = 16
#: Largest valid message: a header and MAX_POINTS points (64 020 bytes, fits any UDP datagram).
MAX_MESSAGE_BYTES = HEADER_SIZE + POINT_SIZE * MAX_POINTS
#: Residual unit on the wire.
RESIDUAL_UNIT_MM = 0.01
NO_RESIDUAL = 0xFFFF
_MAX_RESIDUAL_MM = (NO_RESIDUAL - 1) * RESIDUAL_UNIT_MM

#: One point on the wire, as a numpy structured dtype (decode is one ``frombuffer``).
POINT_DTYPE = np.dtype([("id", "<u2"), ("residual", "<u2"), ("xyz", "<f4", (3,))])
assert POINT_DTYPE.itemsize == POINT_SIZE


class Reject(enum.Enum):
    """Why a whole message was rejected."""

    TOO_SHORT = "shorter than the 20-byte header"
    BAD_MAGIC = "magic is not VSTM"
    BAD_VERSION = "unsupported version"
    TOO_MANY_POINTS = "N over the 4000-point limit"
    BAD_LENGTH = "length is not 20 + 16*N"


@dataclass(frozen=True, slots=True, kw_only=True)
class Rejected:
    reason: Reject
    n_bytes: int


@dataclass(frozen=True, slots=True, kw_only=True)
class Decoded:
    """A decoded message, ready for ``MarkerFrame``.

    points: (N', 3) float64 mm, finite rows only. ids: (N',) int64 when flag bit 0 is set, else None.
    residuals: (N',) float64 mm, NaN = unknown. invalid_points: rows dropped for a non-finite coordinate.
    """

    frame: int
    t_capture_us: int
    points: FloatArray
    ids: IntArray | None
    residuals: FloatArray
    invalid_points: int

    def to_marker_frame(self, *, t_receive_us: int, source_id: str) -> MarkerFrame:
        return MarkerFrame(
            points=self.points,
            ids=self.ids,
            residuals=self.residuals,
            frame=self.frame,
            t_capture_us=self.t_capture_us,
            t_receive_us=t_receive_us,
            source_id=source_id,
        )


def decode(data: bytes | bytearray | memoryview) -> Decoded | Rejected:
    """Decode one message; never raises for any input."""
    n_bytes = len(data)
    if n_bytes < HEADER_SIZE:
        return Rejected(reason=Reject.TOO_SHORT, n_bytes=n_bytes)
    magic, version, flags, n, frame, t_capture_us = HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        return Rejected(reason=Reject.BAD_MAGIC, n_bytes=n_bytes)
    if version != VERSION:
        return Rejected(reason=Reject.BAD_VERSION, n_bytes=n_bytes)
    if n > MAX_POINTS:
        return Rejected(reason=Reject.TOO_MANY_POINTS, n_bytes=n_bytes)
    if n_bytes != HEADER_SIZE + POINT_SIZE * n:
        return Rejected(reason=Reject.BAD_LENGTH, n_bytes=n_bytes)
    rec = np.frombuffer(data, dtype=POINT_DTYPE, count=n, offset=HEADER_SIZE)
    xyz = rec["xyz"].astype(np.float64)
    res_raw = rec["residual"]
    residuals = res_raw * RESIDUAL_UNIT_MM
    residuals[res_raw == NO_RESIDUAL] = np.nan
    ids: IntArray | None = rec["id"].astype(np.int64) if flags & FLAG_IDS else None
    invalid = 0
    # fast path: one reduction (a float64 sum of float32 values cannot overflow) says all rows are finite
    if not math.isfinite(float(xyz.sum())):
        keep = np.isfinite(xyz).all(axis=1)
        invalid = n - int(np.count_nonzero(keep))
        xyz = xyz[keep]
        residuals = residuals[keep]
        ids = None if ids is None else ids[keep]
    return Decoded(
        frame=int(frame),
        t_capture_us=int(t_capture_us),
        points=xyz,
        ids=ids,
        residuals=residuals,
        invalid_points=invalid,
    )


def encode(
    points: npt.ArrayLike,
    *,
    frame: int,
    t_capture_us: int = 0,
    ids: npt.ArrayLike | None = None,
    residuals: npt.ArrayLike | None = None,
) -> bytes:
    """Encode one message. ``points`` (N, 3) mm; ``ids`` sets flag bit 0; ``residuals`` mm (NaN = unknown).

    Raises ``ValueError`` for N over the limit or mis-shaped arrays (a programming error at the sender).
    Non-finite coordinates are written as they are (a receiver drops those points).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = pts.shape[0]
    if n > MAX_POINTS:
        raise ValueError(f"{n} points is over the VSTM limit of {MAX_POINTS}")
    rec = np.empty(n, dtype=POINT_DTYPE)
    rec["xyz"] = pts
    flags = 0
    if ids is None:
        rec["id"] = NO_ID
    else:
        ids_arr = np.asarray(ids, dtype=np.int64).reshape(-1)
        if ids_arr.shape[0] != n:
            raise ValueError("ids must have one entry per point")
        rec["id"] = np.where((ids_arr < 0) | (ids_arr > NO_ID), NO_ID, ids_arr)
        flags |= FLAG_IDS
    if residuals is None:
        rec["residual"] = NO_RESIDUAL
    else:
        r = np.asarray(residuals, dtype=np.float64).reshape(-1)
        if r.shape[0] != n:
            raise ValueError("residuals must have one entry per point")
        ok = np.isfinite(r) & (r >= 0)
        q = np.round(np.clip(np.where(ok, r, 0.0), 0.0, _MAX_RESIDUAL_MM) / RESIDUAL_UNIT_MM)
        rec["residual"] = np.where(ok, q, NO_RESIDUAL).astype(np.uint16)
    head = HEADER.pack(MAGIC, VERSION, flags, n, int(frame) & 0xFFFFFFFF, int(t_capture_us) & (2**64 - 1))
    return head + rec.tobytes()


def encode_frame(frame: MarkerFrame) -> bytes:
    """Encode a ``MarkerFrame`` (its ids, residuals, frame number and capture time)."""
    return encode(
        frame.points,
        frame=frame.frame,
        t_capture_us=frame.t_capture_us,
        ids=frame.ids,
        residuals=frame.residuals,
    )
