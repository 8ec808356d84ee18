"""`vststream sources` and `vststream probe`, run through the real CLI."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest

from tests.test_sources_contract import EMIT, stop
from vststream.cli import main
from vststream.wire import recording, vstm


def test_sources_lists_url_forms(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sources"]) == 0
    out = capsys.readouterr().out
    for form in (
        "udp://HOST:PORT",
        "serial:///dev/ttyUSB0?baud=921600",
        "can://slcan//dev/ttyACM0",
        "can://virtual/ch0",
        "file:///path/trial.c3d",
        "file:///path/take.vstm",
    ):
        assert form in out


def test_probe_a_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "take.vstm"
    with recording.RecordingWriter(p, 0) as w:
        for i in range(50):
            w.write(vstm.encode([[1.0, 2.0, 3.0]] * 7, frame=i, t_capture_us=1_000_000 + 1000 * i))
        w.write(b"garbage")
    assert main(["probe", f"file://{p}?fast=1", "--seconds", "5", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "points/frame 7.0" in out
    assert "corrupt 7 B / 1 msgs" in out
    assert "the source ended" in out
    assert "last frame 49" in out


def test_probe_udp_with_the_emitter_in_another_process(capsys: pytest.CaptureFixture[str]) -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    proc = subprocess.Popen(
        [
            sys.executable,
            str(EMIT),
            "--transport",
            "udp",
            "--to",
            f"127.0.0.1:{port}",
            "--scenario",
            "synthetic",
            "--points",
            "12",
            "--rate",
            "200",
            "--frames",
            "0",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert main(["probe", f"udp://127.0.0.1:{port}", "--seconds", "2.5"]) == 0
    finally:
        stop(proc)
    out = capsys.readouterr().out
    assert "points/frame 12.0" in out
    assert "summary:" in out and "frames/s" in out


def test_probe_bad_url_is_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["probe", "nosuch://x", "--seconds", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown source scheme 'nosuch'" in err[0]
