"""The emitter: the slcan emulator against python-can's own slcan interface, recordings, truth files."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from tests.test_sources_contract import emit
from vststream.wire import can_frames, recording, vstm


def test_slcan_emulator_answers_python_can() -> None:
    import can
    from slcan_emulator import SlcanEmulator  # type: ignore[import-not-found]

    emu = SlcanEmulator.on_new_pty()
    emu.start()
    try:
        bus = can.Bus(interface="slcan", channel=emu.device, bitrate=1_000_000, sleep_after_open=0)
        try:
            assert emu.wait_open(5.0)
            assert bus.get_version(2.0) == (10, 13)
            assert bus.get_serial_number(2.0) == "VST1"
            aid, data = can_frames.encode_can([[1.0, 2.0, 3.0]], frame=9)[2]
            emu.send(aid, data)
            msg = None
            deadline = time.monotonic() + 5.0
            while msg is None and time.monotonic() < deadline:
                msg = bus.recv(0.5)
            assert msg is not None
            assert msg.arbitration_id == aid and bytes(msg.data) == data and msg.is_extended_id
            bus.send(can.Message(arbitration_id=0x10, data=b"\x01", is_extended_id=False))
        finally:
            bus.shutdown()
        deadline = time.monotonic() + 5.0
        while emu.is_open.is_set() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not emu.is_open.is_set()
        assert "S8" in emu.commands and "O" in emu.commands and emu.commands[-1] == "C"
        assert any(c.startswith("t010") for c in emu.commands)
        assert emu.reply("Q") == b"\x07"
    finally:
        emu.close()


def test_record_with_truth_and_a_swapped_frame_source(tmp_path: Path) -> None:
    take, truth = tmp_path / "take.vstm", tmp_path / "truth.jsonl"

    def source(i: int) -> object:
        return emit.EmitFrame(
            points=np.full((3, 3), float(i)),
            frame=1000 + i,
            t_capture_us=5_000 + i,
            ids=np.array([1, 2, 3]),
            truth={"labels": ["A", "B", "C"]},
        )

    args = emit.build_parser().parse_args(
        ["--record", str(take), "--frames", "25", "--fast", "--truth", str(truth)]
    )
    assert emit.run(args, source) == 0
    msgs = list(recording.iter_recording(take))
    assert len(msgs) == 25
    d = vstm.decode(msgs[24])
    assert (
        isinstance(d, vstm.Decoded) and d.frame == 1024 and d.ids is not None and d.ids.tolist() == [1, 2, 3]
    )
    rows = [json.loads(line) for line in truth.read_text().splitlines()]
    assert [r["frame"] for r in rows] == list(range(1000, 1025))
    assert rows[3]["labels"] == ["A", "B", "C"] and rows[3]["points"] == [[3.0] * 3] * 3


def test_synthetic_frames_are_deterministic_and_float32_exact() -> None:
    a = emit.synthetic_frames(n_points=10, seed=3)(17)
    b = emit.synthetic_frames(n_points=10, seed=3)(17)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.points, a.points.astype(np.float32).astype(np.float64))
    assert not np.array_equal(a.points, emit.synthetic_frames(n_points=10, seed=4)(17).points)


def test_emitter_records_what_the_simulator_makes(tmp_path: Path) -> None:
    import subprocess
    import sys

    from tests.test_sources_contract import EMIT
    from vststream import kinematics, template
    from vststream.sim import SimConfig, Simulator

    take, truth = tmp_path / "walk.vstm", tmp_path / "truth.jsonl"
    cmd = [
        sys.executable,
        str(EMIT),
        "--record",
        str(take),
        "--scenario",
        "walk",
        "--frames",
        "30",
        "--fast",
        "--occlusion",
        "0.1",
        "--ghosts",
        "3",
        "--seed",
        "4",
        "--start-us",
        "1000",
        "--truth",
        str(truth),
    ]
    subprocess.run(cmd, check=True, timeout=120, capture_output=True)
    sim = Simulator(
        kinematics.compile(template.load_demo()),
        SimConfig(scenario="walk", rate_hz=240.0, noise_mm=1.0, occlusion=0.1, ghosts=3, seed=4, t0_us=1000),
    )
    msgs = list(recording.iter_recording(take))
    rows = [json.loads(line) for line in truth.read_text().splitlines()]
    assert len(msgs) == len(rows) == 30
    for i in (0, 17, 29):
        d = vstm.decode(msgs[i])
        f = sim.frame(i)
        assert isinstance(d, vstm.Decoded) and d.frame == f.frame and d.t_capture_us == f.t_capture_us
        np.testing.assert_array_equal(d.points, f.points.astype(np.float32).astype(np.float64))
        assert rows[i]["labels"] == f.labels() and rows[i]["n_ghosts"] == f.n_ghosts


def test_serial_device_transport_writes_framed_messages() -> None:
    import os
    import pty
    import subprocess
    import sys
    import tty

    from tests.test_sources_contract import EMIT
    from vststream.wire import serial_stream

    master, slave = pty.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)
    try:
        cmd = [
            sys.executable,
            str(EMIT),
            "--transport",
            "serial",
            "--device",
            name,
            "--baud",
            "115200",
            "--scenario",
            "synthetic",
            "--points",
            "4",
            "--frames",
            "20",
            "--fast",
        ]
        subprocess.run(cmd, check=True, timeout=60, capture_output=True)
        dec = serial_stream.SerialFrameDecoder()
        msgs: list[bytes] = []
        os.set_blocking(master, False)
        deadline = time.monotonic() + 5.0
        while len(msgs) < 20 and time.monotonic() < deadline:
            try:
                msgs += dec.feed(os.read(master, 65536))
            except BlockingIOError:
                time.sleep(0.01)
    finally:
        os.close(slave)
        os.close(master)
    frames = [vstm.decode(m) for m in msgs]
    assert [f.frame for f in frames if isinstance(f, vstm.Decoded)] == list(range(20))
    assert dec.counters.resyncs == 0


# -- the simulator's options pass through ------------------------------------------------------------


def test_without_a_preset_the_issue_3_defaults_hold() -> None:
    from vststream.sim import SimConfig

    args = emit.build_parser().parse_args(["--transport", "udp"])
    assert emit.sim_config(args, 77) == SimConfig(
        scenario="walk", rate_hz=240.0, noise_mm=1.0, occlusion=0.1, ghosts=3, seed=1, t0_us=77
    )
    assert emit.frame_count(args) == 0


def test_preset_then_the_options_given_override_it() -> None:
    from vststream.sim import PRESETS, preset

    argv = ["--preset", "realistic", "--occlusion-mode", "random", "--ghosts-near", "4"]
    argv += [
        "--soft-tissue",
        "2.5",
        "--subjects",
        "2",
        "--noise",
        "0.5",
        "--seed",
        "9",
        "--scenario",
        "Kicks",
    ]
    cfg = emit.sim_config(emit.build_parser().parse_args(argv), 1234)
    assert cfg == preset(
        "realistic",
        occlusion_mode="random",
        ghosts_near=4,
        soft_tissue_mm=2.5,
        subjects=2,
        noise_mm=0.5,
        seed=9,
        scenario="kicks",
        frames=None,
        t0_us=1234,
    )
    real = PRESETS["realistic"]  # what was not given stays the preset's
    assert (cfg.reflections, cfg.ghost_persist_ms, cfg.ghosts, cfg.occlusion) == (
        real.reflections,
        real.ghost_persist_ms,
        real.ghosts,
        real.occlusion,
    )


def test_preset_frame_count_applies_unless_frames_is_given() -> None:
    from vststream.sim import PRESETS

    parse = emit.build_parser().parse_args
    assert emit.frame_count(parse(["--preset", "boot"])) == PRESETS["boot"].frames == 120
    assert emit.frame_count(parse(["--preset", "boot", "--frames", "0"])) == 0
    assert emit.frame_count(parse(["--preset", "target", "--frames", "7"])) == 7


def test_bad_simulator_options_exit_with_the_simulators_message() -> None:
    import pytest

    parse = emit.build_parser().parse_args
    with pytest.raises(SystemExit, match=r"sim\.subjects"):
        emit.sim_config(parse(["--subjects", "0"]))
    with pytest.raises(SystemExit, match=r"sim\.ghosts_near"):
        emit.sim_config(parse(["--preset", "target", "--ghosts-near", "-1"]))
    with pytest.raises(SystemExit, match="--preset is for the simulator"):
        emit.run(parse(["--record", "x.vstm", "--scenario", "synthetic", "--preset", "boot"]))
    with pytest.raises(SystemExit) as ei:  # argparse: not a preset name
        parse(["--preset", "nosuchpreset"])
    assert ei.value.code == 2
    with pytest.raises(SystemExit) as ei:
        parse(["--occlusion-mode", "sometimes"])
    assert ei.value.code == 2


def test_emitter_sends_what_the_preset_and_options_make_with_truth_json(tmp_path: Path) -> None:
    import subprocess
    import sys

    from tests.test_sources_contract import EMIT
    from vststream.sim import PRESETS, Simulator, load_model, preset, truth_json

    take, truth = tmp_path / "two.vstm", tmp_path / "truth.jsonl"
    cmd = [sys.executable, str(EMIT), "--record", str(take), "--preset", "realistic", "--subjects", "2"]
    cmd += ["--occlusion-mode", "random", "--ghosts-near", "3", "--soft-tissue", "2", "--seed", "5"]
    cmd += ["--frames", "40", "--fast", "--start-us", "1000", "--truth", str(truth), "--ids"]
    subprocess.run(cmd, check=True, timeout=120, capture_output=True)
    cfg = preset(
        "realistic",
        subjects=2,
        occlusion_mode="random",
        ghosts_near=3,
        soft_tissue_mm=2.0,
        seed=5,
        frames=None,
        t0_us=1000,
    )
    assert cfg.reflections == PRESETS["realistic"].reflections > 0
    sim = Simulator(load_model(None), cfg)
    msgs = list(recording.iter_recording(take))
    lines = truth.read_bytes().splitlines(keepends=True)
    assert len(msgs) == len(lines) == 40
    for i in range(40):
        f = sim.frame(i)
        d = vstm.decode(msgs[i])
        assert isinstance(d, vstm.Decoded) and d.frame == f.frame and d.t_capture_us == f.t_capture_us
        np.testing.assert_array_equal(d.points, f.points.astype(np.float32).astype(np.float64))
        assert d.ids is not None
        np.testing.assert_array_equal(d.ids, f.to_marker_frame(with_ids=True).ids)
        assert lines[i] == truth_json(f)  # the simulator's own truth line, byte for byte
    row = json.loads(lines[7])
    assert len(row["subjects"]) == 2 and row["n_ghosts"] == sim.frame(7).n_ghosts


def test_pregenerated_frames_are_paced_and_restamped() -> None:
    """``--pregenerate``: the frames are made first, then sent on the clock with capture times moved
    so that frame 0 is captured when it is sent, not when making them began (1 500 frames take
    over 100 ms to make here); the send lateness is reported."""
    import socket
    import subprocess
    import sys

    from tests.test_sources_contract import EMIT
    from vststream.frames import now_us

    n, rate = 1500, 2000
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(30.0)
    cmd = [sys.executable, str(EMIT), "--transport", "udp", "--to", f"127.0.0.1:{rx.getsockname()[1]}",
           "--scenario", "walk", "--rate", str(rate), "--frames", str(n), "--seed", "3", "--pregenerate"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        caps, first_rx = [], 0
        while len(caps) < n:
            d = vstm.decode(rx.recv(65536))
            if not caps:
                first_rx = now_us()
            assert isinstance(d, vstm.Decoded)
            caps.append(d.t_capture_us)
        _, err = proc.communicate(timeout=60)
    finally:
        rx.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "send lateness ms p50" in err
    c = np.array(caps)
    np.testing.assert_allclose(np.diff(c), 1e6 / rate, atol=1)  # the schedule kept
    assert abs(first_rx - int(c[0])) < 50_000, (first_rx - int(c[0])) / 1000  # captured when sent
