"""Recording publisher: raw input as ``.vstm`` (PROTOCOLS.md §1b) and solved output as ``.jsonl``.

Files in ``directory``: ``<prefix>-<UTC time>-<n>.vstm`` (replayable with ``file://…``) and
``<prefix>-<UTC time>-<n>.jsonl`` whose first line is the WebSocket ``hello`` and every further line
one ``frame`` message in the WebSocket schema (all fields, ``local`` included).

Durability: whole records are collected in memory and written with one ``os.write`` at least every
``flush_interval_s`` (and whenever ``FLUSH_BYTES`` are pending), so after a SIGKILL every record
written so far is complete in the file (at most the last interval is lost; a crash mid-write of the
kernel call leaves at most a truncated last record, which readers ignore). ``rotate_bytes`` starts
new files once a file grows past it.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from vststream.errors import PublisherError
from vststream.frames import MarkerFrame, PoseFrame, now_us
from vststream.metrics import Registry
from vststream.publishers.base import Publisher, SubjectTopology
from vststream.wire import recording, vstm
from vststream.wire.pose_json import (
    FIELDS,
    SERVER_NAME,
    FrameEncoder,
    Subscription,
    encode_hello,
    topology_object,
)

log = logging.getLogger(__name__)

#: Pending bytes that trigger a write before the timer.
FLUSH_BYTES = 256 * 1024
#: Default flush period (s): the brief asks for at least once a second.
DEFAULT_FLUSH_INTERVAL_S = 0.25
#: Default rotation size per file (bytes).
DEFAULT_ROTATE_BYTES = 512 * 1024 * 1024
#: Most pending bytes kept when the disk does not keep up; beyond it records are dropped (counted).
MAX_PENDING_BYTES = 64 * 1024 * 1024

_ALL_FIELDS = Subscription(fields=frozenset(FIELDS))


@dataclass(frozen=True, slots=True, kw_only=True)
class RecordSettings:
    directory: str
    prefix: str = "take"
    raw: bool = True
    solved: bool = True
    rotate_bytes: int = DEFAULT_ROTATE_BYTES
    flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S


class _File:
    """One output stream with rotation: whole records in, ``os.write`` out."""

    def __init__(self, owner: RecordPublisher, suffix: str) -> None:
        self.owner = owner
        self.suffix = suffix
        self.fd = -1
        self.path: Path | None = None
        self.size = 0
        self.pending: list[bytes] = []
        self.pending_bytes = 0
        self.records = 0
        self.dropped = 0
        self.paths: list[Path] = []

    def _open_next(self) -> None:
        self.close()
        self.path = self.owner.next_path(self.suffix)
        self.fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        self.size = 0
        self.paths.append(self.path)
        head = self.owner.file_header(self.suffix)
        if head:
            self._write(head)

    def add(self, record: bytes) -> None:
        if self.pending_bytes + len(record) > MAX_PENDING_BYTES:
            self.dropped += 1
            return
        self.pending.append(record)
        self.pending_bytes += len(record)
        self.records += 1
        if self.pending_bytes >= FLUSH_BYTES:
            self.flush()

    def flush(self) -> None:
        if not self.pending:
            return
        if self.fd < 0 or self.size >= self.owner.settings.rotate_bytes:
            self._open_next()
        data = b"".join(self.pending)
        self.pending = []
        self.pending_bytes = 0
        self._write(data)

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self.fd, view)
            view = view[n:]
            self.size += n

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


class RecordPublisher(Publisher):
    """Writes what the pipeline sees: ``record_raw`` (a raw tap) and ``publish`` (solved frames)."""

    def __init__(self, settings: RecordSettings, *, metrics: Registry | None = None) -> None:
        super().__init__()
        self.settings = settings
        self.metrics = metrics or Registry()
        self._stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        self._counter: dict[str, int] = {}
        self._raw = _File(self, ".vstm") if settings.raw else None
        self._solved = _File(self, ".jsonl") if settings.solved else None
        self._hello = encode_hello(server="vststream", subjects=[]) + b"\n"
        self._task: asyncio.Task[None] | None = None
        self.metrics.declare("vststream_record_records_total", "counter", "Records written, per kind.")
        self.metrics.declare("vststream_record_dropped_total", "counter", "Records dropped (disk not keeping up).")
        self.metrics.add_collector(self._collect)

    def _collect(self) -> None:
        for kind, f in (("raw", self._raw), ("solved", self._solved)):
            if f is not None:
                self.metrics.set("vststream_record_records_total", f.records, kind=kind)
                self.metrics.set("vststream_record_dropped_total", f.dropped, kind=kind)

    @property
    def paths(self) -> list[Path]:
        out: list[Path] = []
        for f in (self._raw, self._solved):
            if f is not None:
                out.extend(f.paths)
        return out

    def next_path(self, suffix: str) -> Path:
        n = self._counter.get(suffix, 0)
        self._counter[suffix] = n + 1
        return Path(self.settings.directory) / f"{self.settings.prefix}-{self._stamp}-{n:03d}{suffix}"

    def file_header(self, suffix: str) -> bytes:
        if suffix == ".vstm":
            return recording.encode_header(now_us())
        return self._hello

    async def open(self) -> None:
        d = Path(self.settings.directory)
        try:
            d.mkdir(parents=True, exist_ok=True)
            probe = d / f".vststream-write-test-{os.getpid()}"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as exc:
            raise PublisherError(f"recording directory {d}: not writable: {exc}") from exc
        self._task = asyncio.create_task(self._flusher(), name="record-flush")
        log.info("recording to %s", d)

    def set_topology(self, subjects: Sequence[SubjectTopology]) -> None:
        super().set_topology(subjects)
        objs = [
            topology_object(
                name=t.name, segments=t.segments, markers=t.markers, sticks=t.sticks, marker_positions=t.marker_positions
            )
            for t in self.topology
        ]
        self._hello = encode_hello(server=SERVER_NAME, subjects=objs) + b"\n"
        if self._solved is not None and self._solved.fd >= 0:
            self._solved.add(self._hello)

    def record_raw(self, frame: MarkerFrame) -> None:
        if self._raw is None or self._closed:
            return
        try:
            msg = vstm.encode_frame(frame)
        except ValueError:
            self._raw.dropped += 1
            return
        self._raw.add(recording.encode_record(msg))

    def publish(self, frame: PoseFrame) -> None:
        if self._solved is None or self._closed:
            return
        line = FrameEncoder(frame, t_publish_us=now_us()).json(_ALL_FIELDS)
        self._solved.add(line + b"\n")

    def flush(self) -> None:
        for f in (self._raw, self._solved):
            if f is not None:
                try:
                    f.flush()
                except OSError as exc:
                    log.error("recording: write failed: %s", exc)

    async def _flusher(self) -> None:
        while True:
            await asyncio.sleep(self.settings.flush_interval_s)
            self.flush()

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
        self.flush()
        for f in (self._raw, self._solved):
            if f is not None:
                f.close()
        log.info("recording closed: %s", ", ".join(str(p) for p in self.paths) or "nothing written")
