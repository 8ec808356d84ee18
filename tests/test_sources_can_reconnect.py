"""The CAN source loses its adapter and gets it back: the slcan emulator on a pty in another
process, a symlink as the device, the emulator killed, a new one started, the symlink repointed;
frames resume through the same source object. Real ptys, python-can's own slcan interface."""

from __future__ import annotations

import asyncio
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.test_sources_contract import EMIT, emit, first_line, stop
from vststream.errors import SourceError
from vststream.frames import MarkerFrame
from vststream.sources.can import CanSource
from vststream.sources.registry import open_source
from vststream.wire import can_frames

RATE_HZ = 200.0
N_POINTS = 4
SLCAN = "bitrate=1000000&sleep_after_open=0"


def slcan_emitter(seed: int) -> subprocess.Popen[str]:
    cmd = [
        sys.executable,
        str(EMIT),
        "--transport",
        "can",
        "--interface",
        "slcan",
        "--pty",
        "--scenario",
        "synthetic",
        "--rate",
        str(RATE_HZ),
        "--frames",
        "0",
        "--points",
        str(N_POINTS),
        "--seed",
        str(seed),
    ]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def kill(proc: subprocess.Popen[str]) -> None:
    """SIGKILL: the emulator gets no chance to close anything; the kernel closes its pty master."""
    if proc.poll() is None:
        proc.kill()
        proc.wait(10)


def assert_sent_by(f: MarkerFrame, seed: int) -> None:
    make = emit.synthetic_frames(n_points=N_POINTS, seed=seed, rate_hz=RATE_HZ)
    np.testing.assert_allclose(f.points, can_frames.quantise(make(f.frame).points), atol=1e-9, rtol=0)


def sent_by(f: MarkerFrame, seed: int) -> bool:
    make = emit.synthetic_frames(n_points=N_POINTS, seed=seed, rate_hz=RATE_HZ)
    want = can_frames.quantise(make(f.frame).points)
    return f.points.shape == want.shape and bool(np.allclose(f.points, want, atol=1e-9, rtol=0))


async def _next(src: CanSource, timeout: float = 10.0) -> MarkerFrame:
    return await asyncio.wait_for(src.__anext__(), timeout)


@pytest.mark.timeout(90)
async def test_slcan_adapter_killed_and_replaced_behind_a_symlink(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="vststream.sources.can")
    link = tmp_path / "ttyCAN"
    a = slcan_emitter(seed=1)
    b: subprocess.Popen[str] | None = None
    try:
        link.symlink_to(first_line(a, "slcan device:"))
        async with open_source(f"can://slcan/{link}?{SLCAN}&backoff_max=0.2") as src:
            assert isinstance(src, CanSource)
            assert src.connected and src.opened_path == os.path.realpath(link)
            for _ in range(5):
                assert_sent_by(await _next(src), seed=1)
            pending = asyncio.ensure_future(src.__anext__())  # a reader waiting across the loss
            await asyncio.sleep(0)
            # Remove the link before the pty goes away, so no reopen can reach whoever gets that
            # /dev/pts number next on this machine.
            link.unlink()
            kill(a)
            for _ in range(400):
                if not src.connected and src.reopen_attempts >= 4:
                    break
                await asyncio.sleep(0.05)
            assert not src.connected, src.info
            assert src.reopen_attempts >= 4 and 0 < src.backoff_s <= 0.2  # retried, capped
            assert src.counters.reconnects == 0
            if pending.done():  # frames still queued before the loss are fine; an exception is not
                assert pending.exception() is None
                assert_sent_by(pending.result(), seed=1)
                pending = asyncio.ensure_future(src.__anext__())
            b = slcan_emitter(seed=2)
            link.symlink_to(first_line(b, "slcan device:"))
            f = await asyncio.wait_for(pending, 20.0)
            while src.counters.reconnects == 0:  # frames queued before the loss may come first
                f = await _next(src)
            assert src.counters.reconnects == 1
            assert src.connected and src.opened_path == os.path.realpath(link)
            # a frame the old adapter completed just before the loss can still be on its way to the
            # loop when the new one connects: it must be whole and the old adapter's
            old_frames = 0
            while not sent_by(f, seed=2) and old_frames < 5:
                assert_sent_by(f, seed=1)
                old_frames += 1
                f = await _next(src)
            assert_sent_by(f, seed=2)
            numbers = [f.frame]
            for _ in range(20):
                g = await _next(src)
                assert_sent_by(g, seed=2)
                numbers.append(g.frame)
            assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers)
            assert src.counters.corrupt_messages == 0
    finally:
        kill(a)
        stop(a)
        if b is not None:
            stop(b)
    messages = [r.getMessage() for r in caplog.records]
    assert sum("went away" in m for m in messages) == 1, messages  # reported once per loss
    assert sum("is back" in m for m in messages) == 1, messages


@pytest.mark.timeout(60)
async def test_garbled_adapter_line_is_counted_not_a_reconnect() -> None:
    from slcan_emulator import SlcanEmulator  # type: ignore[import-not-found]

    emu = SlcanEmulator.on_new_pty()
    emu.start()
    try:
        async with open_source(f"can://slcan/{emu.device}?{SLCAN}") as src:
            assert isinstance(src, CanSource)
            assert await asyncio.to_thread(emu.wait_open, 5.0)
            emu._write(b"TZZZZZZZZ8\r")  # not hex: python-can cannot parse it
            pts = np.array([[1.0, 2.0, 3.0], [-4.5, 5.25, 6.0]])
            emu.send_many(can_frames.encode_can(pts, frame=7, t_capture_us=99))
            f = await _next(src)
            assert f.frame == 7 and f.t_capture_us == 99
            np.testing.assert_allclose(f.points, can_frames.quantise(pts), atol=1e-9, rtol=0)
            assert src.counters.corrupt_messages == 1
            assert src.counters.reconnects == 0 and src.connected
    finally:
        emu.close()


@pytest.mark.timeout(60)
async def test_absent_adapter_is_an_error_unless_waited_for(tmp_path: Path) -> None:
    from slcan_emulator import SlcanEmulator

    link = tmp_path / "ttyLATER"
    with pytest.raises(SourceError, match="cannot open CAN bus slcan/"):
        async with open_source(f"can://slcan/{link}?{SLCAN}"):
            pass
    async with open_source(f"can://slcan/{link}?{SLCAN}&wait=1&backoff_max=0.1") as src:
        assert isinstance(src, CanSource) and not src.connected
        for _ in range(200):
            if src.reopen_attempts >= 3:
                break
            await asyncio.sleep(0.05)
        assert src.reopen_attempts >= 3 and src.backoff_s <= 0.1
        emu = SlcanEmulator.on_new_pty()
        emu.start()
        try:
            link.symlink_to(emu.device)
            assert await asyncio.to_thread(emu.wait_open, 10.0)
            emu.send_many(can_frames.encode_can([[10.0, 20.0, 30.0]], frame=3, t_capture_us=5))
            f = await _next(src)
            assert f.frame == 3 and src.connected
            assert src.counters.reconnects == 0  # appeared, not came back
        finally:
            link.unlink()
            emu.close()


@pytest.mark.timeout(60)
async def test_close_while_reopening_ends_the_iteration(tmp_path: Path) -> None:
    src = open_source(f"can://slcan/{tmp_path / 'nothing'}?{SLCAN}&wait=1&backoff_max=0.1")
    async with src:
        assert isinstance(src, CanSource)
        reader = asyncio.ensure_future(src.__anext__())
        for _ in range(100):
            if src.reopen_attempts >= 2:
                break
            await asyncio.sleep(0.05)
        assert not reader.done()
    with pytest.raises(StopAsyncIteration):
        await asyncio.wait_for(reader, 5.0)
    assert src.counters.frames == 0 and not src.connected


def test_url_keys_of_the_source_are_not_given_to_python_can() -> None:
    from vststream.sources.base import SourceUrl

    src = CanSource(SourceUrl.parse("can://virtual/x?queue=8&backoff_max=0.5&wait=1&bitrate=500000"))
    assert src.bus_kwargs == {"bitrate": 500000}
    assert src.queue_frames == 8 and src.backoff_max_s == 0.5 and src.wait
    slcan = CanSource(SourceUrl.parse("can://slcan//dev/ttyACM0?bitrate=1000000"))
    assert slcan.bus_kwargs == {"bitrate": 1000000, "timeout": 0.05}  # no 1 ms polling when idle
    assert CanSource(SourceUrl.parse("can://slcan//dev/x?timeout=0.2")).bus_kwargs == {"timeout": 0.2}
    with pytest.raises(SourceError, match="backoff_max"):
        CanSource(SourceUrl.parse("can://virtual/x?backoff_max=0"))
