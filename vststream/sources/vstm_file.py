"""Replay of a ``.vstm`` recording: ``file://take.vstm?fast=1&loop=1``.

Frames are paced by their capture times (relative to the first frame) unless ``fast=1``; a frame
without a capture time (0) follows the previous one after ``1/rate`` s (``rate``, default 100).
``loop=1`` starts again at the end, with frame numbers and capture times shifted so they keep
increasing. Records that are not valid VSTM v1 messages are counted and skipped; a truncated last
record is ignored.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import BinaryIO, ClassVar

from vststream.errors import SourceError
from vststream.frames import MarkerFrame, now_us
from vststream.sources.base import RateLimitedLog, Source, SourceInfo, SourceUrl
from vststream.sources.c3d import url_path
from vststream.wire import vstm
from vststream.wire.recording import RecordingFormatError, RecordingReader

log = logging.getLogger(__name__)

CHUNK_BYTES = 1 << 16


class VstmFileSource(Source):
    URL_FORMS: ClassVar[tuple[str, ...]] = ("file:///path/take.vstm?fast=1&loop=1",)
    DESCRIPTION: ClassVar[str] = "replay a .vstm recording, paced by capture times"

    def __init__(self, url: SourceUrl) -> None:
        super().__init__(url)
        self.path = url_path(url)
        self.fast = url.get_bool("fast", False)
        self.loop = url.get_bool("loop", False)
        self.rate_hz = url.get_float("rate", 100.0)
        if self.rate_hz <= 0:
            raise SourceError(f"source URL {url.raw!r}: rate must be positive")
        self._fh: BinaryIO | None = None
        self._reader = RecordingReader()
        self._pending: list[bytes] = []
        self._warn = RateLimitedLog(log)
        self.start_us: int | None = None
        self._frame_offset = 0
        self._time_offset_us = 0
        self._first_t: int | None = None
        self._first_frame: int | None = None
        self._last_t = 0
        self._last_frame = 0
        self._t0_mono = 0.0
        self._sched_s = 0.0
        self._eof = False

    @property
    def info(self) -> SourceInfo:
        extra = {"path": self.path}
        if self.start_us is not None:
            extra["start_us"] = str(self.start_us)
        return SourceInfo(url=self.url.raw, kind="vstm", description=f"replay of {self.path}", extra=extra)

    def _open_file(self) -> None:
        try:
            self._fh = open(self.path, "rb")  # noqa: SIM115 - closed in close()/rewind
        except OSError as exc:
            raise SourceError(f"cannot open recording {self.path!r}: {exc}") from exc
        self._reader = RecordingReader()
        self._eof = False
        try:
            head = self._fh.read(16)
            self._pending = self._reader.feed(head)
        except RecordingFormatError as exc:
            raise SourceError(f"{self.path}: {exc}") from exc
        if self._reader.start_us is None:
            raise SourceError(f"{self.path}: not a .vstm recording (shorter than its 16-byte header)")
        self.start_us = self._reader.start_us

    async def open(self) -> None:
        self._open_file()
        self._t0_mono = time.monotonic()
        log.info("replaying %s", self.path)

    def _next_message(self) -> bytes | None:
        while not self._pending:
            if self._fh is None or self._eof:
                return None
            chunk = self._fh.read(CHUNK_BYTES)
            if not chunk:
                self._eof = True
                if self._reader.truncated_bytes:
                    log.info(
                        "%s: truncated last record (%d bytes) ignored",
                        self.path,
                        self._reader.truncated_bytes,
                    )
                return None
            self._pending = self._reader.feed(chunk)
            if self._reader.corrupt:
                self._warn.warning(
                    "%s: record length over the limit; the rest of the file is unreadable", self.path
                )
        return self._pending.pop(0)

    async def read(self) -> MarkerFrame | None:
        while not self._closed:
            msg = self._next_message()
            if msg is None:
                if not self.loop or self._first_frame is None:
                    return None
                # start the next pass: shift numbers and times past the last frame
                self._frame_offset += self._last_frame - self._first_frame + 1
                self._time_offset_us += self._last_t - (self._first_t or 0) + round(1e6 / self.rate_hz)
                if self._fh is not None:
                    self._fh.close()
                self._open_file()
                continue
            out = vstm.decode(msg)
            if isinstance(out, vstm.Rejected):
                self.counters.corrupt_messages += 1
                self.counters.corrupt_bytes += out.n_bytes
                self._warn.warning("%s: record rejected: %s", self.path, out.reason.value)
                continue
            self.counters.invalid_points += out.invalid_points
            if self._first_frame is None:
                self._first_frame = out.frame
                self._first_t = out.t_capture_us
            self._last_frame, self._last_t = out.frame, out.t_capture_us
            # pacing: by capture time when known, else one period after the previous frame
            if out.t_capture_us and self._first_t:
                self._sched_s = (out.t_capture_us - self._first_t + self._time_offset_us) / 1e6
            else:
                self._sched_s += 1.0 / self.rate_hz
            if not self.fast:
                delay = self._t0_mono + self._sched_s - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
            else:
                await asyncio.sleep(0)
            t_capture = out.t_capture_us + self._time_offset_us if out.t_capture_us else 0
            return MarkerFrame(
                points=out.points,
                ids=out.ids,
                residuals=out.residuals,
                frame=(out.frame + self._frame_offset) & 0xFFFFFFFF,
                t_capture_us=t_capture,
                t_receive_us=now_us(),
                source_id=self.url.raw,
            )
        return None

    async def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
