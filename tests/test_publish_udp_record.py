"""UDP publisher to a real socket, ``vststream listen``, and the recorder (rotation, replay, torn tail)."""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
from pathlib import Path

import orjson
import pytest

from tests.e2e.helpers import ROOT, demo_skeleton, free_port, pose_frame, topology
from vststream.errors import PublisherError
from vststream.frames import MarkerFrame
from vststream.publishers.recorder import RecordPublisher, RecordSettings
from vststream.publishers.udp import UdpPublisher, UdpSettings, parse_target
from vststream.wire import pose_udp, recording, vstm

SKEL = demo_skeleton()


async def test_udp_datagrams_arrive_with_topology() -> None:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5)
    pub = UdpPublisher(UdpSettings(targets=(("127.0.0.1", rx.getsockname()[1]),)))
    pub.set_topology([topology(SKEL)])
    async with pub:
        for i in range(5):
            pub.publish(pose_frame(SKEL, i))
        got = [pose_udp.decode(rx.recvfrom(65535)[0]) for _ in range(6)]
    rx.close()
    topo = [g for g in got if isinstance(g, pose_udp.TopologyDatagram)]
    poses = [g for g in got if isinstance(g, pose_udp.PoseDatagram)]
    assert topo and topo[0].name == "Demo" and len(topo[0].segments) == SKEL.n_segments
    assert [p.frame for p in poses] == [0, 1, 2, 3, 4]
    assert all(p.topology_id == topo[0].topology_id for p in poses)


async def test_multicast_needs_opt_in() -> None:
    pub = UdpPublisher(UdpSettings(targets=(("239.1.2.3", 9100),)))
    with pytest.raises(PublisherError, match="multicast"):
        await pub.open()
    await pub.aclose()
    with pytest.raises(PublisherError):
        parse_target("no-port")


def test_listen_prints_what_arrives() -> None:
    port = free_port(socket.SOCK_DGRAM)
    proc = subprocess.Popen(
        [sys.executable, "-m", "vststream", "listen", f"udp://127.0.0.1:{port}", "--count", "3", "--timeout", "30"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )
    assert proc.stdout is not None
    assert proc.stdout.readline().startswith("listening")

    async def send() -> None:
        pub = UdpPublisher(UdpSettings(targets=(("127.0.0.1", port),)))
        pub.set_topology([topology(SKEL)])
        async with pub:
            tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            tx.sendto(b"junk", ("127.0.0.1", port))
            tx.close()
            for i in range(20):
                pub.publish(pose_frame(SKEL, i))
                await asyncio.sleep(0.05)
                if proc.poll() is not None:
                    break

    asyncio.run(send())
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0
    assert "topology subject 0 'Demo'" in out and "not a VSTU datagram" in out
    assert out.count("frame ") >= 3 and "3 pose datagrams" in err


async def test_recorder_writes_replayable_files_and_rotates(tmp_path: Path) -> None:
    rec = RecordPublisher(RecordSettings(directory=str(tmp_path), rotate_bytes=20_000, flush_interval_s=0.05))
    rec.set_topology([topology(SKEL)])
    async with rec:
        for i in range(40):
            rec.record_raw(MarkerFrame.create([[i, 0.0, 0.0], [0.0, i, 1.0]], frame=i, t_capture_us=1000 + i))
            rec.publish(pose_frame(SKEL, i))
            if i % 10 == 0:
                await asyncio.sleep(0.1)
    jsonl = sorted(tmp_path.glob("*.jsonl"))
    raw = sorted(tmp_path.glob("*.vstm"))
    assert len(jsonl) >= 2, "the solved output did not rotate"
    frames = []
    for p in jsonl:
        lines = [orjson.loads(x) for x in p.read_bytes().splitlines()]
        assert lines[0]["type"] == "hello"
        placed = lines[0]["subjects"][0]["marker_positions"]
        i = SKEL.marker_index("LASI")
        assert placed["LASI"]["segment"] == SKEL.segment_names[int(SKEL.marker_segment[i])]
        assert placed["LASI"]["position"] == SKEL.marker_local[i].tolist()
        frames += [m["frame"] for m in lines[1:] if m["type"] == "frame"]
    assert frames == list(range(40))
    msgs = [m for p in raw for m in recording.iter_recording(p)]
    decoded = [vstm.decode(m) for m in msgs]
    assert [d.frame for d in decoded if isinstance(d, vstm.Decoded)] == list(range(40))
    # a torn tail (a crash mid-write) leaves every earlier record readable
    before = list(recording.iter_recording(raw[-1]))
    with open(raw[-1], "ab") as fh:
        fh.write(b"\x50\x00\x00\x00VSTM\x01")
    assert list(recording.iter_recording(raw[-1])) == before and before


async def test_recording_dir_not_writable(tmp_path: Path) -> None:
    target = tmp_path / "file"
    target.write_text("")
    rec = RecordPublisher(RecordSettings(directory=str(target / "sub")))
    with pytest.raises(PublisherError, match="not writable"):
        await rec.open()
    assert not os.path.exists(target / "sub")
