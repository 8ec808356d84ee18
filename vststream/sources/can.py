"""CAN source: VSTM frames over classic CAN (layout in ``vststream.wire.can_frames``).

URL: ``can://INTERFACE/CHANNEL?opt=value``, any python-can interface by name::

    can://socketcan/can0            can://virtual/ch0
    can://slcan//dev/ttyACM0?bitrate=1000000&tty_baudrate=115200&sleep_after_open=0
    can://pcan/PCAN_USBBUS1?bitrate=1000000

Our own query keys: ``queue`` (frames, default 64), ``backoff_max`` (s, default 2.0), ``wait=1``
(a bus that cannot be opened at first is waited for, as if it had just gone away, instead of
being a ``SourceError``). Every other key goes to ``can.Bus(...)`` as a keyword argument
(integers, floats and true/false are converted); for ``slcan`` the serial read ``timeout`` defaults
to ``SLCAN_SERIAL_TIMEOUT_S`` instead of python-can's 1 ms.

A ``can.Notifier`` in thread mode (one reader thread per bus, for every interface) feeds our own
listener, which assembles capture frames (``CanFrameAssembler``, on that thread) and hands whole
frames to the event loop through a bounded drop-oldest channel; python-can's unbounded readers
are not used. The loop-mode notifier is not used either: for a bus with a file descriptor it
reads inside the event loop, and an adapter that vanished would then raise there on every
readiness event.

When the adapter goes away (unplugged, the slcan emulator killed, its pty closed, the interface
down) the reader reports it once, the bus is shut down, and the source keeps iterating (no
frames) while it reopens the bus with capped exponential backoff, by its channel *name*, so a
symlinked device path is followed anew at each attempt; each successful reopen counts in
``reconnects``. A line the adapter garbles (python-can cannot parse it) is counted in
``corrupt_messages`` and reading goes on. Extra ``vststream[can]``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import threading
import time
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
from vststream.wire.can_frames import CanAssembled, CanFrameAssembler

log = logging.getLogger(__name__)

_RESERVED = {"queue", "backoff_max", "wait"}

#: Longest wait between reopen attempts (s), unless the URL sets ``backoff_max``.
DEFAULT_BACKOFF_MAX_S = 2.0
#: How long (s) python-can's reader thread waits for one message before looking at its stop flag.
READER_TIMEOUT_S = 0.05
#: Longest wait (s) of a failed reader thread for the source to stop its notifier.
READER_PARK_S = 10.0
#: slcan only, unless the URL sets ``timeout``: how long one serial read waits for a byte. python-can's
#: default (1 ms) makes an idle reader thread wake 1 000 times a second (~ 4 % of a core measured
#: here, ~ 0.4 % with this); a byte that arrives is returned at once either way.
SLCAN_SERIAL_TIMEOUT_S = 0.05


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


def _is_garbage(exc: BaseException) -> bool:
    """A receive error caused by what the adapter sent (unparsable line), not by a lost adapter."""
    return isinstance(exc, ValueError | IndexError) or isinstance(exc.__cause__, ValueError | IndexError)


def _reason(exc: BaseException | None) -> str:
    """An error with its cause (python-can wraps the OS error: "Could not read from serial device")."""
    if exc is None:
        return "closed"
    cause = exc.__cause__
    return f"{exc}: {cause}" if cause is not None and str(cause) not in str(exc) else str(exc)


def _shutdown_bus(bus: Any) -> None:
    """Shut a bus down, even one whose device is gone (then python-can's own shutdown fails half way)."""
    try:
        bus.shutdown()
    except Exception as exc:  # the adapter is gone: writing its close command fails
        log.debug("CAN bus shutdown: %s", exc)
        port = getattr(bus, "serialPortOrig", None)  # serial adapters (slcan): release the tty
        if port is not None:
            with contextlib.suppress(Exception):
                port.close()


class _Link:
    """One opened bus with its notifier; ``generation`` tells its errors from a later link's."""

    def __init__(self, generation: int, bus: Any) -> None:
        self.generation = generation
        self.bus = bus
        self.notifier: Any = None


class CanSource(Reopening, Source):
    URL_FORMS: ClassVar[tuple[str, ...]] = (
        "can://socketcan/can0",
        "can://slcan//dev/ttyACM0?bitrate=1000000",
        "can://virtual/ch0",
        "can://INTERFACE/CHANNEL?bitrate=...",
    )
    DESCRIPTION: ClassVar[str] = "VSTM frames over classic CAN, any python-can interface, reopens on loss"

    def __init__(self, url: SourceUrl) -> None:
        super().__init__(url)
        self.interface, self.channel, self.bus_kwargs = parse_can_url(url)
        if self.interface == "slcan":
            self.bus_kwargs.setdefault("timeout", SLCAN_SERIAL_TIMEOUT_S)
        self.queue_frames = url.get_int("queue", DEFAULT_QUEUE_FRAMES)
        self.backoff_max_s = url.get_float("backoff_max", DEFAULT_BACKOFF_MAX_S)
        self.wait = url.get_bool("wait", False)
        if self.queue_frames < 1 or not self.backoff_max_s > 0:
            raise SourceError(f"source URL {url.raw!r}: queue and backoff_max must be positive")
        self.assembler = CanFrameAssembler()
        self._channel = FrameChannel(self.queue_frames)
        self._warn = RateLimitedLog(log)
        self._garbage_warn = RateLimitedLog(log)
        self._reopen_warn = RateLimitedLog(log)
        self._link: _Link | None = None
        self._generation = 0
        self._lost = asyncio.Event()
        self._lost_reason: BaseException | None = None
        self._task: asyncio.Task[None] | None = None
        self._releasing: asyncio.Future[None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread: int | None = None
        self._lock = threading.Lock()
        self._seen_lost = 0
        self._ever_connected = False
        self.connected = False
        #: The device the channel resolved to at the last open (a path channel such as slcan's).
        self.opened_path: str | None = None
        #: Reopen attempts since the last loss, and the wait before the latest one (s, capped).
        self._backoff = ReopenBackoff(self.backoff_max_s, BACKOFF_FIRST_S)

    @property
    def info(self) -> SourceInfo:
        a = self.assembler.counters
        extra = {
            "interface": self.interface,
            "channel": self.channel,
            "connected": str(self.connected),
            "lost": str(a.lost),
            "duplicates": str(a.duplicates),
            "stale": str(a.stale),
            "foreign": str(a.foreign),
        }
        if self.opened_path:
            extra["opened"] = self.opened_path
        return SourceInfo(url=self.url.raw, kind="can", description="VSTM over CAN", extra=extra)

    # -- bus lifecycle ------------------------------------------------------------------------------

    async def _connect(self) -> None:
        """Open the bus by its channel name and start a notifier on it (raises what python-can raises)."""
        import can

        def make_bus() -> Any:
            return can.Bus(interface=self.interface, channel=self.channel, **self.bus_kwargs)

        opening = asyncio.ensure_future(asyncio.to_thread(make_bus))
        try:
            bus = await asyncio.shield(opening)
        except asyncio.CancelledError:  # closed while opening: shut the bus down once it exists
            opening.add_done_callback(
                lambda f: None if f.cancelled() or f.exception() else _shutdown_bus(f.result())
            )
            raise
        self._generation += 1
        link = _Link(self._generation, bus)
        source = self

        class _Listener(can.Listener):
            def on_message_received(self, msg: Any) -> None:
                source._on_message(msg)

            def on_error(self, exc: Exception) -> None:
                source._on_reader_error(link, exc)

        self._lost.clear()
        self._lost_reason = None
        link.notifier = can.Notifier(bus, [_Listener()], timeout=READER_TIMEOUT_S)
        self._link = link
        self.connected = True
        self.opened_path = os.path.realpath(self.channel) if self.channel.startswith("/") else None

    async def _release(self) -> None:
        """Stop the notifier and shut the bus down; a partial capture frame counts as lost.

        The work runs to its end even when the caller is cancelled; ``close`` waits for it."""
        link, self._link = self._link, None
        self.connected = False
        if link is not None:

            def release() -> None:
                if link.notifier is not None:
                    link.notifier.stop()
                _shutdown_bus(link.bus)

            self._releasing = asyncio.ensure_future(asyncio.to_thread(release))
        releasing = self._releasing
        if releasing is None:
            return
        await asyncio.shield(releasing)
        if self._releasing is releasing:
            self._releasing = None
        if link is None:
            return
        with self._lock:  # the next link starts clean: its frame numbers may start anew
            old = self.assembler
            fresh = CanFrameAssembler()
            fresh.counters = old.counters
            fresh.counters.lost += old.open_frames
            self.assembler = fresh

    def _on_reader_error(self, link: _Link, exc: Exception) -> None:
        """Runs on the notifier's reader thread when ``bus.recv`` raised."""
        loop = self._loop
        if loop is None:
            return
        if _is_garbage(exc):
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._count_garbage, exc)
            return
        with contextlib.suppress(RuntimeError):  # loop closed while shutting down
            loop.call_soon_threadsafe(self._mark_lost, link.generation, exc)
        # Park this thread until the source stops the notifier: returning now would make python-can
        # call recv on the dead bus again at once, and again.
        deadline = time.monotonic() + READER_PARK_S
        while time.monotonic() < deadline:
            notifier = link.notifier
            if notifier is not None and notifier.stopped:
                return
            time.sleep(0.01)

    def _count_garbage(self, exc: BaseException) -> None:
        self.counters.corrupt_messages += 1
        self._garbage_warn.warning(
            "%s: unreadable message from the CAN adapter (%s); %d so far",
            self.url.raw,
            _reason(exc),
            self.counters.corrupt_messages,
        )

    def _mark_lost(self, generation: int, exc: BaseException) -> None:
        link = self._link
        if link is None or link.generation != generation or self._lost.is_set():
            return
        self._lost_reason = exc
        self._lost.set()

    async def open(self) -> None:
        try:
            import can  # noqa: F401
        except ImportError as exc:
            raise MissingExtraError("can", "python-can") from exc
        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()
        try:
            await self._connect()
        except Exception as exc:  # CanInterfaceNotImplementedError, CanInitializationError, ValueError ...
            if not self.wait:
                raise SourceError(f"cannot open CAN bus {self.interface}/{self.channel}: {exc}") from exc
            log.warning(
                "CAN bus %s/%s is not there yet (%s); waiting for it", self.interface, self.channel, exc
            )
        else:
            self._ever_connected = True
            log.info("CAN source open on %s/%s", self.interface, self.channel)
        self._task = asyncio.create_task(self._supervise(), name=f"can {self.interface}/{self.channel}")

    async def _supervise(self) -> None:
        """Wait for the bus to fail, then reopen it with capped exponential backoff."""
        while not self._closed:
            if self._link is not None:
                await self._lost.wait()
                reason = self._lost_reason
                await self._release()
                if self._closed:
                    return
                log.warning(
                    "CAN bus %s/%s went away (%s); reopening with backoff up to %.1f s",
                    self.interface,
                    self.channel,
                    _reason(reason),
                    self.backoff_max_s,
                )
            ok, _ = await self._backoff.retry(
                self._connect,
                closed=lambda: self._closed,
                on_failure=lambda err: self._reopen_warn.warning(
                    "CAN bus %s/%s still unavailable: %s", self.interface, self.channel, _reason(err)
                ),
            )
            if not ok:
                return
            if self._ever_connected:
                self.counters.reconnects += 1
                log.warning(
                    "CAN bus %s/%s is back (%s)",
                    self.interface,
                    self.channel,
                    self.opened_path or "reopened",
                )
            else:
                log.info("CAN bus %s/%s appeared", self.interface, self.channel)
            self._ever_connected = True

    # -- frames -------------------------------------------------------------------------------------

    def _on_message(self, msg: Any) -> None:
        """Runs on the notifier's reader thread."""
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
        self._hand_over(self._channel, [
            MarkerFrame(
                points=f.points,
                ids=f.ids,
                residuals=None,
                frame=f.frame,
                t_capture_us=f.t_capture_us,
                t_receive_us=t_rx,
                source_id=self.url.raw,
            )
            for f in frames
        ])

    async def read(self) -> MarkerFrame | None:
        return await self._channel.get()

    async def close(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        await self._release()
        self._channel.close()
