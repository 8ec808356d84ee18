"""Left/right marker pairs a subject file places the other way round (vststream.template.symmetry)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import shared_data
from vststream.cli import main
from vststream.template import demo_bytes, load, load_demo
from vststream.template.symmetry import exchanged_pairs, model_pair_warnings
from vststream.wire import vstm
from vststream.wire.recording import encode_header, encode_record

RWRA = b'MARKER="RWRA" SEGMENT="RightRadius" POSITION="WRx -10 -ForearmLength"'
RWRB = b'MARKER="RWRB" SEGMENT="RightRadius" POSITION="-WRx -10 -ForearmLength"'


def _demo_with_right_wrist_exchanged() -> bytes:
    data = demo_bytes()
    assert data.count(RWRA) == 1 and data.count(RWRB) == 1
    return (data.replace(RWRA, b"@A@").replace(RWRB, RWRA.replace(b'"WRx', b'"-WRx'))
            .replace(b"@A@", RWRB.replace(b'"-WRx', b'"WRx')))


def _mirrored(axis: int) -> tuple[dict[str, tuple[float, float, float]], dict[str, str]]:
    """Six left/right pairs on two segment pairs and one middle segment, mirrored about ``axis``."""
    left = {"LA": (30.0, 20.0, -200.0), "LB": (-30.0, 20.0, -200.0), "LC": (0.0, 40.0, -300.0), "LD": (50.0, 90.0, 10.0),
            "LE": (10.0, 60.0, -420.0), "LF": (-140.0, 45.0, 100.0)}
    seg = {"LA": "LeftArm", "LB": "LeftArm", "LC": "LeftLeg", "LD": "Pelvis", "LE": "LeftLeg", "LF": "Pelvis"}
    pos: dict[str, tuple[float, float, float]] = {}
    segment_of: dict[str, str] = {}
    for n, p in left.items():
        f = [1.0, 1.0, 1.0]
        f[axis] = -1.0
        pos[n] = p
        pos["R" + n[1:]] = (p[0] * f[0] + 2.0, p[1] * f[1] - 1.0, p[2] * f[2] + 3.0)  # the subject's own asymmetry
        segment_of[n] = seg[n]
        segment_of["R" + n[1:]] = seg[n].replace("Left", "Right")
    return pos, segment_of


SEGMENTS = ["Pelvis", "LeftArm", "RightArm", "LeftLeg", "RightLeg"]


@pytest.mark.parametrize("axis", [0, 1])
def test_a_mirror_image_model_has_no_exchanged_pair(axis: int) -> None:
    pos, seg = _mirrored(axis)
    assert exchanged_pairs(pos, seg, SEGMENTS) == []


@pytest.mark.parametrize("axis", [0, 1])
def test_an_exchanged_pair_is_named_in_order(axis: int) -> None:
    pos, seg = _mirrored(axis)
    pos["RA"], pos["RB"] = pos["RB"], pos["RA"]
    found = exchanged_pairs(pos, seg, SEGMENTS)
    assert [f[:4] for f in found] == [("LA", "LB", "RA", "RB")]
    placed, swapped = found[0][4:]
    assert swapped < 15.0 < placed


def test_no_mirror_plane_no_verdict() -> None:
    """Pairs that agree on no mirror plane (two of them at most) are not judged."""
    pos, seg = _mirrored(1)
    for n in ("RC", "RD", "RE"):
        pos[n] = (pos[n][0] + 80.0, pos[n][1], pos[n][2])
    pos["RA"], pos["RB"] = pos["RB"], pos["RA"]
    assert exchanged_pairs(pos, seg, SEGMENTS) == []


def test_markers_on_different_segments_are_not_a_pair() -> None:
    pos, seg = _mirrored(1)
    pos["RA"], pos["RB"] = pos["RB"], pos["RA"]
    seg["LB"], seg["RB"] = "LeftLeg", "RightLeg"  # B on the legs: two segments' markers are never a pair
    assert exchanged_pairs(pos, seg, SEGMENTS) == []


def test_the_demo_has_none_and_its_exchanged_variant_one(tmp_path: Path) -> None:
    assert model_pair_warnings(load_demo()) == []
    assert not any("exchanged" in w for w in load_demo().warnings)
    path = tmp_path / "swapped.vst"
    path.write_bytes(_demo_with_right_wrist_exchanged())
    model = load(path)
    msgs = [w for w in model.warnings if "exchanged" in w]
    assert len(msgs) == 1, model.warnings
    assert msgs[0].startswith("line ")
    assert "'RWRA' and 'RWRB' (segment 'RightRadius')" in msgs[0] and "'LWRB' and 'LWRA'" in msgs[0]


def test_process_says_it_once(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``vststream process`` with such a model prints the pair once, on stderr, and still runs."""
    from vststream.frames import MarkerFrame
    from vststream.kinematics import compile as compile_model
    from vststream.kinematics import forward

    model = tmp_path / "swapped.vst"
    model.write_bytes(_demo_with_right_wrist_exchanged())
    skel = compile_model(load(model))
    rng = np.random.default_rng(5)
    t0 = 1_765_000_000_000_000
    blobs = [encode_header(t0)]
    x0 = forward(skel, skel.zero_state()).markers[0]
    for i in range(12):
        mf = MarkerFrame.create(x0 + rng.normal(0, 1.0, x0.shape), frame=i, t_capture_us=t0 + i * 4167)
        blobs.append(encode_record(vstm.encode_frame(mf)))
    rec = tmp_path / "take.vstm"
    rec.write_bytes(b"".join(blobs))
    out = tmp_path / "out.jsonl"
    assert main(["process", "--model", str(model), "--input", str(rec), "--output", str(out)]) == 0
    err = capsys.readouterr().err
    assert err.count("may be exchanged") == 1, err
    assert len(out.read_text().splitlines()) == 12


def test_real_files_only_sample_has_one() -> None:
    """Of every real VST/VSK, only Sample_SM.vsk places a pair the other way: its right wrist bar
    (docs/labeling-real.md)."""
    files = sorted(shared_data("vst").glob("*/*.vs[kt]"))
    assert len(files) >= 10
    found = {}
    for f in files:
        msgs = [w for w in load(f).warnings if "may be exchanged" in w]
        if msgs:
            found[f.name] = msgs
    assert list(found) == ["Sample_SM.vsk"], found
    assert len(found["Sample_SM.vsk"]) == 1 and "'RWRA' and 'RWRB'" in found["Sample_SM.vsk"][0]


def test_serve_logs_it_once_a_model(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    from vststream.daemon import load_subjects

    path = tmp_path / "swapped.vst"
    path.write_bytes(_demo_with_right_wrist_exchanged())
    with caplog.at_level(logging.WARNING, logger="vststream.daemon"):
        subjects = load_subjects([str(path), "demo"])
    assert len(subjects) == 2
    msgs = [r.getMessage() for r in caplog.records if "may be exchanged" in r.getMessage()]
    assert len(msgs) == 1 and str(path) in msgs[0]
