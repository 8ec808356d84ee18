"""VSTM v1: round trips, rejections, NaN points, random bytes."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from vststream.frames import MAX_POINTS, NO_ID
from vststream.wire import vstm

finite_f32 = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, width=32)


@st.composite
def frames(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, int, int]:
    n = draw(st.integers(0, 60))
    pts = draw(hnp.arrays(np.float32, (n, 3), elements=finite_f32)).astype(np.float64)
    ids = draw(st.none() | hnp.arrays(np.int64, (n,), elements=st.integers(0, NO_ID)))
    res = draw(hnp.arrays(np.float64, (n,), elements=st.sampled_from([np.nan, 0.0, 0.01, 1.5, 655.34])))
    frame = draw(st.integers(0, 2**32 - 1))
    t = draw(st.integers(0, 2**64 - 1))
    return pts, ids, res, frame, t


#: decode runs a compiled kernel: its first call in a process loads it (hundreds of ms), which is
#: not what these tests time
JIT = settings(deadline=None)


@JIT
@given(frames())
def test_random_frames_round_trip(f: tuple[np.ndarray, np.ndarray | None, np.ndarray, int, int]) -> None:
    pts, ids, res, frame, t = f
    msg = vstm.encode(pts, frame=frame, t_capture_us=t, ids=ids, residuals=res)
    assert len(msg) == 20 + 16 * len(pts)
    d = vstm.decode(msg)
    assert isinstance(d, vstm.Decoded)
    assert d.frame == frame and d.t_capture_us == t and d.invalid_points == 0
    np.testing.assert_array_equal(d.points, pts)
    if ids is None:
        assert d.ids is None
    else:
        assert d.ids is not None
        np.testing.assert_array_equal(d.ids, ids)
    np.testing.assert_allclose(d.residuals, res, atol=0.005)
    assert np.array_equal(np.isnan(d.residuals), np.isnan(res))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_never_raise(data: bytes) -> None:
    out = vstm.decode(data)
    assert isinstance(out, vstm.Decoded | vstm.Rejected)


@JIT
@given(st.binary(min_size=0, max_size=100))
def test_random_bytes_behind_a_valid_header_are_judged_by_length(tail: bytes) -> None:
    n = len(tail) // 16
    msg = struct.pack("<4sBBHIQ", b"VSTM", 1, 0, n, 7, 0) + tail
    out = vstm.decode(msg)
    if len(tail) % 16:
        assert isinstance(out, vstm.Rejected) and out.reason is vstm.Reject.BAD_LENGTH
    else:
        assert isinstance(out, vstm.Decoded)
        assert out.points.shape[0] + out.invalid_points == n
        assert np.isfinite(out.points).all()


@JIT
@given(st.binary(min_size=0, max_size=16 * 12).filter(lambda b: len(b) % 16 == 0), st.booleans())
def test_any_point_bytes_decode_as_the_layout_says(tail: bytes, with_ids: bool) -> None:
    """Every bit pattern, NaN and infinite coordinates and unknown residuals included, reads as the
    layout in PROTOCOLS.md section 1 (unpacked here with struct, point by point)."""
    n = len(tail) // 16
    out = vstm.decode(struct.pack("<4sBBHIQ", b"VSTM", 1, int(with_ids), n, 7, 9) + tail)
    assert isinstance(out, vstm.Decoded)
    rows = [struct.unpack_from("<HHfff", tail, 16 * i) for i in range(n)]
    kept = [r for r in rows if all(np.isfinite(r[2:]))]
    assert out.invalid_points == n - len(kept)
    assert out.points.flags.c_contiguous and out.points.dtype == np.float64
    np.testing.assert_array_equal(out.points, np.array([r[2:] for r in kept], dtype=np.float64).reshape(-1, 3))
    want_res = np.array([np.nan if r[1] == 0xFFFF else r[1] * 0.01 for r in kept], dtype=np.float64)
    np.testing.assert_array_equal(out.residuals, want_res)
    if with_ids:
        assert out.ids is not None and out.ids.dtype == np.int64
        np.testing.assert_array_equal(out.ids, [r[0] for r in kept])
    else:
        assert out.ids is None


def _good(n: int = 3) -> bytes:
    return vstm.encode(np.arange(3 * n, dtype=float).reshape(n, 3), frame=5, t_capture_us=1000)


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda m: m[:19], vstm.Reject.TOO_SHORT),
        (lambda m: m[:-1], vstm.Reject.BAD_LENGTH),
        (lambda m: m + b"\x00" * 16, vstm.Reject.BAD_LENGTH),
        (lambda m: b"VSTN" + m[4:], vstm.Reject.BAD_MAGIC),
        (lambda m: m[:4] + b"\x02" + m[5:], vstm.Reject.BAD_VERSION),
        (lambda m: m[:6] + struct.pack("<H", MAX_POINTS + 1) + m[8:], vstm.Reject.TOO_MANY_POINTS),
    ],
    ids=["truncated-header", "truncated", "oversized", "magic", "version", "too-many-points"],
)
def test_bad_messages_are_rejected_whole(mutate: object, reason: vstm.Reject) -> None:
    msg = mutate(_good())  # type: ignore[operator]
    out = vstm.decode(msg)
    assert isinstance(out, vstm.Rejected)
    assert out.reason is reason
    assert out.n_bytes == len(msg)


def test_nan_points_are_dropped_and_counted() -> None:
    pts = np.array([[1.0, 2.0, 3.0], [np.nan, 0, 0], [4.0, np.inf, 6.0], [7.0, 8.0, 9.0]])
    d = vstm.decode(vstm.encode(pts, frame=1, ids=[10, 11, 12, 13]))
    assert isinstance(d, vstm.Decoded)
    assert d.invalid_points == 2
    np.testing.assert_array_equal(d.points, pts[[0, 3]])
    assert d.ids is not None and d.ids.tolist() == [10, 13]


def test_max_points_fits_and_frame_wraps() -> None:
    pts = np.zeros((MAX_POINTS, 3))
    msg = vstm.encode(pts, frame=2**32 + 5)
    assert len(msg) == vstm.MAX_MESSAGE_BYTES
    d = vstm.decode(msg)
    assert isinstance(d, vstm.Decoded) and d.frame == 5 and d.points.shape == (MAX_POINTS, 3)
    with pytest.raises(ValueError, match="over the VSTM limit"):
        vstm.encode(np.zeros((MAX_POINTS + 1, 3)), frame=0)


def test_unknown_flag_bits_are_ignored_and_ids_flag_honoured() -> None:
    msg = bytearray(_good())
    msg[5] = 0x80
    d = vstm.decode(bytes(msg))
    assert isinstance(d, vstm.Decoded) and d.ids is None
    msg[5] = 0x81
    d = vstm.decode(bytes(msg))
    assert isinstance(d, vstm.Decoded) and d.ids is not None and (d.ids == NO_ID).all()


def test_to_marker_frame() -> None:
    d = vstm.decode(_good())
    assert isinstance(d, vstm.Decoded)
    f = d.to_marker_frame(t_receive_us=42, source_id="udp://x")
    assert f.frame == 5 and f.t_capture_us == 1000 and f.t_receive_us == 42 and f.n == 3
    assert vstm.encode_frame(f) == _good()


def test_bytes_bytearray_and_unaligned_views_decode_alike() -> None:
    """The point views may be read-only (bytes) or writable, aligned or not (a memoryview into a
    larger buffer at an odd offset): every one decodes to the same frame."""
    pts = np.array([[1.5, -2.25, 3.0], [np.nan, 0.0, 0.0], [1e5, -1e5, 7.125]])
    msg = vstm.encode(pts, frame=9, t_capture_us=11, ids=[3, 4, 5], residuals=[0.5, np.nan, np.nan])
    outs = [vstm.decode(x) for x in (msg, bytearray(msg), memoryview(b"x" + msg)[1:], memoryview(bytearray(b"abc" + msg))[3:])]
    for d in outs:
        assert isinstance(d, vstm.Decoded) and d.frame == 9 and d.invalid_points == 1
        np.testing.assert_array_equal(d.points, pts[[0, 2]])
        assert d.ids is not None
        np.testing.assert_array_equal(d.ids, [3, 5])
        np.testing.assert_array_equal(d.residuals, [0.5, np.nan])
