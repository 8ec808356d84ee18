"""Send simulated marker frames over a real transport, so every source can be tried without hardware.

    python simulators/emit.py --transport udp --to 127.0.0.1:9000 [--model M] [--scenario walk]
        [--rate 240] [--frames N] [--noise 1.0] [--occlusion 0.1] [--ghosts 3] [--seed 1]
        [--truth truth.jsonl]
    python simulators/emit.py --transport serial --pty            # prints "serial device: /dev/pts/N"
    python simulators/emit.py --transport serial --device /dev/ttyUSB0 --baud 921600
    python simulators/emit.py --transport can --interface slcan --pty   # prints "slcan device: /dev/pts/N"
    python simulators/emit.py --transport can --interface virtual --channel ch0
    python simulators/emit.py --record take.vstm --frames 2000
    python simulators/emit.py --transport udp --to 127.0.0.1:9000 --preset realistic --subjects 2
        [--occlusion-mode random|bursty] [--ghosts-near N] [--soft-tissue MM]

Frames come from ``vststream.sim`` (``--model`` a .vst/.vsk, several separated by commas, or the
bundled demo; ``--scenario`` neutral|walk|rom|kicks|boot|two; ``--preset`` a ``vststream.sim.PRESETS``
name whose settings the options given override) or, with ``--scenario synthetic``, from a small
deterministic point cloud (``synthetic_frames``) that tests recompute to check what arrived.
``--fast`` sends as fast as the transport takes (capture times still 1/rate apart).
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import gc
import json
import os
import pty
import select
import socket
import struct
import sys
import termios
import time
import tty
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from vststream.frames import now_us
from vststream.wire import can_frames, recording, serial_stream, vstm

if TYPE_CHECKING:
    from vststream.sim import SimConfig


@dataclass(frozen=True, slots=True, kw_only=True)
class EmitFrame:
    """One frame to send: points (N, 3) mm, optional ids, frame number, capture time, ground truth."""

    points: np.ndarray
    frame: int
    t_capture_us: int
    ids: np.ndarray | None = None
    truth: dict[str, Any] = field(default_factory=dict)
    #: One ready line for the ``--truth`` file (the simulator's ``truth_json``); None = built from
    #: ``frame``, ``t_capture_us``, ``points`` and ``truth``.
    truth_line: bytes | None = None


#: Makes frame i (0-based). Swap it to send anything: tests pass their own.
FrameSource = Callable[[int], EmitFrame]


def synthetic_frames(
    *,
    n_points: int = 40,
    seed: int = 1,
    rate_hz: float = 240.0,
    start_us: int = 0,
    first_frame: int = 0,
    with_ids: bool = False,
) -> FrameSource:
    """A deterministic moving point cloud: frame ``i`` is the same for the same arguments.

    Coordinates are float32-representable (what VSTM carries), in a ±2 m x ±2 m x 0..2 m volume.
    """
    rng = np.random.default_rng(seed)
    base = rng.uniform([-2000, -2000, 0], [2000, 2000, 2000], (n_points, 3))
    phase = rng.uniform(0, 2 * np.pi, (n_points, 1))
    amp = rng.uniform(5, 80, (n_points, 3))
    ids = np.arange(n_points, dtype=np.int64) if with_ids else None

    def make(i: int) -> EmitFrame:
        t = i / rate_hz
        pts = base + amp * np.sin(2 * np.pi * 0.8 * t + phase)
        pts = pts.astype(np.float32).astype(np.float64)
        return EmitFrame(points=pts, frame=first_frame + i, t_capture_us=start_us + round(t * 1e6), ids=ids)

    return make


#: Simulator settings used when neither the option nor ``--preset`` gives one (the issue-3 CLI).
SIM_DEFAULTS: dict[str, Any] = {
    "scenario": "walk",
    "rate_hz": 240.0,
    "noise_mm": 1.0,
    "occlusion": 0.1,
    "ghosts": 3,
    "seed": 1,
}
#: argparse destination -> ``SimConfig`` field, for the options that pass through to the simulator.
SIM_OPTIONS: dict[str, str] = {
    "scenario": "scenario",
    "rate": "rate_hz",
    "noise": "noise_mm",
    "occlusion": "occlusion",
    "ghosts": "ghosts",
    "seed": "seed",
    "occlusion_mode": "occlusion_mode",
    "ghosts_near": "ghosts_near",
    "soft_tissue": "soft_tissue_mm",
    "subjects": "subjects",
}


def sim_config(args: argparse.Namespace, start_us: int = 0) -> SimConfig:
    """The ``SimConfig`` the options ask for: ``--preset`` (``vststream.sim.preset``) or the
    defaults above, then every simulator option that was given. ``frames`` is left endless (the
    count is the emitter's, ``frame_count``). A bad value exits with the simulator's message."""
    from vststream.errors import VstStreamError
    from vststream.sim import SimConfig, preset

    given = {
        f: getattr(args, dest) for dest, f in SIM_OPTIONS.items() if getattr(args, dest, None) is not None
    }
    if "scenario" in given:
        given["scenario"] = str(given["scenario"]).strip().lower()
    try:
        if getattr(args, "preset", None):
            return preset(args.preset, **{**given, "frames": None, "t0_us": start_us})
        return SimConfig(**{**SIM_DEFAULTS, **given, "t0_us": start_us})
    except VstStreamError as exc:
        raise SystemExit(f"emit.py: {exc}") from exc


def frame_count(args: argparse.Namespace) -> int:
    """Frames to send: ``--frames``, else the preset's count, else 0 (until interrupted)."""
    if args.frames is not None:
        return int(args.frames)
    if getattr(args, "preset", None) and args.scenario != "synthetic":
        from vststream.sim import PRESETS

        return PRESETS[args.preset].frames or 0
    return 0


def sim_frames(args: argparse.Namespace, start_us: int) -> FrameSource:
    """Frames from ``vststream.sim``: ``--model`` (.vst/.vsk paths separated by commas, default the
    bundled demo) and ``sim_config(args)``; with ``--truth`` each frame carries ``sim.truth_json``."""
    from vststream.errors import VstStreamError
    from vststream.sim import Simulator, load_model, truth_json

    cfg = sim_config(args, start_us)
    try:
        simulator = Simulator(load_model(args.model), cfg)
    except (VstStreamError, OSError) as exc:
        raise SystemExit(f"emit.py: {exc}") from exc
    with_truth = bool(args.truth)

    def make(i: int) -> EmitFrame:
        f = simulator.frame(i)
        ids = f.to_marker_frame(with_ids=True).ids if args.ids else None
        line = truth_json(f) if with_truth else None
        return EmitFrame(
            points=f.points, frame=f.frame, t_capture_us=f.t_capture_us, ids=ids, truth_line=line
        )

    return make


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind != "f":
            return obj.tolist()
        out = obj.astype(object)
        out[~np.isfinite(obj)] = None  # JSON has no NaN: a missing value is null
        return out.tolist()
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if hasattr(obj, "__dataclass_fields__"):
        return {k: _jsonable(getattr(obj, k)) for k in obj.__dataclass_fields__}
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


# -- transports -------------------------------------------------------------------------------------


class Sender(Protocol):
    def send(self, f: EmitFrame) -> None: ...
    def close(self) -> None: ...


class UdpSender:
    def __init__(self, to: str) -> None:
        host, _, port = to.rpartition(":")
        host = host.strip("[]") or "127.0.0.1"
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.addr = (host, int(port))
        self.sock = socket.socket(family, socket.SOCK_DGRAM)

    def send(self, f: EmitFrame) -> None:
        msg = vstm.encode(f.points, frame=f.frame, t_capture_us=f.t_capture_us, ids=f.ids)
        self.sock.sendto(msg, self.addr)

    def close(self) -> None:
        self.sock.close()


def _host_connected(master_fd: int) -> bool:
    p = select.poll()
    p.register(master_fd, select.POLLHUP)
    return not any(ev & select.POLLHUP for _, ev in p.poll(0))


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def _wait_input_consumed(master_fd: int, device: str, timeout_s: float) -> None:
    """Wait until a new reader has flushed or read its input (pyserial flushes right after opening).

    One idle 0x00 byte (ignored by the decoder) goes in; once the tty's input queue is empty again,
    the reader's flush is behind us and nothing sent from now on is thrown away.
    """
    try:
        probe = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError:
        time.sleep(timeout_s)
        return
    try:
        _write_all(master_fd, b"\x00")
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            waiting = struct.unpack("i", fcntl.ioctl(probe, termios.FIONREAD, b"\0\0\0\0"))[0]
            if waiting == 0:
                return
            time.sleep(0.005)
    finally:
        os.close(probe)


class PtySerialSender:
    """Streams COBS frames into a new pty; waits for a reader to open the other end."""

    def __init__(self, settle_s: float = 5.0) -> None:
        self.master, slave = pty.openpty()
        tty.setraw(slave)
        self.device = os.ttyname(slave)
        os.close(slave)
        self.settle_s = settle_s
        self._connected = False

    def _wait_reader(self) -> None:
        while not _host_connected(self.master):
            self._connected = False
            time.sleep(0.02)
        if not self._connected:
            _wait_input_consumed(self.master, self.device, self.settle_s)
            self._connected = True

    def send(self, f: EmitFrame) -> None:
        self._wait_reader()
        msg = vstm.encode(f.points, frame=f.frame, t_capture_us=f.t_capture_us, ids=f.ids)
        with contextlib.suppress(OSError):
            _write_all(self.master, serial_stream.encode_serial(msg))

    def linger(self, seconds: float) -> None:
        """Keep the pty open until the reader leaves or ``seconds`` pass (so it can drain)."""
        end = time.monotonic() + seconds
        while time.monotonic() < end and _host_connected(self.master):
            time.sleep(0.02)

    def close(self) -> None:
        with contextlib.suppress(OSError):
            os.close(self.master)


class DeviceSerialSender:
    def __init__(self, device: str, baud: int) -> None:
        import serial

        self.port = serial.Serial(device, baudrate=baud)

    def send(self, f: EmitFrame) -> None:
        msg = vstm.encode(f.points, frame=f.frame, t_capture_us=f.t_capture_us, ids=f.ids)
        self.port.write(serial_stream.encode_serial(msg))

    def close(self) -> None:
        self.port.flush()
        self.port.close()


class SlcanPtySender:
    def __init__(self) -> None:
        from slcan_emulator import SlcanEmulator

        self.emu = SlcanEmulator.on_new_pty()
        self.device = self.emu.device
        self.emu.start()

    def send(self, f: EmitFrame) -> None:
        while not self.emu.wait_open(0.1):
            pass
        msgs = can_frames.encode_can(f.points, frame=f.frame, t_capture_us=f.t_capture_us, ids=f.ids)
        with contextlib.suppress(OSError):
            self.emu.send_many(msgs)

    def linger(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end and self.emu.is_open.is_set():
            time.sleep(0.02)

    def close(self) -> None:
        self.emu.close()


class CanBusSender:
    """Any python-can interface (``virtual`` is per process: use it from the same process)."""

    def __init__(self, interface: str, channel: str, bitrate: int | None = None, bus: Any = None) -> None:
        import can

        self._can = can
        kwargs: dict[str, Any] = {}
        if bitrate:
            kwargs["bitrate"] = bitrate
        self.bus = bus if bus is not None else can.Bus(interface=interface, channel=channel, **kwargs)
        self._own = bus is None

    def send(self, f: EmitFrame) -> None:
        for aid, data in can_frames.encode_can(
            f.points, frame=f.frame, t_capture_us=f.t_capture_us, ids=f.ids
        ):
            msg = self._can.Message(arbitration_id=aid, data=data, is_extended_id=True)
            for _ in range(1000):
                try:
                    self.bus.send(msg, timeout=0.1)
                    break
                except self._can.CanOperationError:  # transmit buffer full: wait for the bus
                    time.sleep(0.001)

    def close(self) -> None:
        if self._own:
            self.bus.shutdown()


class RecordSender:
    def __init__(self, path: str, start_us: int) -> None:
        self.writer = recording.RecordingWriter(path, start_us)

    def send(self, f: EmitFrame) -> None:
        self.writer.write(vstm.encode(f.points, frame=f.frame, t_capture_us=f.t_capture_us, ids=f.ids))

    def close(self) -> None:
        self.writer.close()


# -- main loop --------------------------------------------------------------------------------------


def frames_to_send(source: FrameSource, n_frames: int) -> Iterator[EmitFrame]:
    i = 0
    while n_frames <= 0 or i < n_frames:
        yield source(i)
        i += 1


def stream(
    sender: Sender,
    source: FrameSource,
    *,
    n_frames: int,
    rate_hz: float,
    fast: bool,
    truth_path: str | None = None,
    late_ms: list[float] | None = None,
    pregenerate: bool = False,
    restamp: bool = False,
) -> int:
    """Send ``n_frames`` (0 = until interrupted) paced at ``rate_hz`` unless ``fast``; returns frames sent.

    ``truth_path`` gets one JSON line per frame sent: the frame's ``truth_line`` (the simulator's
    ``truth_json``) or, for other sources, frame, capture time, points and ``truth``. ``late_ms``
    (paced) gets each frame's send time behind its schedule, in ms: late frames reach the receiver
    bunched together, which a receiver then works off one after the other.

    ``pregenerate`` (with ``n_frames`` > 0): every frame is made before the first is sent, and the
    garbage collector rests while sending, so the pacing is a steady clock (as a camera system's)
    rather than one that waits for the simulation; ``restamp`` then moves the capture times so
    that frame 0 is captured when it is sent (the command line does so unless ``--start-us`` or
    ``--truth`` fixes them)."""
    truth = open(truth_path, "wb") if truth_path else None  # noqa: SIM115
    sent = 0
    frames: Iterable[EmitFrame] = frames_to_send(source, n_frames)
    gc_was = gc.isenabled()
    shift = 0
    if pregenerate and n_frames > 0:
        made = list(frames)
        frames = made
        gc.collect()
        gc.disable()
        if restamp and made:  # taken just before the first send; applied as each frame goes
            shift = now_us() - made[0].t_capture_us
    t0 = time.monotonic()
    try:
        for f in frames:
            if not fast:
                due = t0 + sent / rate_hz
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                if late_ms is not None:
                    late_ms.append(max(time.monotonic() - due, 0.0) * 1000.0)
            if shift:
                f = replace(f, t_capture_us=f.t_capture_us + shift)
            sender.send(f)
            if truth is not None:
                if f.truth_line is not None:
                    truth.write(f.truth_line)
                else:
                    row = {
                        "frame": f.frame,
                        "t_capture_us": f.t_capture_us,
                        "points": f.points.tolist(),
                        **f.truth,
                    }
                    truth.write(json.dumps(_jsonable(row)).encode() + b"\n")
            sent += 1
    finally:
        if gc_was:
            gc.enable()
        if truth is not None:
            truth.close()
    return sent


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="emit.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--transport", choices=["udp", "serial", "can"], default=None)
    p.add_argument("--to", default="127.0.0.1:9000", help="UDP destination HOST:PORT ([::1]:PORT for IPv6)")
    p.add_argument(
        "--pty", action="store_true", help="serial/slcan: create a pseudo-terminal and print its name"
    )
    p.add_argument("--device", help="serial device to write to")
    p.add_argument("--baud", type=int, default=921_600)
    p.add_argument(
        "--interface", default="virtual", help="python-can interface (slcan, virtual, socketcan, ...)"
    )
    p.add_argument("--channel", default="ch0")
    p.add_argument("--bitrate", type=int, default=None)
    p.add_argument("--record", metavar="TAKE.vstm", help="write a .vstm recording instead of sending")
    from vststream.sim import PRESETS, SCENARIOS

    p.add_argument(
        "--model", default=None, help="a .vst/.vsk, several separated by commas (default: the demo)"
    )
    p.add_argument(
        "--preset",
        choices=list(PRESETS),
        default=None,
        help="a named simulator configuration (vststream.sim.PRESETS); the options given override it,"
        " and its frame count applies unless --frames is given",
    )
    p.add_argument(
        "--scenario",
        default=None,
        help=f"simulator scenario ({'|'.join(SCENARIOS)}; default walk or the preset's),"
        " or 'synthetic' for a plain point cloud",
    )
    p.add_argument("--points", type=int, default=40, help="points per frame (synthetic scenario)")
    p.add_argument("--ids", action="store_true", help="send marker ids (as a labeled source would)")
    p.add_argument("--rate", type=float, default=None, help="Hz (default 240 or the preset's)")
    p.add_argument("--fast", action="store_true", help="do not pace; capture times stay 1/rate apart")
    p.add_argument(
        "--frames",
        type=int,
        default=None,
        help="frames to send (0 = until interrupted; default the preset's count, else 0)",
    )
    p.add_argument("--noise", type=float, default=None, help="mm, sd per axis (default 1.0 or the preset's)")
    p.add_argument(
        "--soft-tissue",
        type=float,
        default=None,
        help="mm RMS soft-tissue offsets (default 0 or the preset's)",
    )
    p.add_argument(
        "--occlusion", type=float, default=None, help="fraction hidden (default 0.1 or the preset's)"
    )
    p.add_argument(
        "--occlusion-mode", choices=["random", "bursty"], default=None, help="default bursty or the preset's"
    )
    p.add_argument(
        "--ghosts", type=int, default=None, help="ghosts per frame anywhere (default 3 or the preset's)"
    )
    p.add_argument(
        "--ghosts-near",
        type=int,
        default=None,
        help="ghosts per frame near markers (default 0 or the preset's)",
    )
    p.add_argument(
        "--subjects", type=int, default=None, help="subjects made from one model (default 1 or the preset's)"
    )
    p.add_argument("--seed", type=int, default=None, help="default 1 or the preset's")
    p.add_argument("--truth", metavar="truth.jsonl", default=None)
    p.add_argument("--start-us", type=int, default=None, help="capture time of frame 0 (default: now)")
    p.add_argument("--pregenerate", action="store_true",
                   help="make every frame (--frames) before sending the first: steady pacing, as a camera's")
    p.add_argument(
        "--linger", type=float, default=5.0, help="pty modes: seconds to keep the pty open at the end"
    )
    return p


def make_sender(args: argparse.Namespace, start_us: int) -> Sender:
    if args.record:
        return RecordSender(args.record, start_us)
    if args.transport == "udp":
        return UdpSender(args.to)
    if args.transport == "serial":
        if args.pty:
            s = PtySerialSender()
            print(f"serial device: {s.device}", flush=True)
            return s
        if not args.device:
            raise SystemExit("emit.py: --transport serial needs --pty or --device DEV")
        return DeviceSerialSender(args.device, args.baud)
    if args.transport == "can":
        if args.interface == "slcan" and args.pty:
            c = SlcanPtySender()
            print(f"slcan device: {c.device}", flush=True)
            return c
        return CanBusSender(args.interface, args.channel, args.bitrate)
    raise SystemExit("emit.py: give --transport udp|serial|can or --record FILE")


def run(args: argparse.Namespace, source: FrameSource | None = None) -> int:
    start_us = now_us() if args.start_us is None else args.start_us
    rate_hz = float(args.rate if args.rate is not None else SIM_DEFAULTS["rate_hz"])
    if source is None:
        if args.scenario == "synthetic":
            if args.preset:
                raise SystemExit("emit.py: --preset is for the simulator, not --scenario synthetic")
            seed = int(args.seed if args.seed is not None else SIM_DEFAULTS["seed"])
            source = synthetic_frames(
                n_points=args.points, seed=seed, rate_hz=rate_hz, start_us=start_us, with_ids=args.ids
            )
        else:
            rate_hz = sim_config(args, start_us).rate_hz
            source = sim_frames(args, start_us)
    n_frames = frame_count(args)
    sender = make_sender(args, start_us)
    # per-frame lateness for the summary at the end: only for a bounded run (an endless emitter,
    # the compose simulator, would keep a float a frame for ever)
    late: list[float] | None = [] if n_frames > 0 else None
    try:
        sent = stream(
            sender, source, n_frames=n_frames, rate_hz=rate_hz, fast=args.fast, truth_path=args.truth, late_ms=late,
            pregenerate=args.pregenerate, restamp=args.start_us is None and not args.truth,
        )
        linger = getattr(sender, "linger", None)
        if linger is not None:
            linger(args.linger)
    except KeyboardInterrupt:
        return 130
    finally:
        sender.close()
    print(f"sent {sent} frames", file=sys.stderr, flush=True)
    if late:
        v = sorted(late)
        p50, p99 = v[len(v) // 2], v[min(len(v) - 1, int(0.99 * len(v)))]
        print(f"send lateness ms p50 {p50:.3f} p99 {p99:.3f} max {v[-1]:.3f}", file=sys.stderr, flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
