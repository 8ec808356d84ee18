"""`.vstm` recordings: round trip, truncated last record, bad magic, random bytes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from vststream.wire import recording as rec
from vststream.wire import vstm


def _msgs(k: int) -> list[bytes]:
    return [vstm.encode(np.full((i % 7, 3), float(i)), frame=i, t_capture_us=10 * i) for i in range(k)]


def test_file_round_trip(tmp_path: Path) -> None:
    p = tmp_path / "take.vstm"
    with rec.RecordingWriter(p, start_us=123) as w:
        for m in _msgs(20):
            w.write(m)
    assert rec.read_header(p) == 123
    assert list(rec.iter_recording(p, chunk_size=17)) == _msgs(20)


def test_truncated_last_record_is_ignored(tmp_path: Path) -> None:
    p = tmp_path / "crash.vstm"
    data = rec.encode_header(5) + b"".join(rec.encode_record(m) for m in _msgs(5))
    p.write_bytes(data[:-3])
    assert list(rec.iter_recording(p)) == _msgs(4)
    r = rec.RecordingReader()
    assert r.feed(data[:-3]) == _msgs(4)
    assert r.truncated_bytes == len(rec.encode_record(_msgs(5)[-1])) - 3


def test_bad_magic_is_an_error(tmp_path: Path) -> None:
    p = tmp_path / "x.vstm"
    p.write_bytes(b"NOTAVSTM" + bytes(8))
    with pytest.raises(rec.RecordingFormatError):
        list(rec.iter_recording(p))
    with pytest.raises(rec.RecordingFormatError):
        rec.RecordingReader().feed(b"XY")


def test_oversized_length_stops_reading() -> None:
    r = rec.RecordingReader()
    data = rec.encode_header(0) + rec.encode_record(_msgs(2)[1]) + (10**6).to_bytes(4, "little") + bytes(100)
    assert r.feed(data) == [_msgs(2)[1]]
    assert r.corrupt and r.truncated_bytes == 0
    assert r.feed(rec.encode_record(_msgs(1)[0])) == []


@given(st.binary(max_size=3000), st.integers(1, 50))
def test_random_record_bytes_never_raise_and_stay_bounded(body: bytes, chunk: int) -> None:
    r = rec.RecordingReader()
    data = rec.encode_header(0) + body
    for i in range(0, len(data), chunk):
        for m in r.feed(data[i : i + chunk]):
            assert len(m) <= rec.MAX_RECORD_BYTES
        assert r.truncated_bytes <= rec.MAX_RECORD_BYTES + 4
