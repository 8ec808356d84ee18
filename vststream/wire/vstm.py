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
import struct
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vststream.frames import MAX_POINTS, NO_ID, FloatArray, IntArray, MarkerFrame
from vststream.jit import njit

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

#: One point on the wire, as a numpy structured dtype (what encode fills).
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
    # the points as two views of the same bytes: 16-bit words (id, residual at words 0, 1 of each
    # point's 8) and 32-bit floats (x y z at floats 1..3 of each point's 4); one compiled pass
    # reads them (a dozen small numpy calls did, ~8 µs warm and ~60 µs after an idle gap)
    words = np.frombuffer(data, dtype="<u2", count=8 * n, offset=HEADER_SIZE).reshape(n, 8)
    floats = np.frombuffer(data, dtype="<f4", count=4 * n, offset=HEADER_SIZE).reshape(n, 4)
    with_ids = bool(flags & FLAG_IDS)
    xyz, residuals, ids, invalid = nb_decode_points(words, floats, with_ids)
    return Decoded(
        frame=int(frame),
        t_capture_us=int(t_capture_us),
        points=xyz,
        ids=ids if with_ids else None,
        residuals=residuals,
        invalid_points=int(invalid),
    )


@njit
def nb_decode_points(
    words: npt.NDArray[np.uint16], floats: npt.NDArray[np.float32], with_ids: bool
) -> tuple[FloatArray, FloatArray, IntArray, int]:
    """The points with three finite coordinates: xyz (K, 3) float64 mm, residuals (K,) mm (NaN =
    unknown), ids (K,) (empty without ids), and how many points were dropped."""
    n = floats.shape[0]
    keep = 0
    for i in range(n):
        if np.isfinite(floats[i, 1]) and np.isfinite(floats[i, 2]) and np.isfinite(floats[i, 3]):
            keep += 1
    xyz = np.empty((keep, 3))
    res = np.empty(keep)
    ids = np.empty(keep if with_ids else 0, dtype=np.int64)
    k = 0
    for i in range(n):
        x = floats[i, 1]
        y = floats[i, 2]
        z = floats[i, 3]
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
            continue
        xyz[k, 0] = x
        xyz[k, 1] = y
        xyz[k, 2] = z
        r = words[i, 1]
        res[k] = np.nan if r == NO_RESIDUAL else r * RESIDUAL_UNIT_MM
        if with_ids:
            ids[k] = words[i, 0]
        k += 1
    return xyz, res, ids, n - keep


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
