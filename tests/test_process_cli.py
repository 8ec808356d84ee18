"""``vststream process`` on real C3D trials and on a .vstm recording: schema, summary, report."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import orjson
import pytest

from tests.conftest import shared_data
from vststream.cli import main
from vststream.frames import MarkerFrame
from vststream.kinematics import forward
from vststream.labeling.boot import _rot_about, move_root
from vststream.wire import vstm
from vststream.wire.recording import encode_header, encode_record


def _check_schema(lines: list[dict], markers: tuple[str, ...] | None = None) -> None:
    assert lines
    for msg in lines:
        assert msg["type"] == "frame"
        assert isinstance(msg["frame"], int) and isinstance(msg["t_capture_us"], int)
        assert "label" in msg["latency_us"] and "solve" in msg["latency_us"]
        assert isinstance(msg["unlabeled"], list)
        for sub in msg["subjects"]:
            assert 0.0 <= sub["quality"] <= 1.0
            for seg in sub["segments"].values():
                assert len(seg["p"]) == 3 and len(seg["q"]) == 4 and isinstance(seg["occluded"], bool)
                assert abs(np.linalg.norm(seg["q"]) - 1.0) < 1e-6
            if markers is not None:
                assert tuple(sub["markers"]) == markers
            for v in sub["markers"].values():
                assert v is None or len(v) == 3


def test_process_unlabeled_static_trial_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    vsk = shared_data("vst/cadop-pyCGM/Sample_SM.vsk")
    c3d = shared_data("c3d/cadop-pyCGM/Sample_Static.c3d")
    out = tmp_path / "out.jsonl"
    rc = main(["process", "--model", str(vsk), "--input", str(c3d), "--unlabeled", "--report", "--frames", "0:40",
               "--output", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "frames: 40" in text and "solve: mean" in text and "residual RMS" in text
    assert "occluded-segment frames" in text and "labeling vs file labels: correct" in text
    # the per-marker line adds up to the summary's wrong and missed percentages
    summary = next(x for x in text.splitlines() if x.startswith("labeling vs file labels"))
    nums = summary.replace(",", " ").replace(";", " ").split()
    wrong_pct = float(nums[nums.index("wrong") + 1])
    missed_pct = float(nums[nums.index("missed") + 1])
    visible = int(nums[nums.index("of") + 1])
    per = next(x for x in text.splitlines() if x.startswith("labeling per marker"))
    if "every visible marker correct" in per:
        assert wrong_pct == 0.0 and missed_pct == 0.0
    else:
        items = per.split(": ", 1)[1].split(", ")
        w = sum(int(it.split()[2]) for it in items)
        m = sum(int(it.split()[4]) for it in items)
        assert abs(100.0 * w / visible - wrong_pct) < 0.006 and abs(100.0 * m / visible - missed_pct) < 0.006
    lines = [orjson.loads(x) for x in out.read_text().splitlines()]
    assert len(lines) == 40
    from vststream.kinematics import compile as compile_model
    from vststream.template import load

    skel = compile_model(load(vsk))
    _check_schema(lines, skel.marker_names)
    # the file's *N reconstructions are ghosts: some frame must publish unlabeled points
    assert any(msg["unlabeled"] for msg in lines)


def test_process_labeled_c3d_and_absent_markers(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    c3d = shared_data("c3d/cadop-pyCGM/RoboStatic.c3d")
    vsk = shared_data("vst/cadop-pyCGM/RoboSM.vsk")
    out = tmp_path / "labeled.jsonl"
    assert main(["process", "--model", str(vsk), "--input", str(c3d), "--frames", "0:20", "--output", str(out)]) == 0
    lines = [orjson.loads(x) for x in out.read_text().splitlines()]
    _check_schema(lines)
    # with ids, the labels are the file's: RASI's published point is the file's RASI
    from vststream.sources.c3d import read_c3d

    trial = read_c3d(c3d)
    j = trial.labels.index("RASI")
    got = lines[5]["subjects"][0]["markers"]["RASI"]
    assert got is not None and np.allclose(got, trial.points[5, j], atol=1e-6)
    capsys.readouterr()
    # a model whose markers are absent: said once, still runs
    from vststream.template import demo_bytes

    demo = tmp_path / "demo.vst"
    demo.write_bytes(demo_bytes())
    out2 = tmp_path / "demo.jsonl"
    assert main(["process", "--model", str(demo), "--input", str(c3d), "--frames", "0:5", "--output", str(out2)]) == 0
    err = capsys.readouterr().err
    assert err.count("are not in the input") == 1
    assert len(out2.read_text().splitlines()) == 5


def test_process_vstm_two_subjects(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A .vstm recording of two unlabeled subjects: same model twice, each point claimed once."""
    from vststream.kinematics import compile as compile_model
    from vststream.template import demo_bytes, load_demo

    skel = compile_model(load_demo())
    m = skel.n_markers
    rng = np.random.default_rng(3)
    rec = tmp_path / "two.vstm"
    blobs = [encode_header(1_765_000_000_000_000)]
    qa = move_root(skel, skel.zero_state(), _rot_about(2, 0.3), np.array([-700.0, 0, 0]))
    qb = move_root(skel, skel.zero_state(), _rot_about(2, 2.5), np.array([900.0, 200.0, 0]))
    n = 60
    for i in range(n):
        x = np.vstack([forward(skel, qa).markers[0], forward(skel, qb).markers[0]]) + rng.normal(0, 1.0, (2 * m, 3))
        x = x[rng.permutation(2 * m)]
        mf = MarkerFrame.create(x, frame=i, t_capture_us=1_765_000_000_000_000 + i * 4167)
        blobs.append(encode_record(vstm.encode_frame(mf)))
    rec.write_bytes(b"".join(blobs))
    model = tmp_path / "demo.vst"
    model.write_bytes(demo_bytes())
    out = tmp_path / "two.jsonl"
    assert main(["process", "--model", str(model), "--model", str(model), "--input", str(rec), "--output", str(out)]) == 0
    lines = [orjson.loads(x) for x in out.read_text().splitlines()]
    assert len(lines) == n
    _check_schema(lines, skel.marker_names)
    names = [s["name"] for s in lines[0]["subjects"]]
    assert len(names) == 2 and len(set(names)) == 2
    last = lines[-1]
    claimed = [tuple(np.round(v, 3)) for sub in last["subjects"] for v in sub["markers"].values() if v is not None]
    assert len(claimed) == len(set(claimed)), "a point was claimed by two subjects"
    assert len(claimed) >= 0.95 * 2 * m
    assert all(sub["quality"] > 0.5 for sub in last["subjects"])
    assert "frames: 60" in capsys.readouterr().out


def test_process_user_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nope.c3d"
    assert main(["process", "--model", str(tmp_path / "x.vsk"), "--input", str(missing), "--output", "-"]) == 2
    (tmp_path / "x.txt").write_text("x")
    from vststream.template import demo_bytes

    (tmp_path / "d.vst").write_bytes(demo_bytes())
    assert main(["process", "--model", str(tmp_path / "d.vst"), "--input", str(tmp_path / "x.txt"), "--output", "-"]) == 2
    err = capsys.readouterr().err
    assert "error" in err
