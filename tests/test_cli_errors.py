"""User mistakes on the command line: one clear line naming what and where, exit 2, no traceback."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.e2e.helpers import free_port
from vststream.cli import main
from vststream.daemon import load_subjects
from vststream.template import load_spec


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["serve", "--no-ws", "--source", "udp://[::1"], "malformed"),
        (["serve", "--no-ws", "--source", "udp://127.0.0.1:99999"], "Port out of range"),
        (["serve", "--no-ws", "--udp-out", "127.0.0.1:0"], "port 0 is not a destination"),
        (["listen", "udp://127.0.0.1:99999"], "Port out of range"),
        (["watch", "http://example.invalid", "--duration", "1"], "not a WebSocket URL"),
        (["watch", "ws://[::1", "--duration", "1"], "not a WebSocket URL"),
        (["config", "--show", "--source", "sim://?noise=abc"], "noise='abc' is not a number"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert err.count("\n") == 1, err


def test_watch_without_a_server_says_so(capsys: pytest.CaptureFixture[str]) -> None:
    port = free_port()  # nothing listens there
    assert main(["watch", f"ws://127.0.0.1:{port}", "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert "cannot connect" in err and "vststream serve" in err and "Traceback" not in err


def test_several_config_problems_each_on_its_own_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text('sources = ["udp://:99999", "sim://?noise=abc"]\n[udp]\ntargets = ["127.0.0.1:0"]\n')
    assert main(["config", "--show", "--config", str(cfg)]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert lines[0].endswith("3 configuration errors:")
    assert any("sources[0]" in x for x in lines) and any("sources[1]" in x for x in lines)
    assert any("udp.targets" in x for x in lines)


def test_demo_is_a_model_name_everywhere_and_twice_gives_two_subjects() -> None:
    assert load_spec("demo").name == load_spec("Demo").name
    subjects = load_subjects(["demo", "demo"])
    assert [s.name for s in subjects] == ["Demo", "Demo2"]
    assert [s.skeleton.name for s in subjects] == ["Demo", "Demo2"]
