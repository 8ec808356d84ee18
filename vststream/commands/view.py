"""``vststream view FILE.jsonl``: look at a recorded output file again in the browser viewer.

Serves the viewer page (``vststream.publishers.viewer``) and, on the same port, a WebSocket that
speaks the API of PROTOCOLS.md section 2 over the recording: the hello (from the file, or built
from the first frame when the file has none) with the additive fields ``"mode": "replay"`` and
``"replay": {"frames", "t_first_us", "t_last_us", "file", "loop"}``, then the recorded frame
messages paced by their capture times. Each connection has its own cursor and is driven by:

    {"type": "replay", "action": "play" | "pause"}
    {"type": "replay", "action": "seek", "index": i}        0-based frame index in the file
    {"type": "replay", "action": "step", "delta": n}        n frames forward (negative: back)
    {"type": "replay", "action": "speed", "speed": s}       0.01 <= s <= 100

and reports ``{"type": "replay_state", "index", "frames", "playing", "speed", "loop"}`` after every
control and a few times a second while playing. ``subscribe`` is honoured for ``rate`` (all, latest,
divisor) and ``subjects``; ``format`` must be ``json``.

The file: one JSON object per line (what ``vststream serve --record`` writes). ``{"type": "hello",
...}`` gives the topology of the frames after it: the last hello before the first frame is the
file's hello, and a later one (the topology changed while recording) is sent to a client before
the first frame it applies to, whichever way the client seeks. ``{"type": "frame", ...}`` lines (or
objects with ``frame`` and ``subjects`` and no ``type``) are frames; anything else is skipped and
counted. Without any hello, one is built from the first frame (names only: no bones). Only line
offsets are kept in memory, so long recordings replay without loading them.
"""

from __future__ import annotations

import argparse
import asyncio
import bisect
import contextlib
import os
import signal
import sys
from array import array
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import orjson
from websockets.asyncio.server import ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from vststream import __version__
from vststream.errors import VstStreamError
from vststream.publishers.viewer import static_response

NAME = "view"
HELP = "replay a recorded output file (.jsonl) in the browser viewer"

DEFAULT_HTTP = "127.0.0.1:8766"
MAX_LINE_BYTES = 16 * 1024 * 1024      # one JSON line (a frame of 4000 points is ~200 kB)
MAX_REPLAY_FRAMES = 20_000_000          # offsets kept in memory: 24 bytes each
MAX_INBOUND_BYTES = 64 * 1024           # client control messages are tiny
NOMINAL_PERIOD_US = 4167                # frame spacing assumed when a frame has no usable time
MAX_GAP_US = 1_000_000                  # a longer pause in the recording replays as 1 s
MAX_HELLOS = 10_000                     # topology changes kept from one file
MAX_BURST_FRAMES = 480                  # rate "all": frames sent in one catch-up, older ones dropped
LATEST_MIN_INTERVAL_S = 0.002           # rate "latest": at most 500 messages/s
STATE_PERIOD_S = 0.25                   # replay_state while playing
MIN_SPEED, MAX_SPEED = 0.01, 100.0


class ViewError(VstStreamError):
    """A recording that cannot be replayed or an address that cannot be used."""


@dataclass(frozen=True, slots=True, kw_only=True)
class RecordingIndex:
    """Where each frame of a .jsonl recording is, and when it was captured.

    ``offsets``/``lengths``: byte ranges of the frame lines; ``t_us``: non-decreasing replay
    times (µs, capture clock; gaps capped at ``MAX_GAP_US``); ``untyped``: indices of frame
    lines without ``"type": "frame"`` (re-encoded with it when sent).
    """

    path: Path
    hellos: tuple[dict[str, Any], ...]
    hello_starts: tuple[int, ...]
    offsets: array[int]
    lengths: array[int]
    t_us: array[int]
    untyped: frozenset[int]
    skipped_lines: int
    synthesized_hello: bool

    @property
    def frames(self) -> int:
        return len(self.offsets)

    @property
    def hello(self) -> dict[str, Any]:
        """The hello of the first frame."""
        return self.hellos[0]

    def epoch_of(self, i: int) -> int:
        """Index into ``hellos`` of the hello that applies to frame ``i``."""
        return bisect.bisect_right(self.hello_starts, i) - 1


def _is_frame(msg: dict[str, Any]) -> bool:
    kind = msg.get("type")
    if kind == "frame":
        return True
    return kind is None and "frame" in msg and isinstance(msg.get("subjects"), list)


def _hello_from_frame(frame: dict[str, Any]) -> dict[str, Any]:
    subjects = []
    for s in frame.get("subjects", []):
        if not isinstance(s, dict) or not isinstance(s.get("name"), str):
            continue
        segs = s.get("segments")
        mks = s.get("markers")
        if not isinstance(segs, dict):
            segs = {}
        if not isinstance(mks, dict):
            mks = {}
        subjects.append({
            "name": s["name"],
            "segments": [{"name": n, "parent": None} for n in segs],
            "markers": list(mks),
            "sticks": [],
        })
    return {"type": "hello", "version": 1, "subjects": subjects}


def index_recording(path: Path) -> RecordingIndex:
    """Read a .jsonl recording once and index its frames; raises ``ViewError`` if none."""
    offsets: array[int] = array("q")
    lengths: array[int] = array("q")
    t_us: array[int] = array("q")
    untyped: set[int] = set()
    hellos: list[dict[str, Any]] = []
    hello_starts: list[int] = []
    first_frame: dict[str, Any] | None = None
    skipped = 0
    prev_t: int | None = None
    prev_raw: int | None = None
    try:
        f = path.open("rb")
    except OSError as exc:
        raise ViewError(f"{path}: cannot open: {exc.strerror or exc}") from exc
    with f:
        offset = 0
        for line in f:
            n = len(line)
            start = offset
            offset += n
            body = line.strip()
            if not body:
                continue
            if n > MAX_LINE_BYTES:
                skipped += 1
                continue
            try:
                msg = orjson.loads(body)
            except orjson.JSONDecodeError:
                skipped += 1
                continue
            if not isinstance(msg, dict):
                skipped += 1
                continue
            if msg.get("type") == "hello":
                at = len(offsets)
                if hello_starts and hello_starts[-1] == at:
                    hellos[-1] = msg          # no frame in between: the later one counts
                elif len(hellos) < MAX_HELLOS:
                    hellos.append(msg)
                    hello_starts.append(at)
                else:
                    skipped += 1
                continue
            if not _is_frame(msg):
                skipped += 1
                continue
            if len(offsets) >= MAX_REPLAY_FRAMES:
                raise ViewError(f"{path}: more than {MAX_REPLAY_FRAMES} frames; split the recording")
            raw = msg.get("t_capture_us")
            if not isinstance(raw, int) or isinstance(raw, bool) or raw <= 0:
                raw = msg.get("t_publish_us")
            if not isinstance(raw, int) or isinstance(raw, bool) or raw <= 0:
                raw = None
            if prev_t is None:
                t = raw if raw is not None else 0
            elif raw is None or prev_raw is None:
                t = prev_t + NOMINAL_PERIOD_US
            else:
                t = prev_t + min(max(raw - prev_raw, 0), MAX_GAP_US)
            if raw is not None:
                prev_raw = raw
            prev_t = t
            if msg.get("type") is None:
                untyped.add(len(offsets))
            if first_frame is None:
                first_frame = msg
            offsets.append(start)
            lengths.append(len(line.rstrip()))
            t_us.append(t)
    if first_frame is None:
        raise ViewError(f"{path}: no frame messages in the file ({skipped} lines skipped)")
    synthesized = not hello_starts or hello_starts[0] != 0
    if synthesized:
        hellos.insert(0, _hello_from_frame(first_frame))
        hello_starts.insert(0, 0)
    if hello_starts[-1] >= len(offsets):   # a hello after the last frame applies to nothing
        hellos.pop()
        hello_starts.pop()
    return RecordingIndex(path=path, hellos=tuple(hellos), hello_starts=tuple(hello_starts), offsets=offsets,
                          lengths=lengths, t_us=t_us, untyped=frozenset(untyped), skipped_lines=skipped,
                          synthesized_hello=synthesized)


class RecordingReader:
    """Reads frame lines by index from an open file (``os.pread``: no shared file position)."""

    def __init__(self, index: RecordingIndex) -> None:
        self.index = index
        self._fd = os.open(index.path, os.O_RDONLY)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def frame_bytes(self, i: int) -> bytes:
        return os.pread(self._fd, self.index.lengths[i], self.index.offsets[i]).strip()


def parse_hostport(text: str, *, option: str = "--http") -> tuple[str, int]:
    host, sep, port_s = text.rpartition(":")
    if not sep or not port_s.isdigit() or not (0 <= int(port_s) <= 65535):
        raise ViewError(f"{option} {text!r}: expected HOST:PORT (port 0-65535)")
    host = host.strip("[]") or "127.0.0.1"
    return host, int(port_s)


class _Player:
    """One connection's cursor over the recording and what it subscribed to."""

    def __init__(self, reader: RecordingReader, hello_texts: list[str], *, speed: float, playing: bool,
                 loop: bool) -> None:
        self.reader = reader
        self.hello_texts = hello_texts
        self.epoch = -1                # index of the hello this client has
        self.rec = reader.index
        self.n = self.rec.frames
        self.speed = speed
        self.playing = playing
        self.loop = loop
        self.index = 0                 # frame last shown
        self.anchor_index = 0
        self.anchor_wall = 0.0
        self.rate: str | int = "all"   # "all", "latest" or a divisor
        self.subjects: frozenset[str] | None = None
        self.show_pending = True       # send frame self.index and the state at the next turn
        self.state_pending = False     # send the state at the next turn
        self.wake = asyncio.Event()

    # -- controls (called from the receive loop) --
    def reanchor(self) -> None:
        self.anchor_index = self.index
        self.anchor_wall = asyncio.get_running_loop().time()

    def seek(self, i: int) -> None:
        self.index = min(max(i, 0), self.n - 1)
        self.reanchor()
        self.show_pending = True
        self.wake.set()

    def control(self, msg: dict[str, Any]) -> str | None:
        """Apply a replay control; returns an error text for a malformed one."""
        action = msg.get("action")
        if action == "play":
            if not self.loop and self.index >= self.n - 1:
                self.index = 0
                self.show_pending = True
            self.playing = True
            self.reanchor()
        elif action == "pause":
            self.playing = False
        elif action == "seek":
            i = msg.get("index")
            if not isinstance(i, int) or isinstance(i, bool):
                return "replay seek: 'index' must be an integer"
            self.seek(i)
        elif action == "step":
            d = msg.get("delta", 1)
            if not isinstance(d, int) or isinstance(d, bool):
                return "replay step: 'delta' must be an integer"
            self.playing = False
            self.seek(self.index + d)
        elif action == "speed":
            s = msg.get("speed")
            if not isinstance(s, int | float) or isinstance(s, bool) or not (MIN_SPEED <= s <= MAX_SPEED):
                return f"replay speed: 'speed' must be a number in [{MIN_SPEED}, {MAX_SPEED}]"
            self.speed = float(s)
            self.reanchor()
        else:
            return f"replay: unknown action {action!r} (play, pause, seek, step, speed)"
        self.state_pending = True
        self.wake.set()
        return None

    def subscribe(self, msg: dict[str, Any]) -> str | None:
        rate = msg.get("rate", "all")
        if rate in ("all", "latest"):
            new_rate: str | int = str(rate)
        elif isinstance(rate, dict) and isinstance(rate.get("divisor"), int) and rate["divisor"] >= 1:
            new_rate = int(rate["divisor"])
        else:
            return "subscribe: 'rate' must be \"all\", \"latest\" or {\"divisor\": n >= 1}"
        fmt = msg.get("format", "json")
        if fmt != "json":
            return f"subscribe: format {fmt!r} is not available in replay (json only)"
        subjects = msg.get("subjects")
        if subjects is not None and (not isinstance(subjects, list) or not all(isinstance(s, str) for s in subjects)):
            return "subscribe: 'subjects' must be a list of names"
        self.rate = new_rate
        self.subjects = frozenset(subjects) if subjects is not None else None
        self.wake.set()
        return None

    # -- sending --
    def frame_text(self, i: int) -> str:
        raw = self.reader.frame_bytes(i)
        if self.subjects is None and i not in self.rec.untyped:
            return raw.decode("utf-8", "replace")
        msg = orjson.loads(raw)
        msg["type"] = "frame"
        if self.subjects is not None:
            msg["subjects"] = [s for s in msg.get("subjects", []) if isinstance(s, dict) and s.get("name") in self.subjects]
        return orjson.dumps(msg).decode()

    def state_text(self) -> str:
        return orjson.dumps({"type": "replay_state", "index": self.index, "frames": self.n,
                             "playing": self.playing, "speed": self.speed, "loop": self.loop,
                             "t_us": self.rec.t_us[self.index]}).decode()

    def target(self, now: float) -> int:
        t = self.rec.t_us[self.anchor_index] + (now - self.anchor_wall) * 1e6 * self.speed
        i = bisect.bisect_right(self.rec.t_us, t) - 1
        return min(max(i, self.anchor_index), self.n - 1)

    def delay_to_next(self, now: float) -> float:
        if self.index + 1 >= self.n:
            return STATE_PERIOD_S
        due = self.anchor_wall + (self.rec.t_us[self.index + 1] - self.rec.t_us[self.anchor_index]) / (1e6 * self.speed)
        delay = max(0.0, due - now)
        if self.rate == "latest":
            delay = max(delay, LATEST_MIN_INTERVAL_S)
        return min(delay, STATE_PERIOD_S)

    async def send_frame(self, ws: ServerConnection, i: int) -> None:
        """Frame ``i``, preceded by its hello when the client has another one."""
        epoch = self.rec.epoch_of(i)
        if epoch != self.epoch:
            await ws.send(self.hello_texts[epoch])
            self.epoch = epoch
        await ws.send(self.frame_text(i))

    async def advance(self, ws: ServerConnection, target: int) -> None:
        first = self.index + 1
        if self.rate == "latest":
            todo = [target]
        elif self.rate == "all":
            todo = list(range(max(first, target - MAX_BURST_FRAMES + 1), target + 1))
            skipped = target - first + 1 - len(todo)
            if skipped > 0:
                await ws.send(orjson.dumps({"type": "dropped", "count": skipped}).decode())
        else:
            div = int(self.rate)
            todo = [i for i in range(first, target + 1) if i % div == 0]
        self.index = target
        for i in todo:
            await self.send_frame(ws, i)

    async def run(self, ws: ServerConnection) -> None:
        loop = asyncio.get_running_loop()
        self.reanchor()
        last_state = -1.0
        while True:
            now = loop.time()
            if self.show_pending:
                self.show_pending = False
                await self.send_frame(ws, self.index)
                self.state_pending = True
            if self.state_pending:
                self.state_pending = False
                await ws.send(self.state_text())
                last_state = now
            timeout: float | None = None
            if self.playing:
                target = self.target(now)
                if target > self.index:
                    await self.advance(ws, target)
                if self.index >= self.n - 1:
                    if self.loop and self.n > 1:
                        self.index = 0
                        self.reanchor()
                        self.show_pending = True
                        continue
                    self.playing = False
                    await ws.send(self.state_text())
                    last_state = now
                else:
                    timeout = self.delay_to_next(loop.time())
                    if now - last_state >= STATE_PERIOD_S:
                        await ws.send(self.state_text())
                        last_state = now
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.wake.wait(), timeout)
            self.wake.clear()


class ReplayServer:
    """The HTTP page and the replay WebSocket on one port."""

    def __init__(self, index: RecordingIndex, *, speed: float = 1.0, paused: bool = False, loop: bool = False) -> None:
        self.index = index
        self.reader = RecordingReader(index)
        self.speed = speed
        self.paused = paused
        self.loop = loop
        self.hello_texts = [self._hello_text(h, k) for k, h in enumerate(index.hellos)]

    def _hello_text(self, recorded: dict[str, Any], epoch: int) -> str:
        idx = self.index
        hello = dict(recorded)
        hello["type"] = "hello"
        hello.setdefault("version", 1)
        hello["server"] = f"vststream {__version__} (view)"
        hello["mode"] = "replay"
        hello["replay"] = {"frames": idx.frames, "t_first_us": idx.t_us[0], "t_last_us": idx.t_us[-1],
                           "file": idx.path.name, "loop": self.loop, "first_frame_index": idx.hello_starts[epoch],
                           "synthesized_hello": idx.synthesized_hello and epoch == 0}
        return orjson.dumps(hello).decode()

    def process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.headers.get("Upgrade", "").lower() == "websocket":
            return None
        path = request.path.split("?", 1)[0]
        if path == "/healthz":
            return connection.respond(200, "ok\n")
        found = static_response(request.path)
        if found is None:
            return connection.respond(404, "not found\n")
        status, content_type, body = found
        response = connection.respond(status, "")
        headers: Headers = response.headers
        del headers["Content-Type"]
        del headers["Content-Length"]
        headers["Content-Type"] = content_type
        headers["Content-Length"] = str(len(body))
        headers["Cache-Control"] = "no-cache"
        headers["X-Content-Type-Options"] = "nosniff"
        response.body = body
        return response

    async def handler(self, ws: ServerConnection) -> None:
        player = _Player(self.reader, self.hello_texts, speed=self.speed, playing=not self.paused, loop=self.loop)
        try:
            await ws.send(self.hello_texts[0])
            player.epoch = 0
            task = asyncio.create_task(player.run(ws))
            try:
                async for raw in ws:
                    error = self._on_message(player, raw)
                    if error is not None:
                        await ws.send(orjson.dumps({"type": "error", "message": error}).decode())
            finally:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, ConnectionClosed):
                    await task
        except ConnectionClosed:
            pass

    @staticmethod
    def _on_message(player: _Player, raw: str | bytes) -> str | None:
        try:
            msg = orjson.loads(raw)
        except orjson.JSONDecodeError:
            return "message is not JSON"
        if not isinstance(msg, dict):
            return "message must be a JSON object"
        kind = msg.get("type")
        if kind == "subscribe":
            return player.subscribe(msg)
        if kind == "replay":
            return player.control(msg)
        return f"unknown message type {kind!r} (subscribe, replay)"

    def close(self) -> None:
        self.reader.close()


async def _serve(server: ReplayServer, host: str, port: int) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    try:
        ws_server = await serve(server.handler, host, port, process_request=server.process_request,
                                max_size=MAX_INBOUND_BYTES, compression=None)
    except OSError as exc:
        raise ViewError(f"--http {host}:{port}: cannot listen: {exc.strerror or exc}") from exc
    async with ws_server:
        sock = next(iter(ws_server.sockets))
        bound = sock.getsockname()
        shown = f"[{bound[0]}]" if ":" in bound[0] else bound[0]
        idx = server.index
        print(f"vststream view: {idx.path.name}: {idx.frames} frames"
              + (f" ({idx.skipped_lines} lines skipped)" if idx.skipped_lines else "")
              + f"; open http://{shown}:{bound[1]}/", flush=True)
        await stop.wait()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="recorded output file (.jsonl: hello and frame messages)")
    parser.add_argument("--http", default=DEFAULT_HTTP, metavar="HOST:PORT",
                        help=f"where to serve the page and its WebSocket (default {DEFAULT_HTTP}; port 0 picks one)")
    parser.add_argument("--speed", type=float, default=1.0, help="initial replay speed (default 1)")
    parser.add_argument("--paused", action="store_true", help="start paused on the first frame")
    parser.add_argument("--loop", action="store_true", help="start again from the first frame at the end")


def run(args: argparse.Namespace) -> int:
    speed = float(args.speed)
    if not (MIN_SPEED <= speed <= MAX_SPEED):
        raise ViewError(f"--speed {speed}: must be in [{MIN_SPEED}, {MAX_SPEED}]")
    host, port = parse_hostport(str(args.http))
    index = index_recording(Path(args.file))
    server = ReplayServer(index, speed=speed, paused=bool(args.paused), loop=bool(args.loop))
    try:
        asyncio.run(_serve(server, host, port))
    finally:
        server.close()
    sys.stdout.flush()
    return 0
