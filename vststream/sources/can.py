"""CAN source: VSTM frames over classic CAN (layout in ``vststream.wire.can_frames``).

URL: ``can://INTERFACE/CHANNEL?opt=value``, any python-can interface by name::

    can://socketcan/can0            can://virtual/ch0
    can://slcan//dev/ttyACM0?bitrate=1000000&tty_baudrate=115200&sleep_after_open=0
    can://pcan/PCAN_USBBUS1?bitrate=1000000

Query options other than ``queue`` go to ``can.Bus(...)`` as keyword arguments (integers, floats
and true/false are converted). A ``can.Notifier`` feeds our own listener, which assembles capture
frames (``CanFrameAssembler``, on the notifier's thread) and hands whole frames to the event loop
through a bounded drop-oldest channel; python-can's unbounded readers are not used.
Extra ``vststream[can]``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from typing import Any, ClassVar

from vststream.errors import MissingExtraError, SourceError
from vststream.frames import MarkerFrame, now_us
from vststream.sources._bounded import DEFAULT_QUEUE_FRAMES, FrameChannel
from vststream.sources.base import RateLimitedLog, Source, SourceInfo, SourceUrl
from vststream.wire.can_frames import CanAssembled, CanFrameAssembler

log = logging.getLogger(__name__)

_RESERVED = {"queue"}


def _coerce(value: str) -> object:
    low = value.strip().lower()
    if low in {"true", "yes", "on"}:
        return True
    if low in {"false", "no", "off"}:
        return False
    for conv in (int, float):
        try:
            return conv(value)
        except ValueError:
            pass
    return value


def parse_can_url(url: SourceUrl) -> tuple[str, str, dict[str, Any]]:
    interface = url.netloc
    channel = url.path[1:] if url.path.startswith("/") else url.path
    if not interface:
        raise SourceError(f"source URL {url.raw!r} names no interface (can://socketcan/can0)")
    if not channel:
        raise SourceError(f"source URL {url.raw!r} names no channel (can://{interface}/CHANNEL)")
    kwargs = {k: _coerce(v) for k, v in url.query.items() if k not in _RESERVED}
    return interface, channel, kwargs


class CanSource(Source):
    URL_FORMS: ClassVar[tuple[str, ...]] = (
        "can://socketcan/can0",
        "can://slcan//dev/ttyACM0?bitrate=1000000",
        "can://virtual/ch0",
        "can://INTERFACE/CHANNEL?bitrate=...",
    )
    DESCRIPTION: ClassVar[str] = "VSTM frames over classic CAN, any python-can interface"

    def __init__(self, url: SourceUrl) -> None:
        super().__init__(url)
        self.interface, self.channel, self.bus_kwargs = parse_can_url(url)
        self.queue_frames = url.get_int("queue", DEFAULT_QUEUE_FRAMES)
        if self.queue_frames < 1:
            raise SourceError(f"source URL {url.raw!r}: queue must be at least 1")
        self.assembler = CanFrameAssembler()
        self._channel = FrameChannel(self.queue_frames)
        self._warn = RateLimitedLog(log)
        self._bus: Any = None
        self._notifier: Any = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread: int | None = None
        self._lock = threading.Lock()
        self._seen_lost = 0

    @property
    def info(self) -> SourceInfo:
        a = self.assembler.counters
        extra = {
            "interface": self.interface,
            "channel": self.channel,
            "lost": str(a.lost),
            "duplicates": str(a.duplicates),
            "stale": str(a.stale),
            "foreign": str(a.foreign),
        }
        return SourceInfo(url=self.url.raw, kind="can", description="VSTM over CAN", extra=extra)

    async def open(self) -> None:
        try:
            import can
        except ImportError as exc:
            raise MissingExtraError("can", "python-can") from exc
        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()

        def make_bus() -> Any:
            return can.Bus(interface=self.interface, channel=self.channel, **self.bus_kwargs)

        try:
            self._bus = await asyncio.to_thread(make_bus)
        except Exception as exc:  # CanInterfaceNotImplementedError, CanInitializationError, ValueError ...
            raise SourceError(f"cannot open CAN bus {self.interface}/{self.channel}: {exc}") from exc
        source = self

        class _Listener(can.Listener):
            def on_message_received(self, msg: Any) -> None:
                source._on_message(msg)

            def on_error(self, exc: Exception) -> None:
                source._warn.warning("CAN bus %s/%s error: %s", source.interface, source.channel, exc)

        self._notifier = can.Notifier(self._bus, [_Listener()], timeout=0.05, loop=self._loop)
        log.info("CAN source open on %s/%s", self.interface, self.channel)

    def _on_message(self, msg: Any) -> None:
        """Runs on the notifier's thread (or in the loop for buses with a file descriptor)."""
        if msg.is_error_frame or msg.is_remote_frame:
            return
        with self._lock:
            frames = self.assembler.feed(msg.arbitration_id, msg.data, msg.is_extended_id)
        if not frames or self._loop is None:
            return
        if threading.get_ident() == self._loop_thread:
            self._deliver(frames)
        else:
            with contextlib.suppress(RuntimeError):  # loop closed while shutting down
                self._loop.call_soon_threadsafe(self._deliver, frames)

    def _deliver(self, frames: list[CanAssembled]) -> None:
        t_rx = now_us()
        c = self.counters
        lost = self.assembler.counters.lost
        if lost != self._seen_lost:
            c.dropped += lost - self._seen_lost
            self._seen_lost = lost
            self._warn.warning(
                "%s: %d capture frames lost on the CAN bus so far (incomplete)", self.url.raw, lost
            )
        for f in frames:
            mf = MarkerFrame(
                points=f.points,
                ids=f.ids,
                residuals=None,
                frame=f.frame,
                t_capture_us=f.t_capture_us,
                t_receive_us=t_rx,
                source_id=self.url.raw,
            )
            if self._channel.put(mf):
                c.dropped += 1

    async def read(self) -> MarkerFrame | None:
        return await self._channel.get()

    async def close(self) -> None:
        notifier, self._notifier = self._notifier, None
        bus, self._bus = self._bus, None
        if notifier is not None:
            await asyncio.to_thread(notifier.stop)
        if bus is not None:
            with contextlib.suppress(Exception):
                await asyncio.to_thread(bus.shutdown)
        self._channel.close()
