"""The worked hex examples of docs/protocols.md, read out of the page and decoded."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from vststream.frames import NO_ID
from vststream.wire import can_frames, recording, serial_stream, vstm

DOC = Path(__file__).resolve().parent.parent / "docs" / "protocols.md"


def examples() -> dict[str, str]:
    text = DOC.read_text(encoding="utf-8")
    found = dict(re.findall(r"<!-- example: ([\w-]+) -->\s*```text\n(.*?)```", text, flags=re.S))
    assert found, "no worked examples found in docs/protocols.md"
    return found


def hex_bytes(block: str) -> bytes:
    return bytes.fromhex(" ".join(block.split()))


def test_vstm_example() -> None:
    d = vstm.decode(hex_bytes(examples()["vstm"]))
    assert isinstance(d, vstm.Decoded)
    assert d.frame == 1234 and d.t_capture_us == 1_765_000_000_000_000
    assert d.ids is not None and d.ids.tolist() == [7, NO_ID]
    np.testing.assert_array_equal(d.points, [[100.5, -20.25, 1000.0], [0.0, 1.5, 2000.0]])
    assert d.residuals[0] == pytest.approx(0.25) and np.isnan(d.residuals[1])


@pytest.mark.parametrize(
    ("name", "frame", "points"),
    [("serial-empty", 1, np.zeros((0, 3))), ("serial-one-point", 2, [[1.0, 2.0, 3.0]])],
)
def test_serial_examples(name: str, frame: int, points: object) -> None:
    dec = serial_stream.SerialFrameDecoder()
    msgs = dec.feed(hex_bytes(examples()[name]))
    assert len(msgs) == 1 and dec.counters.resyncs == 0
    d = vstm.decode(msgs[0])
    assert isinstance(d, vstm.Decoded) and d.frame == frame and d.t_capture_us == 0
    np.testing.assert_array_equal(d.points, np.asarray(points, dtype=float).reshape(-1, 3))


def test_can_example() -> None:
    asm = can_frames.CanFrameAssembler()
    out = []
    for line in examples()["can"].strip().splitlines():
        aid, *data = line.split()
        out += asm.feed(int(aid, 16), bytes.fromhex("".join(data)), True)
    assert len(out) == 1
    f = out[0]
    assert f.frame == 70_001 and f.t_capture_us == 1_765_000_000_000_000 and f.ids is None
    np.testing.assert_allclose(f.points, [[1234.55, -9876.5, 0.05]], atol=1e-9)


def test_recording_example() -> None:
    r = recording.RecordingReader()
    msgs = r.feed(hex_bytes(examples()["vstm-recording"]))
    assert r.start_us == 1_765_000_000_000_000 and r.truncated_bytes == 0
    assert len(msgs) == 1
    d = vstm.decode(msgs[0])
    assert isinstance(d, vstm.Decoded) and d.frame == 1 and d.points.shape == (0, 3)


def test_documented_serial_bound_matches_the_code() -> None:
    text = DOC.read_text(encoding="utf-8")
    m = re.search(r"`MAX_BUFFER_BYTES` = ([\d ]+)\*\*", text)
    assert m is not None
    assert int(m.group(1).replace(" ", "")) == serial_stream.MAX_BUFFER_BYTES
