"""End-to-end benchmark: the real daemon, fed over UDP by simulators/emit.py, read by WebSocket clients
in another process on loopback. Prints the figures of issue 5's Targets section.

    python benchmarks/bench_e2e.py                      # every scenario, short (10 s each, soak 20 s)
    python benchmarks/bench_e2e.py --only 240x1 --seconds 20
    python benchmarks/bench_e2e.py --only soak --soak-seconds 300   # the 5-minute soak
    python benchmarks/bench_e2e.py --clients-impl raw   # a minimal RFC 6455 reader (cheaper per message)
    python benchmarks/bench_e2e.py --only 1000x10 --profile-daemon /tmp/d.prof   # where the daemon's time goes
    python benchmarks/bench_e2e.py --busy-poll          # the daemon spins between frames (pipeline.busy_poll)
    python benchmarks/bench_e2e.py --busy-poll-above-hz 0   # ... never, not even at 1 kHz (the default spins from 500 Hz)
    python benchmarks/bench_e2e.py --pin-daemon 0       # the daemon alone on CPU 0, emitter and clients elsewhere
    python benchmarks/bench_e2e.py --repeats 3          # each scenario three times, then how many runs met the target

Scenarios: ``240x1`` (240 Hz, 1 client), ``1000x10``, ``240x200``, ``soak`` (120 Hz, 500 clients, RSS at
start and end), ``stall`` (1000 Hz, 9 readers + 1 client that stops reading after 500 frames).

One emitter run per scenario: ``--warmup-seconds`` of frames (the labeler boots on the subject),
then the measured window; every figure covers the window's frame numbers only. (Restarting the
emitter for the window made the subject jump, and the ~100 ms re-boot fell inside the window.)
The emitter makes every frame before it sends the first (``emit.py --pregenerate``), so its
pacing is a steady clock as a camera system's is: making each frame just before sending it
(``--emitter-lazy``, how this benchmark ran before 2026-12-15) left it 3 ms behind its schedule
at p99 at 1 kHz (up to 14 ms), and the bunched frames it then sent counted against the daemon.
``emitter_send_late_ms_p50_p99_max`` reports the emitter's own lateness.

Figures per scenario: frames sent by the emitter, received and published by the daemon (the rest
were dropped by the latest-wins stage in front of label+solve, counted in /metrics), delivered to
the worst client (÷ emitted), the server's receive→publish latency ``latency_us.total``
(p50/p99/p99.9/max over every frame every client got) and every stage of ``latency_us`` (from one
client), the fan-out per frame (``/metrics`` stage ``fanout``, bucket bounds), how far the daemon
fell behind the emitter (which also sees datagrams waiting in the socket buffer), publish→client
latency, GC collections, daemon CPU and RSS, and ``target``: whether the run met issue 5's target
for the scenario (the worst client's share and the p99; ``TARGETS``). With ``--repeats N`` a last
line per scenario says how many of the N runs met it, with the median p99. Both processes share
this 2-core machine with the emitter (and with other sessions): the figures are what this machine
gave; quote medians of runs.
"""

from __future__ import annotations

import argparse
import array
import asyncio
import base64
import json
import os
import re
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
EMIT = ROOT / "simulators" / "emit.py"
FRAME_RE = re.compile(rb'"frame":(\d+)')
TOTAL_RE = re.compile(rb'"total":(\d+)')
PUB_RE = re.compile(rb'"t_publish_us":(\d+)')
CAP_RE = re.compile(rb'"t_capture_us":(\d+)')
LAT_RE = re.compile(rb'"latency_us":(\{[^}]*\})')
#: the bytes of a message the clients read: every field above comes before ``subjects``
HEAD = 400


# ------------------------------------------------------------------------------------------------
# client process


def _probe_client(stall: bool, n_clients: int) -> int:
    """The client whose per-stage latencies are kept (not the one that stalls)."""
    return 1 if stall and n_clients > 1 else 0


def _parse(data: bytes) -> tuple[int, int, int, int]:
    """Frame number, latency_us.total, t_publish_us, t_capture_us of a frame message (-1 = absent;
    frame -1: not a frame message)."""
    head = data[:HEAD]
    m = FRAME_RE.search(head)
    if m is None or not head.startswith(b'{"type":"frame"'):
        return (-1, -1, -1, -1)
    t, p, c = TOTAL_RE.search(head), PUB_RE.search(head), CAP_RE.search(head)
    return (int(m.group(1)), int(t.group(1)) if t else -1, int(p.group(1)) if p else -1, int(c.group(1)) if c else -1)


class _RawClient(asyncio.BufferedProtocol):
    """A minimal RFC 6455 client: handshake, unmasked server frames, answers ping and close.

    The kernel copies each read into one buffer kept for the connection (``BufferedProtocol``:
    ``recv_into``), and a message's handler gets only its first ``HEAD`` bytes, which hold every
    field the benchmark reads. With ``asyncio.Protocol`` every read allocated a new 256 KiB
    ``bytes`` and each message was copied twice more: at 200 clients x 240 Hz that made this
    process about as busy as the daemon it measures, on the same two cores.
    """

    def __init__(self, on_message: object, done: asyncio.Future[None]) -> None:
        self.mem = bytearray(1 << 18)
        self.start = 0  # first unparsed byte
        self.end = 0  # end of the bytes received
        self.handshaken = False
        self.on_message = on_message
        self.done = done
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport

    def get_buffer(self, sizehint: int) -> memoryview:
        free = len(self.mem) - self.end
        if free < 65536:
            pending = self.end - self.start
            if self.start and pending + 65536 <= len(self.mem):
                self.mem[:pending] = self.mem[self.start : self.end]  # move the partial message to the front
            else:
                self.mem = self.mem[self.start : self.end] + bytearray(max(len(self.mem), pending + 65536))
            self.start, self.end = 0, pending
        return memoryview(self.mem)[self.end :]

    def buffer_updated(self, nbytes: int) -> None:
        self.end += nbytes
        buf = self.mem
        if not self.handshaken:
            end = buf.find(b"\r\n\r\n", self.start, self.end)
            if end < 0:
                return
            if not buf.startswith(b"HTTP/1.1 101", self.start):
                self.transport.close()  # type: ignore[union-attr]
                return
            self.start = end + 4
            self.handshaken = True
        off, stop = self.start, self.end
        while True:
            if stop - off < 2:
                break
            b0, b1 = buf[off], buf[off + 1]
            ln = b1 & 0x7F
            hdr = 2
            if ln == 126:
                if stop - off < 4:
                    break
                ln = struct.unpack_from("!H", buf, off + 2)[0]
                hdr = 4
            elif ln == 127:
                if stop - off < 10:
                    break
                ln = struct.unpack_from("!Q", buf, off + 2)[0]
                hdr = 10
            if stop - off < hdr + ln:
                break
            p0 = off + hdr
            off = p0 + ln
            op = b0 & 0x0F
            if op in (1, 2):
                self.on_message(bytes(buf[p0 : p0 + min(ln, HEAD)]))  # type: ignore[operator]
            elif op == 9:
                self._send(0xA, bytes(buf[p0:off]))
            elif op == 8:
                self._send(0x8, bytes(buf[p0 : p0 + 2]))
                self.transport.close()  # type: ignore[union-attr]
        if off == stop:
            self.start = self.end = 0
        else:
            self.start = off

    def _send(self, op: int, payload: bytes) -> None:
        mask = os.urandom(4)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.transport.write(bytes([0x80 | op, 0x80 | len(payload)]) + mask + masked)  # type: ignore[union-attr]

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.done.done():
            self.done.set_result(None)


async def _client_main(args: argparse.Namespace) -> None:
    n = args.n_clients
    # per client, per frame message: frame number, latency_us.total, publish→receive (µs)
    # compact (8 bytes a value, no int objects): 500 clients x 72 000 frames of a 10-minute soak
    # would otherwise hold ~150 million Python ints in this process
    frames = [array.array("q") for _ in range(n)]
    totals = [array.array("q") for _ in range(n)]
    e2e = [array.array("q") for _ in range(n)]
    cap = [array.array("q") for _ in range(n)]  # publish − capture (µs): includes the socket queue
    stages: list[tuple[int, dict[str, int]]] = []  # (frame, latency_us) of the probe client
    stall_after = args.stall_after
    probe = _probe_client(stall_after > 0, n)
    conns: list[object] = []

    seen: dict[bytes, tuple[int, int, int, int]] = {}

    def handler(i: int, stall: bool) -> object:
        def on_message(data: bytes) -> None:  # data: the message's first HEAD bytes
            t_rx = time.time_ns() // 1000
            # every client of a scenario gets the same bytes for a frame: parse them once
            parsed = seen.get(data)
            if parsed is None:
                parsed = _parse(data)
                if len(seen) > 4096:
                    seen.clear()
                seen[data] = parsed
            fr, total, pub, capture = parsed
            if fr < 0:
                return
            frames[i].append(fr)
            totals[i].append(total)
            e2e[i].append(t_rx - pub if pub >= 0 else -1)
            cap[i].append(pub - capture if pub >= 0 and capture >= 0 else -1)
            if i == probe:
                lat = LAT_RE.search(data)
                if lat:
                    stages.append((fr, json.loads(lat.group(1))))
            if stall and len(frames[i]) == stall_after:
                tr = conns[i]
                (tr.transport if hasattr(tr, "transport") else tr).pause_reading()  # type: ignore[attr-defined]

        return on_message

    loop = asyncio.get_running_loop()
    if args.clients_impl == "raw":
        for i in range(n):
            done: asyncio.Future[None] = loop.create_future()
            tr, _proto = await loop.create_connection(
                lambda i=i, done=done: _RawClient(handler(i, i == 0 and stall_after > 0), done), "127.0.0.1", args.port
            )
            key = base64.b64encode(os.urandom(16)).decode()
            tr.write(
                f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{args.port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode()
            )
            conns.append(tr)
        tasks: list[asyncio.Task[None]] = []
    else:
        from websockets.asyncio.client import connect

        tasks = []
        for i in range(n):
            # connect one at a time so conns[i] is client i
            ws = await connect(f"ws://127.0.0.1:{args.port}", compression=None, max_size=None, open_timeout=60)
            conns.append(ws)

            async def reader(ws: object = ws, i: int = i) -> None:
                on_message = handler(i, i == 0 and stall_after > 0)
                try:
                    async for msg in ws:  # type: ignore[attr-defined]
                        on_message((msg if isinstance(msg, bytes) else msg.encode())[:HEAD])
                except Exception:
                    pass

            tasks.append(asyncio.create_task(reader()))
    print("READY", flush=True)
    await loop.run_in_executor(None, sys.stdin.readline)  # the parent says when to stop
    for c in conns:
        tr = c.transport if hasattr(c, "transport") else c  # type: ignore[attr-defined]
        tr.abort()  # type: ignore[attr-defined]
    for t in tasks:
        t.cancel()
    # the per-frame values go through a file (one array each, clients one after another), the rest
    # as one JSON line
    counts = [len(f) for f in frames]
    np.savez(args.result_file, counts=np.array(counts, dtype=np.int64),
             **{k: np.concatenate([np.frombuffer(a, dtype=np.int64) for a in v]) if n else np.zeros(0, np.int64)
                for k, v in (("frames", frames), ("totals", totals), ("e2e", e2e), ("cap", cap))})
    out = {"stages": stages}
    sys.stdout.write("RESULT " + json.dumps(out) + "\n")
    sys.stdout.flush()


# ------------------------------------------------------------------------------------------------
# driver


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _preempted(pid: int) -> int:
    """How often the daemon's main thread (the event loop) lost its CPU while it could run:
    ``nonvoluntary_ctxt_switches`` (another task was woken onto its core and preempted it)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("nonvoluntary_ctxt_switches:"):
            return int(line.split()[1])
    return -1


def _cpu_s(pid: int) -> float:
    parts = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")


def _metrics(port: int) -> dict[str, float]:
    body = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    out: dict[str, float] = {}
    for line in body.splitlines():
        if line and not line.startswith("#"):
            name, _, v = line.rpartition(" ")
            out[name] = float(v)
    return out


def _hist_quantile(m0: dict[str, float], m1: dict[str, float], family: str, q: float, labels: str = "") -> float:
    """q-quantile (upper bucket bound) of a histogram's observations between two scrapes;
    ``labels``: the series' other labels as rendered after ``le`` (``stage="fanout"``)."""
    prefix = family + '_bucket{le="'
    suffix = '",' + labels + "}" if labels else '"}'
    rows = []
    for k, v in m1.items():
        if k.startswith(prefix) and k.endswith(suffix):
            le = k[len(prefix):-len(suffix)]
            rows.append((float("inf") if le == "+Inf" else float(le), v - m0.get(k, 0.0)))
    rows.sort()
    if not rows or rows[-1][1] <= 0:
        return float("nan")
    target = q * rows[-1][1]
    for le, c in rows:
        if c >= target:
            return le
    return float("inf")


def _pcts(values: np.ndarray, qs: tuple[float, ...]) -> list[float]:
    return [round(float(np.percentile(values, q)), 3) for q in qs] if values.size else []


def _pinned(args: argparse.Namespace, *, daemon: bool) -> Callable[[], None] | None:
    """``--pin-daemon CPU``: the daemon runs on that CPU alone, the emitter and the clients on the
    others (Linux ``sched_setaffinity``), so the daemon's figures are not the machine's contention.
    ``--daemon-nice N``: the daemon's scheduling priority (negative: ahead of the clients)."""
    pin_cpus: set[int] | None = None
    if args.pin_daemon is not None and hasattr(os, "sched_setaffinity"):
        cpu = int(args.pin_daemon)
        others = sorted(os.sched_getaffinity(0) - {cpu}) or [cpu]
        pin_cpus = {cpu} if daemon else set(others)
    nice = int(args.daemon_nice) if daemon and args.daemon_nice else 0
    if pin_cpus is None and not nice:
        return None

    def pin() -> None:
        if pin_cpus is not None:
            os.sched_setaffinity(0, pin_cpus)
        if nice:
            os.setpriority(os.PRIO_PROCESS, 0, nice)  # a negative value needs CAP_SYS_NICE (root)

    return pin


def run_scenario(name: str, rate: int, n_clients: int, seconds: float, args: argparse.Namespace,
                 stall: bool = False) -> dict[str, object]:
    """One scenario. The emitter runs once, without a break: ``--warmup-seconds`` of frames first
    (the labeler boots on the subject, the kernels and caches warm up), then the measured window.
    Figures cover the frames of the window only (frame numbers ``warm`` .. ``warm + n - 1``), so
    the subject's boot (~100 ms of label + solve, once per stream) is outside them."""
    src_port = _free_port(socket.SOCK_DGRAM)
    fd, result_file = tempfile.mkstemp(prefix="bench_e2e_clients_", suffix=".npz")
    os.close(fd)
    ws_port = _free_port(socket.SOCK_STREAM)
    env = {k: v for k, v in os.environ.items() if not k.startswith("VSTSTREAM_")}
    env["VSTSTREAM_PIPELINE_PROCESSING"] = args.processing
    env["VSTSTREAM_PIPELINE_QUEUE_FRAMES"] = str(args.queue_frames)
    env["VSTSTREAM_PIPELINE_BUSY_POLL"] = "true" if args.busy_poll else "false"
    if args.busy_poll_above_hz is not None:
        env["VSTSTREAM_PIPELINE_BUSY_POLL_ABOVE_HZ"] = str(args.busy_poll_above_hz)
    if args.stale_after_ms is not None:
        env["VSTSTREAM_PIPELINE_STALE_AFTER_MS"] = str(args.stale_after_ms)
    if args.cpu_latency_us is not None:
        env["VSTSTREAM_PIPELINE_CPU_LATENCY_US"] = str(args.cpu_latency_us)
    prefix = ["-m", "cProfile", "-o", args.profile_daemon] if args.profile_daemon else []
    daemon = subprocess.Popen(
        [sys.executable, *prefix, "-m", "vststream", "serve", "--source", f"udp://127.0.0.1:{src_port}",
         "--ws", f"127.0.0.1:{ws_port}", "--log-level", "warning"],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        preexec_fn=_pinned(args, daemon=True),
    )
    warm = int(rate * args.warmup_seconds)
    n_frames = int(rate * seconds)
    emit: subprocess.Popen[bytes] | None = None
    in_force: int | None = None
    try:
        for _ in range(600):
            try:
                with socket.create_connection(("127.0.0.1", ws_port), timeout=0.2):
                    break
            except OSError:
                time.sleep(0.1)
        clients = subprocess.Popen(
            [sys.executable, __file__, "--client-mode", "--port", str(ws_port), "--n-clients", str(n_clients),
             "--clients-impl", args.clients_impl, "--stall-after", "500" if stall else "0",
             "--result-file", result_file, "--profile-clients", args.profile_clients],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, preexec_fn=_pinned(args, daemon=False),
        )
        assert clients.stdout is not None and clients.stdin is not None
        line = clients.stdout.readline()
        assert line.startswith("READY"), line
        time.sleep(0.5)
        emit_err = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115  # its send lateness, read at the end
        emit = subprocess.Popen(
            [sys.executable, str(EMIT), "--transport", "udp", "--to", f"127.0.0.1:{src_port}", "--scenario", "walk",
             "--ghosts", "3", "--rate", str(rate), "--frames", str(warm + n_frames), "--seed", "1",
             *([] if args.emitter_lazy else ["--pregenerate"])],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=emit_err, preexec_fn=_pinned(args, daemon=False),
        )
        # the window starts when the daemon has received the warm-up frames
        m0 = _metrics(ws_port)
        while emit.poll() is None:
            m0 = _metrics(ws_port)
            if sum(v for k, v in m0.items() if k.startswith("vststream_frames_in_total")) >= warm:
                break
            time.sleep(0.02)
        rss0, cpu0, t0 = _rss_mb(daemon.pid), _cpu_s(daemon.pid), time.monotonic()
        in_force = _cpu_latency_in_force()
        ccpu0, pre0 = _cpu_s(clients.pid), _preempted(daemon.pid)
        rss_mid = []
        while emit.poll() is None:
            time.sleep(1.0)
            rss_mid.append(_rss_mb(daemon.pid))
        wall = time.monotonic() - t0
        assert emit.returncode == 0, f"emitter exited with {emit.returncode}"
        emit_err.seek(0)
        emit_late = [float(x) for line in emit_err for x in line.split()[4::2] if line.startswith("send lateness")]
        emit_err.close()
        time.sleep(1.0)
        cpu1, rss1, ccpu1 = _cpu_s(daemon.pid), _rss_mb(daemon.pid), _cpu_s(clients.pid)
        pre1 = _preempted(daemon.pid)
        m1 = _metrics(ws_port)
        clients.stdin.write("stop\n")
        clients.stdin.flush()
        res_line = ""
        for line in clients.stdout:
            if line.startswith("RESULT "):
                res_line = line
                break
        clients.wait(timeout=60)
        res = json.loads(res_line[7:])
        with np.load(result_file) as z:
            bounds = np.concatenate([[0], np.cumsum(z["counts"])])
            for key in ("frames", "totals", "e2e", "cap"):
                whole = z[key]  # each z[key] reads the file again: once per key
                res[key] = [whole[bounds[i] : bounds[i + 1]] for i in range(n_clients)]
    finally:
        if os.path.exists(result_file):
            os.unlink(result_file)
        if emit is not None and emit.poll() is None:
            emit.kill()
        daemon.terminate()
        try:
            daemon.wait(timeout=10)
        except subprocess.TimeoutExpired:
            daemon.kill()

    def d(key: str) -> float:
        return m1.get(key, 0.0) - m0.get(key, 0.0)

    lo, hi = warm, warm + n_frames
    published = d("vststream_frames_out_total")
    sent_in = sum(v for k, v in m1.items() if k.startswith("vststream_frames_in_total")) - sum(
        v for k, v in m0.items() if k.startswith("vststream_frames_in_total"))
    readers = list(range(1, n_clients)) if stall else list(range(n_clients))
    tot_l: list[np.ndarray] = []
    e2e_l: list[np.ndarray] = []
    cap_l: list[np.ndarray] = []
    per_client = []
    for i in readers:
        fr = res["frames"][i]
        inside = (fr >= lo) & (fr < hi)
        per_client.append(int(np.unique(fr[inside]).size))
        tot_l.append(res["totals"][i][inside])
        e2e_l.append(res["e2e"][i][inside])
        cap_l.append(res["cap"][i][inside])

    def valid_ms(parts: list[np.ndarray]) -> np.ndarray:
        v = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
        return v[v >= 0].astype(float) / 1000.0

    tot, e2e, capl = valid_ms(tot_l), valid_ms(e2e_l), valid_ms(cap_l)
    stage_vals: dict[str, list[int]] = {}
    for fr_no, lat in res["stages"]:
        if lo <= fr_no < hi:
            for k, v in lat.items():
                stage_vals.setdefault(k, []).append(int(v))
    worst = min(per_client) if per_client else 0
    out: dict[str, object] = {
        "scenario": name, "rate_hz": rate, "clients": n_clients, "busy_poll": bool(args.busy_poll),
        "pin_daemon": args.pin_daemon,
        "daemon_nice": args.daemon_nice,
        "stale_after_ms": args.stale_after_ms,
        "busy_poll_above_hz": args.busy_poll_above_hz,
        "cpu_latency_us": args.cpu_latency_us, "cpu_latency_in_force_us": in_force,
        "emitter_pregenerated": not args.emitter_lazy,
        "seconds": round(wall, 1),
        "load_avg_1m": round(os.getloadavg()[0], 2),
        "emitted": n_frames, "received_by_daemon": int(sent_in), "published": int(published),
        "process_drops": int(d('vststream_dropped_total{stage="process"}')),
        "stale_drops": int(d("vststream_stale_dropped_total")),
        # the labeler's events in the window (boots, gap boots, re-initialisations...): what a
        # slow frame of the solve stage was doing
        "labeler_events": {
            k.split('event="', 1)[1].split('"', 1)[0]: int(d(k))
            for k in m1 if k.startswith("vststream_subject_events_total{") and d(k)
        },
        "worst_client_frames": worst,
        "worst_client_pct_of_emitted": round(100.0 * worst / n_frames, 3) if n_frames else 0.0,
        "ws_client_drops": int(d("vststream_ws_client_dropped_total")),
        # clients the server aborted because they stopped reading (the stall scenario's one, or a
        # client process that could not keep up)
        "ws_clients_aborted": int(d("vststream_ws_stalled_total")),
        "total_ms_p50_p99_p999_max": _pcts(tot, (50, 99, 99.9, 100)),
        "publish_to_client_ms_p50_p99": _pcts(e2e, (50, 99)),
        # publish − capture time, less its smallest value (the emitter's capture clock starts before
        # its first send): shows how far the daemon fell behind the emitter, including the time a
        # datagram waited in the socket buffer, which latency_us (from the receive stamp) cannot see
        "behind_emitter_ms_p50_p99_max": _pcts(capl - capl.min(), (50, 99, 100)) if capl.size else [],
        # the emitter's own send time behind its schedule (warm-up included): late frames arrive
        # bunched, and the daemon works them off one after another
        "emitter_send_late_ms_p50_p99_max": emit_late,
        "stage_ms_p50_p99": {
            k: _pcts(np.array(v) / 1000.0, (50, 99)) for k, v in stage_vals.items()
        },
        "fanout_ms_p50_p99_bucket": [
            _hist_quantile(m0, m1, "vststream_stage_latency_us", q, 'stage="fanout"') / 1000.0 for q in (0.5, 0.99)
        ],
        "inline_frames": int(d("vststream_frames_inline_total")),
        "direct_frames": int(d("vststream_frames_direct_total")),
        "loop_lag_ms_p50_p99_bucket": [
            _hist_quantile(m0, m1, "vststream_loop_lag_us", q) / 1000.0 for q in (0.5, 0.99)
        ],
        "gc_collections": int(sum(v for k, v in m1.items() if k.startswith("vststream_gc_pause_us_count"))
                              - sum(v for k, v in m0.items() if k.startswith("vststream_gc_pause_us_count"))),
        # over the measured window, as the daemon's (until 2026-12-18 it was the client process's
        # whole CPU time, connecting and warm-up included, over the window)
        "client_cpu_pct": round(100.0 * (ccpu1 - ccpu0) / max(wall, 1e-9), 1),
        "daemon_cpu_pct": round(100.0 * (cpu1 - cpu0) / max(wall, 1e-9), 1),
        "daemon_preempted_per_s": round((pre1 - pre0) / max(wall, 1e-9), 1),
        "daemon_rss_mb_start_end_max": [round(rss0, 1), round(rss1, 1), round(max(rss_mid or [rss1]), 1)],
        # sampled once a second; about ten evenly spaced samples show whether it levels off or climbs
        "daemon_rss_mb_samples": [round(v, 1) for v in rss_mid[:: max(1, len(rss_mid) // 10)]],
    }
    if args.dump:
        # per frame of the probe client: frame number, latency_us.total and its stages, for plots
        probe_i = _probe_client(stall, n_clients)
        rows = {fr: lat for fr, lat in res["stages"]}
        with open(f"{args.dump}.{name}.jsonl", "w") as fh:
            for fr, tot in zip(res["frames"][probe_i], res["totals"][probe_i], strict=True):
                fh.write(json.dumps({"frame": int(fr), "total": int(tot), "stages": rows.get(int(fr), {})}) + "\n")
    if stall:
        out["stalled_client_frames"] = len(res["frames"][0])
        out["stalled_clients_aborted"] = int(m1.get("vststream_ws_stalled_total", 0.0))
    out["target"] = verdict(name, out)
    return out


#: Issue 5's targets per scenario: (fraction of emitted frames every client must get, %; receive→publish
#: p99, ms). The stall scenario's "no change in p99" for the 9 readers is read as the 1000x10 target.
TARGETS: dict[str, tuple[float, float]] = {
    "240x1": (100.0, 1.0),
    "1000x10": (99.9, 2.0),
    "240x200": (99.9, 5.0),
    "soak": (99.9, 10.0),
    "stall": (99.9, 2.0),
}


def verdict(name: str, out: dict[str, object]) -> dict[str, object]:
    """Whether one run met its scenario's target: delivery to the worst client and the p99. RSS
    (flat over the soak, bounded in the stall) is printed for reading, not judged here."""
    pct_min, p99_max = TARGETS[name]
    pct = float(out["worst_client_pct_of_emitted"])  # type: ignore[arg-type]
    tot = out["total_ms_p50_p99_p999_max"]
    p99 = float(tot[1]) if isinstance(tot, list) and len(tot) > 1 else float("inf")
    met = pct >= pct_min and p99 <= p99_max
    if name == "stall":
        met = met and int(out.get("stalled_clients_aborted", 0)) >= 1  # type: ignore[call-overload]
    return {"worst_client_pct_min": pct_min, "p99_ms_max": p99_max, "met": met}


def summary(name: str, runs: list[dict[str, object]]) -> dict[str, object]:
    """Several runs of one scenario: how many met the target, and the medians (this machine is
    shared; quote medians, not the best run)."""
    p99 = [float(r["total_ms_p50_p99_p999_max"][1]) for r in runs]  # type: ignore[index]
    pct = [float(r["worst_client_pct_of_emitted"]) for r in runs]  # type: ignore[arg-type]
    met = sum(bool(r["target"]["met"]) for r in runs)  # type: ignore[index]
    return {
        "summary": name, "runs": len(runs), "met": met,
        "p99_ms_median_min_max": [round(float(np.median(p99)), 3), min(p99), max(p99)],
        "worst_client_pct_median_min": [round(float(np.median(pct)), 3), min(pct)],
        "busy_poll": runs[0]["busy_poll"], "pin_daemon": runs[0]["pin_daemon"], "daemon_nice": runs[0]["daemon_nice"],
        "stale_after_ms": runs[0]["stale_after_ms"], "busy_poll_above_hz": runs[0]["busy_poll_above_hz"],
        "cpu_latency_us": runs[0]["cpu_latency_us"],
    }


def _cpu_latency_in_force() -> int | None:
    """The machine's CPU latency request in force while measuring (µs), None where it cannot be read."""
    if str(ROOT) not in sys.path:  # the client process never imports the package: only here
        sys.path.insert(0, str(ROOT))
    from vststream.cpu_latency import latency_in_force

    try:
        return latency_in_force()
    except OSError:
        return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--client-mode", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--n-clients", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--stall-after", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--result-file", default="", help=argparse.SUPPRESS)
    ap.add_argument("--clients-impl", choices=["websockets", "raw"], default="websockets",
                    help="client side: the websockets library, or a minimal RFC 6455 reader (cheaper)")
    ap.add_argument("--only", action="append", choices=["240x1", "1000x10", "240x200", "soak", "stall"])
    ap.add_argument("--seconds", type=float, default=10.0, help="measured seconds per scenario")
    ap.add_argument("--repeats", type=int, default=1,
                    help="run every scenario this many times (interleaved), then print a summary per scenario: "
                         "runs that met the target, median p99")
    ap.add_argument("--soak-seconds", type=float, default=20.0, help="soak duration (the target asks for 300)")
    ap.add_argument("--warmup-seconds", type=float, default=2.0,
                    help="frames emitted before the measured window (boot and warm-up), same emitter run")
    ap.add_argument("--processing", choices=["thread", "process", "inline"], default="thread")
    ap.add_argument("--emitter-lazy", action="store_true",
                    help="the emitter makes each frame just before sending it (before 2026-12-15: its own "
                         "lateness, p99 ~3 ms at 1 kHz here, bunches frames); default: all made first")
    ap.add_argument("--pin-daemon", type=int, default=None, metavar="CPU",
                    help="run the daemon alone on this CPU, the emitter and clients on the others (Linux)")
    ap.add_argument("--daemon-nice", type=int, default=0, metavar="N",
                    help="run the daemon at this nice value (e.g. -10: ahead of the clients on a shared machine; "
                         "negative needs root), as systemd's Nice= would")
    ap.add_argument("--busy-poll", action="store_true",
                    help="the daemon spins between frames (pipeline.busy_poll): no idle-CPU slowdown, one core busy")
    ap.add_argument("--busy-poll-above-hz", type=float, default=None, metavar="HZ",
                    help="pipeline.busy_poll_above_hz of the daemon (default: the daemon's, 500; 0: the event "
                         "loop idles between frames at any rate unless --busy-poll)")
    ap.add_argument("--cpu-latency-us", type=int, default=None, metavar="US",
                    help="pipeline.cpu_latency_us of the daemon (0: idle CPUs poll instead of halting; needs write "
                         "access to /dev/cpu_dma_latency; default: off)")
    ap.add_argument("--queue-frames", type=int, default=2, help="pipeline.queue_frames of the daemon")
    ap.add_argument("--stale-after-ms", type=float, default=None,
                    help="pipeline.stale_after_ms of the daemon (default: the daemon's, 20)")
    ap.add_argument("--profile-daemon", metavar="FILE", default="",
                    help="run the daemon under cProfile and write its profile to FILE (figures are then slower)")
    ap.add_argument("--dump", metavar="PREFIX", default="",
                    help="write PREFIX.SCENARIO.jsonl: every frame the probe client got, with its latency stages")
    ap.add_argument("--profile-clients", metavar="FILE", default="",
                    help="run the client process under cProfile and write its profile to FILE")
    args = ap.parse_args()
    if args.client_mode:
        if args.profile_clients:
            import cProfile

            cProfile.runctx("asyncio.run(_client_main(args))", globals(), {"args": args}, args.profile_clients)
            return 0
        asyncio.run(_client_main(args))
        return 0
    plan = {
        "240x1": (240, 1, args.seconds, False),
        "1000x10": (1000, 10, args.seconds, False),
        "240x200": (240, 200, args.seconds, False),
        "soak": (120, 500, args.soak_seconds, False),
        "stall": (1000, 10, args.seconds, True),
    }
    names = args.only or list(plan)
    runs: dict[str, list[dict[str, object]]] = {name: [] for name in names}
    for _ in range(args.repeats):
        for name in names:
            rate, n, secs, stall = plan[name]
            r = run_scenario(name, rate, n, secs, args, stall=stall)
            runs[name].append(r)
            print(json.dumps(r), flush=True)
    if args.repeats > 1:
        for name in names:
            print(json.dumps(summary(name, runs[name])), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
