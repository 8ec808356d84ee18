"""Bad input and faults, per source: counted, logged at most once a second, never raised; the next
good frame comes through. Real sockets on loopback, real ptys, python-can's virtual bus."""

from __future__ import annotations

import asyncio
import itertools
import logging
import os
import pty
import random
import socket
import struct
import subprocess
import sys
import tty
import zlib
from pathlib import Path

import numpy as np
import pytest

from tests.test_sources_contract import EMIT, first_line, stop
from vststream.errors import MissingExtraError, SourceError
from vststream.sources.base import SourceUrl
from vststream.sources.can import CanSource
from vststream.sources.registry import list_sources, open_source
from vststream.sources.serial import SerialSource
from vststream.sources.udp import UdpSource
from vststream.wire import can_frames, recording, serial_stream, vstm


def _msg(i: int, n: int = 4) -> bytes:
    return vstm.encode(np.full((n, 3), float(i)), frame=i, t_capture_us=1000 + i)


async def _next(src: object, timeout: float = 5.0) -> object:
    return await asyncio.wait_for(src.__anext__(), timeout)  # type: ignore[attr-defined]


# -- UDP ----------------------------------------------------------------------------------------------


async def test_udp_bad_datagrams_are_counted_and_the_next_good_one_arrives(
    caplog: pytest.LogCaptureFixture,
) -> None:
    good = _msg(1)
    nan = vstm.encode([[1.0, 2.0, 3.0], [np.nan, 0.0, 0.0]], frame=2)
    rng = random.Random(1)
    bad = [
        good[:10],  # truncated header
        good[:-5],  # truncated points
        good + bytes(16),  # oversized
        b"XSTM" + good[4:],  # wrong magic
        good[:4] + b"\x07" + good[5:],  # wrong version
        good[:6] + struct.pack("<H", 4001) + good[8:],  # N over the limit
        *(bytes(rng.randrange(256) for _ in range(rng.randrange(0, 300))) for _ in range(30)),
    ]
    caplog.set_level(logging.WARNING, logger="vststream.sources.udp")
    async with UdpSource.from_url(SourceUrl.parse("udp://127.0.0.1:0")) as src:
        assert src.bound is not None
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for b in bad:
            tx.sendto(b, src.bound)
        tx.sendto(nan, src.bound)
        tx.sendto(good, src.bound)
        f1 = await _next(src)
        f2 = await _next(src)
        tx.close()
    assert f1.frame == 2 and f1.points.tolist() == [[1.0, 2.0, 3.0]]  # type: ignore[attr-defined]
    assert f2.frame == 1  # type: ignore[attr-defined]
    c = src.counters
    # every random datagram is garbage too (a random one passing as VSTM is astronomically unlikely)
    assert c.corrupt_messages == len(bad)
    assert c.corrupt_bytes == sum(len(b) for b in bad)
    assert c.invalid_points == 1
    udp_warnings = [r for r in caplog.records if r.name == "vststream.sources.udp"]
    assert 1 <= len(udp_warnings) <= 2  # rate limited: one report, not one per datagram


async def test_udp_receive_time_is_the_kernels_arrival_time() -> None:
    """A datagram that waited in the socket buffer (the loop was busy) keeps the time it arrived,
    so its ingest latency includes the wait; one with an implausible stamp gets the read time."""
    import time

    from vststream.frames import now_us
    from vststream.sources import udp

    if udp._SO_TIMESTAMPNS is None:
        pytest.skip("no SO_TIMESTAMPNS on this platform")
    # The kernel turns receive stamping on lazily (a deferred static key) when the first socket
    # asks for it: on a machine where no socket had it on, the first datagrams may be stamped
    # when read. A few tries, each one datagram kept 80 ms in the buffer, until the stamp holds.
    waits: list[int] = []
    async with UdpSource.from_url(SourceUrl.parse("udp://127.0.0.1:0")) as src:
        assert src.bound is not None
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for i in range(10):
                t_sent = now_us()
                tx.sendto(_msg(i), src.bound)
                time.sleep(0.08)  # the event loop is blocked: the datagram waits in the kernel
                t_read = now_us()
                frame = await _next(src)
                assert frame.frame == i  # type: ignore[attr-defined]
                t_rx = frame.t_receive_us  # type: ignore[attr-defined]
                assert t_rx >= t_sent - 1000
                waits.append(t_read - t_rx)
                if t_rx <= t_read - 60_000:
                    break  # stamped on arrival, not when read
                await asyncio.sleep(0.05)
    assert waits[-1] >= 60_000, waits
    # no stamp, or one from the future or far past (a clock step): the read time
    assert udp.kernel_receive_us([], 123) == 123
    far = struct.pack("@ll", 10, 0)
    assert udp.kernel_receive_us([(socket.SOL_SOCKET, udp._SO_TIMESTAMPNS, far)], 10**16) == 10**16


async def test_udp_without_add_reader_uses_the_loops_datagram_transport(monkeypatch: pytest.MonkeyPatch) -> None:
    """An event loop without ``add_reader`` (Windows' proactor) still receives: through the
    loop's datagram transport, receive time = read time."""
    loop = asyncio.get_running_loop()

    def no_reader(*_args: object) -> None:
        raise NotImplementedError

    monkeypatch.setattr(loop, "add_reader", no_reader)
    async with UdpSource.from_url(SourceUrl.parse("udp://127.0.0.1:0")) as src:
        assert src.bound is not None
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            tx.sendto(_msg(9), src.bound)
            frame = await _next(src)
    assert frame.frame == 9  # type: ignore[attr-defined]


async def test_udp_ipv6_loopback() -> None:
    try:
        probe = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
        probe.bind(("::1", 0))
        probe.close()
    except OSError:
        pytest.skip("no IPv6 loopback here")
    async with open_source("udp://[::1]:0") as src:
        assert isinstance(src, UdpSource) and src.bound is not None
        tx = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
        tx.sendto(_msg(5), ("::1", src.bound[1]))
        f = await _next(src)
        tx.close()
    assert f.frame == 5  # type: ignore[attr-defined]


async def test_udp_multicast_join() -> None:
    group = "239.255.77.9"
    try:
        src = open_source(f"udp://0.0.0.0:0?group={group}&iface=127.0.0.1")
        await src.open()
    except SourceError as exc:
        pytest.skip(f"multicast not available here: {exc}")
    try:
        assert isinstance(src, UdpSource) and src.bound is not None
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        tx.sendto(_msg(9), (group, src.bound[1]))
        f = await _next(src)
        tx.close()
        assert f.frame == 9  # type: ignore[attr-defined]
    finally:
        await src.aclose()


def test_udp_url_errors() -> None:
    for bad in (
        "udp://127.0.0.1",
        "udp://127.0.0.1:x",
        "udp://[::1]9000",
        "udp://h:1?group=10.0.0.1",
        "udp://h:1?queue=0",
    ):
        with pytest.raises(SourceError, match=r"udp://"):
            open_source(bad)


async def test_udp_queue_drops_oldest_and_counts() -> None:
    async with open_source("udp://127.0.0.1:0?queue=4") as src:
        assert isinstance(src, UdpSource) and src.bound is not None
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for i in range(10):
            tx.sendto(_msg(i), src.bound)
        tx.close()
        # let the loop take all ten datagrams before consuming
        for _ in range(200):
            await asyncio.sleep(0.005)
            if src.counters.dropped + len(src._channel) >= 10:
                break
        got = [(await _next(src)).frame for _ in range(4)]  # type: ignore[attr-defined]
    assert got == [6, 7, 8, 9]
    assert src.counters.dropped == 6


# -- serial -------------------------------------------------------------------------------------------


def _pty() -> tuple[int, str]:
    master, slave = pty.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)
    os.close(slave)
    return master, name


async def test_serial_noise_lost_bytes_bad_crc_and_baud_mismatch() -> None:
    master, dev = _pty()
    try:
        async with open_source(f"serial://{dev}?baud=115200") as src:
            await asyncio.sleep(0.1)
            m3 = serial_stream.encode_serial(_msg(3))
            bad_crc = (
                serial_stream.cobs_encode(_msg(4) + (zlib.crc32(_msg(4)) ^ 0xFF).to_bytes(4, "little"))
                + b"\x00"
            )
            garbled = bytes((b * 7 + 3) & 0xFF for b in serial_stream.encode_serial(_msg(5, 40)))
            stream = (
                serial_stream.encode_serial(_msg(1))
                + bytes(random.Random(2).randrange(1, 256) for _ in range(300))  # line noise
                + b"\x00"
                + serial_stream.encode_serial(_msg(2))
                + m3[:20]
                + m3[33:]  # bytes lost mid-frame
                + bad_crc
                + garbled  # a burst received at the wrong baud rate
                + b"\x00"
                + serial_stream.encode_serial(_msg(6))
            )
            os.write(master, stream)
            frames = [await _next(src) for _ in range(3)]
    finally:
        os.close(master)
    assert [f.frame for f in frames] == [1, 2, 6]  # type: ignore[attr-defined]
    assert src.counters.resyncs >= 4
    assert src.counters.corrupt_bytes >= 300


async def test_serial_missing_device_is_a_source_error(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match="cannot open serial device"):
        async with open_source(f"serial://{tmp_path}/nope"):
            pass


async def test_serial_device_vanishes_and_comes_back_behind_a_symlink(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="vststream.sources.serial")
    link = tmp_path / "ttyMOCAP"

    def emitter(start_frame_seed: int) -> subprocess.Popen[str]:
        return subprocess.Popen(
            [
                sys.executable,
                str(EMIT),
                "--transport",
                "serial",
                "--pty",
                "--scenario",
                "synthetic",
                "--rate",
                "200",
                "--frames",
                "0",
                "--points",
                "5",
                "--seed",
                str(start_frame_seed),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )

    a = emitter(1)
    b: subprocess.Popen[str] | None = None
    try:
        link.symlink_to(first_line(a, "serial device:"))
        async with open_source(f"serial://{link}?backoff_max=0.2") as src:
            assert isinstance(src, SerialSource)
            for _ in range(5):
                await _next(src)
            # the device goes away: drop the link first, so a reopen can never land on another
            # process's terminal that is handed the same /dev/pts number, then the emulator closes its pty
            link.unlink()
            stop(a)
            for _ in range(200):
                if not src.connected and src.reopen_attempts >= 4:
                    break
                await asyncio.sleep(0.05)
            assert not src.connected
            assert 0 < src.backoff_s <= 0.2  # capped
            assert src.counters.reconnects == 0
            b = emitter(2)
            link.symlink_to(first_line(b, "serial device:"))
            # frames resume through the same source object, no restart
            got = None
            for _ in range(400):
                f = await _next(src, timeout=10.0)
                if src.counters.reconnects:
                    got = f
                    break
            assert got is not None
            assert src.connected and src.opened_path == os.path.realpath(link)
            assert src.counters.reconnects == 1
            for _ in range(5):
                await _next(src)
    finally:
        stop(a)
        if b is not None:
            stop(b)
    assert any("went away" in r.getMessage() for r in caplog.records)
    assert any("is back" in r.getMessage() for r in caplog.records)


# -- CAN ----------------------------------------------------------------------------------------------


async def test_can_lost_duplicated_reordered_and_foreign_frames() -> None:
    import can

    channel = f"faults-{os.getpid()}"
    pts = [np.random.default_rng(i).uniform(-5000, 5000, (6, 3)) for i in range(6)]
    frames = [can_frames.encode_can(pts[i], frame=100 + i, t_capture_us=i) for i in range(6)]
    del frames[1][5]  # frame 101: a point lost
    frames[2] = (
        frames[2][:4] + frames[2][2:4] + frames[2][4:] + frames[2][:1]
    )  # frame 102: duplicates, a late one
    frames[3] = frames[3][::-1]  # frame 103: out of order
    mixed = [*frames[4][:4], frames[5][0], *frames[4][4:]]  # a piece of frame 105 inside frame 104
    sequence = frames[0] + frames[1] + frames[2] + frames[3] + mixed + frames[5][1:]
    async with open_source(f"can://virtual/{channel}") as src:
        assert isinstance(src, CanSource)
        tx = can.Bus(interface="virtual", channel=channel)
        tx.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))  # foreign traffic
        for aid, data in sequence:
            tx.send(can.Message(arbitration_id=aid, data=data, is_extended_id=True))
        got = [await _next(src) for _ in range(5)]
        tx.shutdown()
    assert [f.frame for f in got] == [100, 102, 103, 104, 105]  # type: ignore[attr-defined]
    for f in got:
        np.testing.assert_allclose(f.points, can_frames.quantise(pts[f.frame - 100]), atol=1e-9)  # type: ignore[attr-defined]
    a = src.assembler.counters
    assert a.lost == 1 and a.duplicates == 2 and a.stale == 1 and a.foreign == 1
    assert src.counters.dropped == 1


async def test_can_unknown_interface_is_a_source_error() -> None:
    with pytest.raises(SourceError, match="cannot open CAN bus"):
        async with open_source("can://nosuchinterface/x"):
            pass
    with pytest.raises(SourceError, match="names no channel"):
        open_source("can://virtual")


async def test_can_missing_extra_says_which(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "can", None)
    src = open_source("can://virtual/x")
    with pytest.raises(MissingExtraError, match=r"install vststream\[can\]"):
        await src.open()


# -- files and registry -------------------------------------------------------------------------------


async def test_not_a_c3d_file_is_a_source_error(tmp_path: Path) -> None:
    p = tmp_path / "trial.c3d"
    p.write_text("hello, I am not a C3D file\n" * 50)
    with pytest.raises(SourceError, match=r"trial\.c3d: not a readable C3D file"):
        async with open_source(f"file://{p}"):
            pass


async def test_vstm_replay_truncated_bad_records_and_loop(tmp_path: Path) -> None:
    p = tmp_path / "take.vstm"
    msgs = [_msg(i) for i in range(5)]
    data = recording.encode_header(7) + b"".join(recording.encode_record(m) for m in msgs[:2])
    data += recording.encode_record(b"VSTMgarbage") + b"".join(recording.encode_record(m) for m in msgs[2:])
    p.write_bytes(data[:-6])  # last record truncated
    async with open_source(f"file://{p}?fast=1") as src:
        frames = [f.frame async for f in src]
    assert frames == [0, 1, 2, 3]
    assert src.counters.corrupt_messages == 1
    async with open_source(f"file://{p}?fast=1&loop=1") as src:
        looped = []
        async for f in src:
            looped.append((f.frame, f.t_capture_us))
            if len(looped) == 10:
                break
    assert [n for n, _ in looped] == list(range(10))
    assert all(b[1] > a[1] for a, b in itertools.pairwise(looped))


async def test_bad_recording_header_is_a_source_error(tmp_path: Path) -> None:
    p = tmp_path / "x.vstm"
    p.write_bytes(b"RIFF" + bytes(40))
    with pytest.raises(SourceError, match=r"not a \.vstm recording"):
        async with open_source(f"file://{p}"):
            pass


def test_registry_lists_builtins_and_rejects_unknown_schemes() -> None:
    names = [n for n, _ in list_sources()]
    for n in ("udp", "serial", "can", "file"):
        assert n in names
    with pytest.raises(SourceError, match=r"unknown source scheme 'tcp'; known: .*udp"):
        open_source("tcp://x:1")
    with pytest.raises(SourceError, match="unknown file type"):
        open_source("file://x.txt")
    with pytest.raises(SourceError, match="no scheme"):
        open_source("just-a-path")


async def test_serial_wait_for_a_device_that_is_not_there_yet(tmp_path: Path) -> None:
    link = tmp_path / "ttyLATER"
    async with open_source(f"serial://{link}?wait=1&backoff_max=0.1") as src:
        assert isinstance(src, SerialSource) and not src.connected
        await asyncio.sleep(0.3)
        assert src.reopen_attempts >= 2
        proc = subprocess.Popen(
            [
                sys.executable,
                str(EMIT),
                "--transport",
                "serial",
                "--pty",
                "--scenario",
                "synthetic",
                "--rate",
                "200",
                "--frames",
                "0",
                "--points",
                "3",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            link.symlink_to(first_line(proc, "serial device:"))
            f = await _next(src, timeout=10.0)
            assert f.n == 3  # type: ignore[attr-defined]
            assert src.connected and src.counters.reconnects == 0
        finally:
            stop(proc)


async def test_udp_port_in_use_is_a_source_error() -> None:
    async with open_source("udp://127.0.0.1:0") as first:
        assert isinstance(first, UdpSource) and first.bound is not None
        with pytest.raises(SourceError, match="cannot listen on"):
            async with open_source(f"udp://127.0.0.1:{first.bound[1]}"):
                pass
