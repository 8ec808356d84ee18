"""Serial COBS + CRC-32 framing: round trips, resync after noise, bounded buffer."""

from __future__ import annotations

import random
import zlib

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from vststream.wire import serial_stream as ss
from vststream.wire import vstm


def _msg(i: int, n: int = 5) -> bytes:
    return vstm.encode(np.full((n, 3), float(i)), frame=i, t_capture_us=1000 * i)


@given(st.binary(max_size=2000))
def test_cobs_round_trip_and_no_zero(data: bytes) -> None:
    enc = ss.cobs_encode(data)
    assert b"\x00" not in enc
    assert ss.cobs_decode(enc) == data
    assert len(enc) <= len(data) + len(data) // 254 + 1


@given(st.lists(st.binary(min_size=1, max_size=600), max_size=8), st.integers(1, 97))
def test_messages_round_trip_in_any_chunking(msgs: list[bytes], chunk: int) -> None:
    stream = b"".join(ss.encode_serial(m) for m in msgs)
    dec = ss.SerialFrameDecoder()
    out: list[bytes] = []
    for i in range(0, len(stream), chunk):
        out += dec.feed(stream[i : i + chunk])
    assert out == msgs
    assert dec.counters.resyncs == 0 and dec.buffered == 0


@settings(max_examples=200)
@given(st.binary(max_size=5000), st.integers(1, 4))
def test_random_bytes_never_raise_stay_bounded_and_resync(noise: bytes, k: int) -> None:
    dec = ss.SerialFrameDecoder(max_buffer=1024)
    dec.feed(noise)
    assert dec.buffered <= 1024
    # after noise, one 0x00 ends whatever was pending; then good frames come through
    good = [_msg(i) for i in range(k)]
    out = dec.feed(b"\x00" + b"".join(ss.encode_serial(m) for m in good))
    assert out[-k:] == good
    assert dec.buffered == 0


def test_line_noise_between_frames_is_counted_and_next_frame_arrives() -> None:
    rng = random.Random(3)
    dec = ss.SerialFrameDecoder()
    out: list[bytes] = []
    for i in range(50):
        out += dec.feed(ss.encode_serial(_msg(i)))
        out += dec.feed(bytes(rng.randrange(1, 256) for _ in range(rng.randrange(1, 40))) + b"\x00")
    assert out == [_msg(i) for i in range(50)]
    assert dec.counters.resyncs == 50
    assert dec.counters.corrupt_bytes > 50


def test_bytes_lost_mid_frame_drop_that_frame_only() -> None:
    frames = [ss.encode_serial(_msg(i)) for i in range(10)]
    frames[4] = frames[4][:30] + frames[4][45:]  # 15 bytes lost in the middle of frame 4
    dec = ss.SerialFrameDecoder()
    out = dec.feed(b"".join(frames))
    assert [vstm.decode(m).frame for m in out] == [0, 1, 2, 3, 5, 6, 7, 8, 9]  # type: ignore[union-attr]
    assert dec.counters.resyncs == 1


def test_wrong_crc_is_counted() -> None:
    m = _msg(1)
    bad_crc = (zlib.crc32(m) ^ 1).to_bytes(4, "little")
    stream = ss.cobs_encode(m + bad_crc) + b"\x00" + ss.encode_serial(_msg(2))
    dec = ss.SerialFrameDecoder()
    out = dec.feed(stream)
    assert out == [_msg(2)]
    assert dec.counters.crc_errors == 1 and dec.counters.resyncs == 1


def test_broken_cobs_block_is_counted() -> None:
    # a code byte pointing past the terminator
    stream = bytes([0x40, 1, 2, 3]) + b"\x00" + ss.encode_serial(_msg(2))
    dec = ss.SerialFrameDecoder()
    assert dec.feed(stream) == [_msg(2)]
    assert dec.counters.cobs_errors == 1


def test_baud_mismatch_garbles_every_frame_then_recovers() -> None:
    # a receiver at the wrong baud sees bytes with wrong bit timing: model it as bit-shifted bytes
    rng = np.random.default_rng(0)
    stream = b"".join(ss.encode_serial(_msg(i, 40)) for i in range(30))
    garbled = bytes(
        (
            (np.frombuffer(stream, np.uint8).astype(np.uint16) * 3 + rng.integers(0, 2, len(stream))) & 0xFF
        ).astype(np.uint8)
    )
    dec = ss.SerialFrameDecoder()
    assert dec.feed(garbled) == []
    assert dec.counters.resyncs > 0 and dec.buffered <= ss.MAX_BUFFER_BYTES
    good = dec.feed(b"\x00" + ss.encode_serial(_msg(99)))
    assert good == [_msg(99)]


def test_unterminated_run_is_bounded_then_skipped_to_next_zero() -> None:
    dec = ss.SerialFrameDecoder(max_buffer=500)
    dec.feed(b"\x01" * 400)
    assert dec.buffered == 400
    dec.feed(b"\x01" * 400)
    assert dec.buffered == 0 and dec.counters.oversize == 1
    dec.feed(b"\x02" * 1000)  # still skipping: held nothing
    assert dec.buffered == 0
    assert dec.feed(b"\x00" + ss.encode_serial(_msg(3))) == [_msg(3)]


def test_largest_message_fits_the_bound() -> None:
    big = vstm.encode(np.ones((4000, 3)), frame=1)
    enc = ss.encode_serial(big)
    assert len(enc) - 1 <= ss.MAX_ENCODED_BYTES
    dec = ss.SerialFrameDecoder()
    assert dec.feed(enc) == [big]
