"""End-to-end: the real ``vststream serve`` process, driven by simulators/emit.py over UDP, read by real
WebSocket clients. Faults: garbage and oversized messages, many connections, wrong token, junk UDP flood,
a source that goes silent and comes back, the simulator killed, SIGTERM and SIGKILL during recording,
a config with five mistakes. The daemon stays up and the other clients are unaffected."""

from __future__ import annotations

import asyncio
import http.client
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import orjson
import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from tests.e2e.helpers import ROOT, DaemonProcess, free_port
from vststream.client import Client
from vststream.cpu_latency import DEVICE as CPU_LATENCY_DEVICE
from vststream.cpu_latency import latency_in_force
from vststream.wire import recording, vstm

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(180)]

EMIT = str(ROOT / "simulators" / "emit.py")


def emitter(port: int, *, rate: int = 120, frames: int = 0, seed: int = 1) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, EMIT, "--transport", "udp", "--to", f"127.0.0.1:{port}", "--scenario", "walk",
         "--rate", str(rate), "--ghosts", "3", "--frames", str(frames), "--seed", str(seed)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT,
    )


def stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.wait(timeout=10)


def http_get(port: int, path: str) -> tuple[int, str]:
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        c.request("GET", path)
        r = c.getresponse()
        return r.status, r.read().decode()
    finally:
        c.close()


def metric(body: str, name: str) -> float:
    total = 0.0
    for line in body.splitlines():
        if line.startswith(name) and not line.startswith("#"):
            total += float(line.rsplit(" ", 1)[1])
    return total


def subject_tracked(port: int, subject: str = "Demo", timeout_s: float = 60.0) -> str:
    """``/metrics`` once it says ``subject`` is tracked with a quality over 0.5 (asserted within
    ``timeout_s``; a frame's quality may dip below that at any time, after a boot or in a burst of
    occlusion), checked for the labeler's per-subject figures: booted at least once."""
    deadline = time.monotonic() + timeout_s
    while True:
        status, body = http_get(port, "/metrics")
        assert status == 200
        quality = metric(body, f'vststream_subject_quality{{subject="{subject}"}}')
        assert 0.0 <= quality <= 1.0
        if metric(body, f'vststream_subject_tracking{{subject="{subject}"}}') == 1 and quality > 0.5:
            break
        assert time.monotonic() < deadline, body[-3000:]
        time.sleep(0.2)
    assert metric(body, f'vststream_subject_events_total{{event="boots",subject="{subject}"}}') >= 1
    assert metric(body, f'vststream_subject_events_total{{event="boot_attempts",subject="{subject}"}}') >= 1
    return body


async def frames_from(url: str, n: int, timeout_s: float = 20.0, **kw: object) -> list[int]:
    got: list[int] = []
    async with Client(url, reconnect=False, **kw) as c:  # type: ignore[arg-type]
        async def loop() -> None:
            async for f in c:
                got.append(f.frame)
                if len(got) >= n:
                    return

        await asyncio.wait_for(loop(), timeout_s)
    return got


@pytest.fixture(scope="module")
def live() -> Iterator[tuple[DaemonProcess, int]]:
    """One daemon with a UDP source fed by a walking simulated subject (120 Hz, 3 ghosts)."""
    src_port = free_port(socket.SOCK_DGRAM)
    d = DaemonProcess("--source", f"udp://127.0.0.1:{src_port}", "--token", "tok",
                      env={"VSTSTREAM_HEALTH_STALE_AFTER_S": "0.5"})
    d.wait_listening()
    em = emitter(src_port)
    try:
        yield d, src_port
    finally:
        stop(em)
        code, out = d.stop()
        assert code == 0, out


def _auth(d: DaemonProcess) -> str:
    return d.url + "/?token=tok"


async def test_streams_frames_and_reports_health(live: tuple[DaemonProcess, int]) -> None:
    d, _ = live
    got = await frames_from(_auth(d), 60)
    assert got == sorted(got) and len(set(got)) == 60
    status, body = await asyncio.to_thread(http_get, d.ws_port, "/healthz")
    assert status == 200 and body.startswith("ok")
    status, body = await asyncio.to_thread(http_get, d.ws_port, "/metrics")
    assert status == 200 and metric(body, "vststream_frames_out_total") > 0
    assert "vststream_stage_latency_us_bucket" in body
    # the labeler's own figures, per subject: why a subject's quality fell is on /metrics
    await asyncio.to_thread(subject_tracked, d.ws_port)


async def test_wrong_token_is_refused_before_upgrade(live: tuple[DaemonProcess, int]) -> None:
    d, _ = live
    for url in (d.url, d.url + "/?token=nope"):
        with pytest.raises(InvalidStatus) as info:
            async with connect(url, compression=None):
                pass
        assert info.value.response.status_code == 401
    async with connect(d.url, compression=None, additional_headers={"Authorization": "Bearer tok"}) as ws:
        assert orjson.loads(await asyncio.wait_for(ws.recv(), 5))["type"] == "hello"


async def test_garbage_and_oversized_messages(live: tuple[DaemonProcess, int]) -> None:
    d, _ = live
    async with connect(_auth(d), compression=None) as bad, connect(_auth(d), compression=None) as good:
        for junk in ["{", "null", '{"type":"subscribe","fields":[1]}', "\u00ff" * 100]:
            await bad.send(junk)
        errors = 0
        while errors < 4:
            m = orjson.loads(await asyncio.wait_for(bad.recv(), 5))
            if m["type"] == "error":
                errors += 1
        await bad.send(b"\x00" * 10)  # binary junk
        await bad.send("x" * (1 << 20))  # over max_message_bytes: this client is closed with 1009
        with pytest.raises(ConnectionClosed) as info:
            for _ in range(10_000):
                await asyncio.wait_for(bad.recv(), 5)
        assert info.value.rcvd is not None and info.value.rcvd.code == 1009
        seen = []
        while len(seen) < 30:
            m = orjson.loads(await asyncio.wait_for(good.recv(), 5))
            if m["type"] == "frame":
                seen.append(m["frame"])
        assert seen == sorted(seen)


async def test_many_connections(live: tuple[DaemonProcess, int]) -> None:
    """One client opens 1 000 connections (bounded in number and time); the daemon stays up."""
    d, _ = live
    n = 1000
    sem = asyncio.Semaphore(50)
    opened: list[object] = []

    async def one() -> None:
        async with sem:
            ws = await connect(_auth(d), compression=None, open_timeout=20, close_timeout=1)
            opened.append(ws)
            ws.transport.pause_reading()  # and never read: the server must cope

    results = await asyncio.wait_for(asyncio.gather(*(one() for _ in range(n)), return_exceptions=True), 120)
    failures = [r for r in results if isinstance(r, BaseException)]
    assert not failures and len(opened) == n, failures[:3]
    status, body = await asyncio.to_thread(http_get, d.ws_port, "/metrics")
    assert status == 200 and metric(body, "vststream_ws_connections_total") >= n
    # a well-behaved client is served while the others hang around
    got = await frames_from(_auth(d), 30)
    assert got == sorted(got)
    for ws in opened:
        ws.transport.abort()  # type: ignore[attr-defined]
    await asyncio.sleep(1.0)
    got = await frames_from(_auth(d), 10)
    assert len(got) == 10


async def test_udp_junk_flood_at_the_source(live: tuple[DaemonProcess, int]) -> None:
    d, src_port = live
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = os.urandom
    sent = 0
    for i in range(20_000):
        # the right magic and version with a body whose length fits no point count (20-byte header,
        # 16-byte points): a 36-byte body of random bytes was a *valid* one-point frame whenever its
        # random count read 1 (1 in 65 536 packets, ~10 % of runs), and a valid frame is a frame
        payload = rng(1 + i % 700) if i % 3 else b"VSTM\x01\x00" + rng(31)
        try:
            sock.sendto(payload, ("127.0.0.1", src_port))
            sent += 1
        except BlockingIOError:
            pass
    sock.close()
    got = await frames_from(_auth(d), 60)
    assert got == sorted(got)
    _, body = await asyncio.to_thread(http_get, d.ws_port, "/metrics")
    assert metric(body, "vststream_corrupt_total") > 0
    status, _ = await asyncio.to_thread(http_get, d.ws_port, "/healthz")
    assert status == 200


def test_source_silent_killed_and_back() -> None:
    src_port = free_port(socket.SOCK_DGRAM)
    d = DaemonProcess("--source", f"udp://127.0.0.1:{src_port}", env={"VSTSTREAM_HEALTH_STALE_AFTER_S": "0.5"})
    try:
        d.wait_listening()
        em = emitter(src_port, seed=2)

        async def scenario() -> None:
            async with Client(d.url) as c:
                frames: list[int] = []

                async def read() -> None:
                    async for f in c:
                        frames.append(f.frame)

                reader = asyncio.create_task(read())
                try:
                    for _ in range(200):
                        if len(frames) > 30:
                            break
                        await asyncio.sleep(0.05)
                    assert len(frames) > 30
                    em.send_signal(signal.SIGKILL)  # the simulator dies mid-stream
                    em.wait(timeout=10)
                    await asyncio.sleep(1.5)
                    status, body = await asyncio.to_thread(http_get, d.ws_port, "/healthz")
                    assert status == 503 and "silent" in body
                    before = len(frames)
                    em2 = emitter(src_port, seed=3)  # the source comes back
                    try:
                        for _ in range(400):
                            if len(frames) > before + 30:
                                break
                            await asyncio.sleep(0.05)
                        assert len(frames) > before + 30
                        status, _ = await asyncio.to_thread(http_get, d.ws_port, "/healthz")
                        assert status == 200
                    finally:
                        stop(em2)
                finally:
                    reader.cancel()

        asyncio.run(scenario())
    finally:
        stop(em)
        code, out = d.stop()
    assert code == 0, out


def _read_recordings(directory: Path) -> tuple[int, list[dict[str, object]]]:
    raw = 0
    for p in sorted(directory.glob("*.vstm")):
        for msg in recording.iter_recording(p):
            assert isinstance(vstm.decode(msg), vstm.Decoded)
            raw += 1
    lines: list[dict[str, object]] = []
    for p in sorted(directory.glob("*.jsonl")):
        text = p.read_bytes()
        complete = text[: text.rfind(b"\n") + 1]
        lines.extend(orjson.loads(line) for line in complete.splitlines())
    return raw, lines


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_signal_during_recording_keeps_what_was_recorded(tmp_path: Path, sig: signal.Signals) -> None:
    src_port = free_port(socket.SOCK_DGRAM)
    d = DaemonProcess("--source", f"udp://127.0.0.1:{src_port}", "--record", str(tmp_path))
    em = None
    try:
        d.wait_listening()
        em = emitter(src_port, seed=4)

        async def watch() -> tuple[list[int], int | None]:
            seen: list[int] = []
            close_code = None
            async with connect(d.url, compression=None, close_timeout=1) as ws:
                try:
                    while True:
                        m = orjson.loads(await asyncio.wait_for(ws.recv(), 10))
                        if m["type"] == "frame":
                            seen.append(m["frame"])
                        if len(seen) == 100:
                            time.sleep(1.1)  # past one flush interval
                            d.proc.send_signal(sig)
                except ConnectionClosed as exc:
                    close_code = exc.rcvd.code if exc.rcvd is not None else None
            return seen, close_code

        seen, close_code = asyncio.run(watch())
        code = d.proc.wait(timeout=15)
    finally:
        if em is not None:
            stop(em)
        d.stop()
    raw, lines = _read_recordings(tmp_path)
    assert lines[0]["type"] == "hello"
    recorded = {int(m["frame"]) for m in lines if m["type"] == "frame"}  # type: ignore[call-overload]
    first_100 = set(seen[:100])
    assert first_100 <= recorded, f"lost {sorted(first_100 - recorded)[:10]}"
    assert raw >= len(recorded)
    if sig == signal.SIGTERM:
        assert code == 0 and close_code == 1001
    else:
        assert code == -signal.SIGKILL


def test_five_config_mistakes_all_reported(tmp_path: Path) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text(
        'sources = ["bogus://x"]\nmodels = ["/no/such/model.vsk"]\n'
        '[websocket]\nlisten = "nowhere"\nping_interval_s = -2\n'
        '[record]\nflush_interval_s = 5\n'
    )
    r = subprocess.run(
        [sys.executable, "-m", "vststream", "serve", "--config", str(cfg)],
        capture_output=True, text=True, timeout=60, cwd=ROOT,
        env={k: v for k, v in os.environ.items() if not k.startswith("VSTSTREAM_")},
    )
    assert r.returncode == 2
    for needle in ("sources[0]", "models[0]", "websocket.listen", "websocket.ping_interval_s", "record.flush_interval_s"):
        assert needle in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_config_show_prints_the_effective_values(tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "vststream", "config", "--show", "--ws", "127.0.0.1:9999", "--token", "secret"],
        capture_output=True, text=True, timeout=60, cwd=ROOT,
        env={**{k: v for k, v in os.environ.items() if not k.startswith("VSTSTREAM_")}, "VSTSTREAM_UDP_TARGETS": "127.0.0.1:9100"},
    )
    assert r.returncode == 0, r.stderr
    assert 'listen = "127.0.0.1:9999"  # command line' in r.stdout
    assert 'targets = ["127.0.0.1:9100"]  # environment' in r.stdout
    assert "secret" not in r.stdout and "********" in r.stdout


def test_json_logs_and_default_sim_source() -> None:
    """``serve`` with the default simulator source and ``--log-format json``: every log line is JSON."""
    d = DaemonProcess("--log-format", "json")
    try:
        d.wait_listening()
        got = asyncio.run(frames_from(d.url, 20))
        assert len(got) == 20
    finally:
        code, out = d.stop()
    assert code == 0
    logs = [orjson.loads(line) for line in out.splitlines() if line.startswith("{")]
    assert logs and all({"ts", "level", "logger", "msg"} <= set(rec) for rec in logs)
    assert any("SIGTERM" in rec["msg"] for rec in logs)
    assert any(line.startswith("vststream: websocket ws://127.0.0.1:") for line in out.splitlines())
    # the same news as log records, for a log collector
    assert any(rec["msg"].startswith("websocket ws://127.0.0.1:") for rec in logs)


def test_live_calibration_saves_and_switches(tmp_path: Path) -> None:
    """``serve --calibrate 1`` with a standing subject: a subject file is written and streaming goes on."""
    from vststream import template

    d = DaemonProcess("--source", "sim://?scenario=neutral", "--calibrate", "1",
                      env={"VSTSTREAM_CALIBRATION_OUTPUT_DIR": str(tmp_path)})
    vsk = tmp_path / "Demo.vsk"
    try:
        d.wait_listening()

        async def watch() -> tuple[int, int]:
            hellos = frames_after = 0
            async with connect(d.url, compression=None) as ws:
                for _ in range(200_000):
                    m = orjson.loads(await asyncio.wait_for(ws.recv(), 30))
                    if m["type"] == "hello":
                        hellos += 1
                    elif m["type"] == "frame" and hellos >= 2:
                        frames_after += 1
                        if frames_after >= 20:
                            break
            return hellos, frames_after

        hellos, frames_after = asyncio.run(asyncio.wait_for(watch(), 150))
    finally:
        code, out = d.stop()
    assert code == 0, out
    assert hellos >= 2 and frames_after >= 20  # a new hello for the calibrated model, then frames
    assert vsk.is_file() and f"calibrated Demo -> {vsk}" in out
    model = template.load(vsk)
    assert len(model.markers) == 39


def test_processing_in_a_child_process_streams_and_stops() -> None:
    """``pipeline.processing = "process"``: the loop reads the child's pipe itself; frames carry the
    two hand-overs as stages, and SIGTERM still stops everything with status 0."""
    d = DaemonProcess(env={"VSTSTREAM_PIPELINE_PROCESSING": "process"})
    try:
        d.wait_listening(timeout_s=120.0)

        async def read() -> list[dict[str, object]]:
            out: list[dict[str, object]] = []
            async with connect(d.url, compression=None) as ws:
                while len(out) < 20:
                    m = orjson.loads(await asyncio.wait_for(ws.recv(), 30))
                    if m["type"] == "frame":
                        out.append(m)
            return out

        got = asyncio.run(asyncio.wait_for(read(), 120))
        # the child's per-subject figures reach the parent's /metrics (sent with frames' answers)
        subject_tracked(d.ws_port)
    finally:
        code, out = d.stop()
    assert code == 0, out
    frames = [int(m["frame"]) for m in got]  # type: ignore[call-overload]
    assert frames == sorted(frames)
    assert all({"dispatch", "return", "label", "solve", "total"} <= set(m["latency_us"]) for m in got)  # type: ignore[arg-type]


def test_busy_poll_streams_and_stops() -> None:
    """``pipeline.busy_poll``: the spinning loop still serves frames in order, and SIGTERM still
    stops everything with status 0."""
    d = DaemonProcess("--log-level", "info", env={"VSTSTREAM_PIPELINE_BUSY_POLL": "true"})
    try:
        d.wait_listening(timeout_s=120.0)

        async def read() -> list[int]:
            out: list[int] = []
            async with connect(d.url, compression=None) as ws:
                while len(out) < 30:
                    m = orjson.loads(await asyncio.wait_for(ws.recv(), 30))
                    if m["type"] == "frame":
                        out.append(int(m["frame"]))
            return out

        got = asyncio.run(asyncio.wait_for(read(), 120))
    finally:
        code, out = d.stop()
    assert code == 0, out
    assert got == sorted(got) and len(set(got)) == len(got)
    assert "busy polling between frames" in out


@pytest.mark.skipif(not os.access(CPU_LATENCY_DEVICE, os.W_OK),
                    reason=f"needs write access to {CPU_LATENCY_DEVICE} (Linux, root or a udev rule)")
def test_cpu_latency_request_is_held_while_serving_and_dropped_at_exit() -> None:
    """``pipeline.cpu_latency_us = 0``: the machine's CPU latency in force is 0 µs while the daemon
    streams, and back to what it was once SIGTERM has stopped it."""
    before = latency_in_force()
    d = DaemonProcess("--log-level", "info", env={"VSTSTREAM_PIPELINE_CPU_LATENCY_US": "0"})
    try:
        d.wait_listening(timeout_s=120.0)
        got = asyncio.run(asyncio.wait_for(frames_from(d.url, 10), 60))
        during = latency_in_force()
    finally:
        code, out = d.stop()
    assert code == 0, out
    assert len(got) == 10
    assert during == 0
    assert "holding a CPU latency request of 0 µs" in out
    assert latency_in_force() == before


def test_the_labeler_follows_the_stream_rate() -> None:
    """A UDP source says nothing of its rate: the daemon measures it from the frames' capture times
    and converts the labeler's gates and times with it (120 Hz here, not the 240 Hz default)."""
    src_port = free_port(socket.SOCK_DGRAM)
    d = DaemonProcess("--source", f"udp://127.0.0.1:{src_port}", "--log-level", "info")
    em = None
    try:
        d.wait_listening()
        em = emitter(src_port, rate=120, seed=5)
        got = asyncio.run(frames_from(d.url, 60))
        assert len(got) == 60
    finally:
        if em is not None:
            stop(em)
        code, out = d.stop()
    assert code == 0, out
    rates = [float(line.split("stream rate ", 1)[1].split(" Hz", 1)[0]) for line in out.splitlines()
             if "stream rate " in line]
    assert rates and rates[-1] == pytest.approx(120.0, rel=0.01), out
