"""Serial source: VSTM v1 messages framed with COBS + CRC-32 (``serial:///dev/ttyUSB0?baud=921600``).

Any path pyserial opens works (a USB adapter, a pty, a symlink such as ``/dev/serial/by-id/...``).
When the device disappears (unplugged, the emulator closed its pty) the source reports it, keeps
iterating (no frames) and reopens the *path* with capped exponential backoff, so a symlink is
followed anew at each attempt; each successful reopen counts in ``reconnects``.

Query: ``baud`` (default 921600), ``queue`` (frames, default 64), ``backoff_max`` (s, default 2.0),
``wait=1`` (a device that is absent at open is waited for, as if it had just vanished, instead of
being a ``SourceError``).
The transport is pyserial-asyncio-fast (extra ``vststream[serial]``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
from typing import Any, ClassVar

from vststream.errors import MissingExtraError, SourceError
from vststream.frames import MarkerFrame, now_us
from vststream.sources._bounded import DEFAULT_QUEUE_FRAMES, FrameChannel
from vststream.sources.base import (
    BACKOFF_FIRST_S,
    RateLimitedLog,
    ReopenBackoff,
    Reopening,
    Source,
    SourceInfo,
    SourceUrl,
)
from vststream.wire import vstm
from vststream.wire.serial_stream import SerialFrameDecoder

log = logging.getLogger(__name__)

DEFAULT_BAUD = 921_600
#: Longest wait between reopen attempts (s), unless the URL sets ``backoff_max``.
DEFAULT_BACKOFF_MAX_S = 2.0


class _Protocol(asyncio.Protocol):
    def __init__(self, source: SerialSource) -> None:
        self.source = source
        self.lost: asyncio.Future[Exception | None] = asyncio.get_running_loop().create_future()

    def data_received(self, data: bytes) -> None:
        self.source._on_bytes(data)

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.lost.done():
            self.lost.set_result(exc)


class SerialSource(Reopening, Source):
    URL_FORMS: ClassVar[tuple[str, ...]] = ("serial:///dev/ttyUSB0?baud=921600", "serial:///dev/pts/N")
    DESCRIPTION: ClassVar[str] = "VSTM v1 over a serial line, COBS + CRC-32 framing, reopens on loss"

    def __init__(self, url: SourceUrl) -> None:
        super().__init__(url)
        self.device = url.netloc + url.path if url.netloc else url.path
        if not self.device:
            raise SourceError(f"source URL {url.raw!r} names no device (serial:///dev/ttyUSB0)")
        self.baud = url.get_int("baud", DEFAULT_BAUD)
        self.queue_frames = url.get_int("queue", DEFAULT_QUEUE_FRAMES)
        self.backoff_max_s = url.get_float("backoff_max", DEFAULT_BACKOFF_MAX_S)
        self.wait = url.get_bool("wait", False)
        self._ever_connected = False
        if self.baud <= 0 or self.queue_frames < 1 or self.backoff_max_s <= 0:
            raise SourceError(f"source URL {url.raw!r}: baud, queue and backoff_max must be positive")
        self.decoder = SerialFrameDecoder()
        self._channel = FrameChannel(self.queue_frames)
        self._warn = RateLimitedLog(log)
        self._transport: asyncio.BaseTransport | None = None
        self._task: asyncio.Task[None] | None = None
        self.connected = False
        self.opened_path: str | None = None
        #: Reopen attempts since the last loss, and the wait before the latest one (s, capped).
        self._backoff = ReopenBackoff(self.backoff_max_s, BACKOFF_FIRST_S)

    @property
    def info(self) -> SourceInfo:
        extra = {"device": self.device, "baud": str(self.baud), "connected": str(self.connected)}
        if self.opened_path:
            extra["opened"] = self.opened_path
        return SourceInfo(url=self.url.raw, kind="serial", description="VSTM v1 over serial", extra=extra)

    async def _connect(self) -> _Protocol:
        try:
            import serial_asyncio_fast
        except ImportError as exc:
            raise MissingExtraError("serial", "pyserial-asyncio-fast") from exc
        loop = asyncio.get_running_loop()
        proto: _Protocol | None = None

        def factory() -> _Protocol:
            nonlocal proto
            proto = _Protocol(self)
            return proto

        transport, _ = await serial_asyncio_fast.create_serial_connection(
            loop, factory, self.device, baudrate=self.baud
        )
        assert proto is not None
        self._transport = transport
        self.opened_path = os.path.realpath(self.device)
        self.connected = True
        return proto

    async def open(self) -> None:
        proto: _Protocol | None = None
        try:
            proto = await self._connect()
        except MissingExtraError:
            raise
        except Exception as exc:  # pyserial raises SerialException / OSError with the reason
            if not self.wait:
                raise SourceError(f"cannot open serial device {self.device!r}: {exc}") from exc
            log.warning("serial device %s is not there yet (%s); waiting for it", self.device, exc)
        else:
            self._ever_connected = True
            log.info("serial source open on %s (%s) at %d baud", self.device, self.opened_path, self.baud)
        self._task = asyncio.create_task(self._supervise(proto), name=f"serial {self.device}")

    async def _supervise(self, proto: _Protocol | None) -> None:
        """Wait for the device to go away, then reopen it with capped exponential backoff."""
        while not self._closed:
            if proto is not None:
                exc = await proto.lost
                self.connected = False
                self._transport = None
                self.decoder.feed(b"\x00")  # a partial frame from before the loss must not join new bytes
                if self._closed:
                    return
                log.warning(
                    "serial device %s went away (%s); reopening with backoff up to %.1f s",
                    self.device,
                    exc or "closed",
                    self.backoff_max_s,
                )
            ok, proto = await self._backoff.retry(
                self._connect,
                closed=lambda: self._closed,
                on_failure=lambda err: self._warn.warning("serial device %s still unavailable: %s", self.device, err),
            )
            if not ok:
                return
            if self._closed:
                self._close_transport()
                return
            if self._ever_connected:
                self.counters.reconnects += 1
                log.warning("serial device %s is back (%s)", self.device, self.opened_path)
            else:
                log.info("serial device %s appeared (%s)", self.device, self.opened_path)
            self._ever_connected = True

    def _on_bytes(self, data: bytes) -> None:
        t_rx = now_us()
        dec = self.decoder
        before_bytes, before_resyncs = dec.counters.corrupt_bytes, dec.counters.resyncs
        msgs = dec.feed(data)
        c = self.counters
        if dec.counters.resyncs != before_resyncs:
            c.resyncs += dec.counters.resyncs - before_resyncs
            c.corrupt_bytes += dec.counters.corrupt_bytes - before_bytes
            self._warn.warning(
                "%s: serial framing error (CRC/COBS), resynchronised; %d resyncs so far",
                self.url.raw,
                c.resyncs,
            )
        elif dec.counters.corrupt_bytes != before_bytes:
            c.corrupt_bytes += dec.counters.corrupt_bytes - before_bytes
        frames: list[MarkerFrame] = []
        for m in msgs:
            out = vstm.decode(m)
            if isinstance(out, vstm.Rejected):
                c.corrupt_messages += 1
                c.corrupt_bytes += out.n_bytes
                self._warn.warning("%s: message rejected: %s", self.url.raw, out.reason.value)
                continue
            if out.invalid_points:
                c.invalid_points += out.invalid_points
            frames.append(out.to_marker_frame(t_receive_us=t_rx, source_id=self.url.raw))
        self._hand_over(self._channel, frames)

    async def read(self) -> MarkerFrame | None:
        return await self._channel.get()

    def _close_transport(self) -> None:
        t: Any = self._transport
        self._transport = None
        if t is not None:
            with contextlib.suppress(Exception):
                t.close()

    async def close(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._close_transport()
        self.connected = False
        self._channel.close()
