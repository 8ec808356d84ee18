"""``vststream inspect``: text and --json on the demo and real files, one-line errors with exit 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import shared_data
from vststream.cli import main
from vststream.kinematics import compile, forward
from vststream.template import load_demo

FIXTURES = Path(__file__).parent / "fixtures" / "templates"


def _json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict[str, object]:
    assert main(["inspect", *argv, "--json"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    d = json.loads(out)
    assert isinstance(d, dict)
    return d


def test_demo_json_has_the_contract_fields(capsys: pytest.CaptureFixture[str]) -> None:
    d = _json(capsys, "--demo")
    assert d["name"] == "Demo" and d["layout"] == "nexus2"
    segs = d["segments"]
    assert isinstance(segs, list)
    assert segs[0] == {"name": "Pelvis", "parent": None, "joint": "Free", "joint_name": "World_Pelvis", "dof": 6}
    assert {s["name"]: s["joint"] for s in segs}["LeftTibia"] == "Hinge"
    marks = d["markers"]
    assert isinstance(marks, list) and len(marks) == 39
    assert all(set(m) >= {"name", "segment", "position"} for m in marks)
    params = d["parameters"]
    assert isinstance(params, dict) and params["PelvisHeight"] == 905.0
    sticks = d["sticks"]
    assert isinstance(sticks, list) and ["LASI", "RASI"] in sticks
    assert d["warnings"] == []


def test_json_positions_are_the_segment_frame_of_the_published_pose(capsys: pytest.CaptureFixture[str]) -> None:
    """p + R(q)·position from the JSON equals the world marker of forward kinematics."""
    d = _json(capsys, "--demo")
    skel = compile(load_demo())
    q = np.random.default_rng(5).normal(0.0, 0.3, skel.n_dof)
    poses = forward(skel, q)
    marks = d["markers"]
    assert isinstance(marks, list)
    for i, m in enumerate(marks):
        s = skel.segment_index(m["segment"])
        world = poses.seg2world_t[0, s] + poses.seg2world_R[0, s] @ np.array(m["position"])
        np.testing.assert_allclose(world, poses.markers[0, i], atol=1e-9)


def test_text_output_shows_tree_markers_parameters(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["inspect", "--demo"]) == 0
    out = capsys.readouterr().out
    assert "layout nexus2" in out
    assert "    Thorax  [Ball 3 dof]  5 markers" in out
    assert "LeftTibia  [Hinge 1 dof]" in out
    assert "PelvisHeight" in out and "905" in out
    assert "LASI-RASI" in out
    assert "warnings (0):" in out


def test_real_file_with_stale_values_lists_warnings(capsys: pytest.CaptureFixture[str]) -> None:
    path = shared_data("vst/cadop-pyCGM/59993_Frame_SM.vsk")
    d = _json(capsys, str(path))
    assert d["layout"] == "nexus1"
    warnings = d["warnings"]
    assert isinstance(warnings, list) and any("stores VALUE=0" in w for w in warnings)
    assert len(d["segments"]) == 19  # type: ignore[arg-type]


def test_empty_model_inspects(capsys: pytest.CaptureFixture[str]) -> None:
    d = _json(capsys, str(shared_data("vst/dartsim-dart/empty.vsk")))
    assert d["segments"] == [] and d["layout"] == "empty"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["inspect"], "give a MODEL file"),
        (["inspect", "/nonexistent/x.vsk"], "cannot read"),
        (["inspect", str(FIXTURES / "xxe.vsk")], "entities"),
        (["inspect", "--demo", "x.vsk"], "not both"),
    ],
)
def test_user_errors_exit_2_with_one_line(argv: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err


def test_subprocess_cli() -> None:
    done = subprocess.run([sys.executable, "-m", "vststream", "inspect", "--demo", "--json"], capture_output=True,
                          text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["name"] == "Demo"
    bad = subprocess.run([sys.executable, "-m", "vststream", "inspect", str(FIXTURES / "billion_laughs.vsk")],
                         capture_output=True, text=True, timeout=120, check=False)
    assert bad.returncode == 2
    assert bad.stderr.count("\n") == 1 and "billion_laughs.vsk" in bad.stderr
