"""The one interface every marker source implements.

A source is an async context manager and an async iterator of ``MarkerFrame``::

    async with open_source("udp://127.0.0.1:9000") as src:
        async for frame in src:
            ...

Remote garbage never raises out of a source: it is counted in ``counters`` and logged at most
once a second. Exceptions are for bad configuration (``SourceError``) and programming errors.
A source that ends (a file replay without loop) stops the iteration.
"""

from __future__ import annotations

import asyncio
import logging
import time
from abc import ABC, abstractmethod
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import ClassVar, Self, TypeVar
from urllib.parse import parse_qs, urlsplit

from vststream.errors import SourceError
from vststream.frames import MarkerFrame
from vststream.sources._bounded import FrameChannel


@dataclass(slots=True)
class SourceCounters:
    """Running totals of one source. Only ever incremented."""

    frames: int = 0
    dropped: int = 0
    corrupt_bytes: int = 0
    corrupt_messages: int = 0
    invalid_points: int = 0
    resyncs: int = 0
    reconnects: int = 0

    def as_dict(self) -> dict[str, int]:
        return {
            "frames": self.frames,
            "dropped": self.dropped,
            "corrupt_bytes": self.corrupt_bytes,
            "corrupt_messages": self.corrupt_messages,
            "invalid_points": self.invalid_points,
            "resyncs": self.resyncs,
            "reconnects": self.reconnects,
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class SourceInfo:
    """What a source is: its URL, its kind and a human description (``vststream probe``)."""

    url: str
    kind: str
    description: str = ""
    rate_hz: float | None = None
    extra: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True, slots=True, kw_only=True)
class SourceUrl:
    """A parsed source URL: ``scheme://netloc/path?query``."""

    raw: str
    scheme: str
    netloc: str
    path: str
    query: dict[str, str]

    @classmethod
    def parse(cls, url: str) -> SourceUrl:
        try:
            parts = urlsplit(url)
            parts.port  # noqa: B018 - validates the port (range, digits) now, not at open time
        except ValueError as exc:
            raise SourceError(f"source URL {url!r} is malformed: {exc}") from None
        if not parts.scheme:
            raise SourceError(f"source URL {url!r} has no scheme (e.g. udp://127.0.0.1:9000)")
        query: dict[str, str] = {}
        for key, values in parse_qs(parts.query, keep_blank_values=True).items():
            query[key] = values[-1]
        return cls(raw=url, scheme=parts.scheme.lower(), netloc=parts.netloc, path=parts.path, query=query)

    def get_float(self, key: str, default: float) -> float:
        if key not in self.query:
            return default
        try:
            return float(self.query[key])
        except ValueError:
            raise SourceError(f"source URL {self.raw!r}: {key}={self.query[key]!r} is not a number") from None

    def get_int(self, key: str, default: int) -> int:
        if key not in self.query:
            return default
        try:
            return int(self.query[key])
        except ValueError:
            raise SourceError(f"source URL {self.raw!r}: {key}={self.query[key]!r} is not an integer") from None

    def get_bool(self, key: str, default: bool) -> bool:
        if key not in self.query:
            return default
        v = self.query[key].strip().lower()
        if v in {"1", "true", "yes", "on", ""}:
            return True
        if v in {"0", "false", "no", "off"}:
            return False
        raise SourceError(f"source URL {self.raw!r}: {key}={self.query[key]!r} is not a boolean")


class RateLimitedLog:
    """Log a recurring problem at most once per ``interval`` seconds, with a count of repeats."""

    def __init__(self, logger: logging.Logger, interval: float = 1.0) -> None:
        self._logger = logger
        self._interval = interval
        self._last = -1e18
        self._suppressed = 0

    def warning(self, msg: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._last >= self._interval:
            if self._suppressed:
                msg = msg + f" (and {self._suppressed} more since the last report)"
            self._logger.warning(msg, *args)
            self._last = now
            self._suppressed = 0
        else:
            self._suppressed += 1


T = TypeVar("T")

#: First wait before a reopen attempt (doubling after each failure up to the source's cap).
BACKOFF_FIRST_S = 0.05


class ReopenBackoff:
    """The one reconnect loop of the sources: capped exponential backoff between attempts.

    ``delay_s`` is the wait before the latest attempt and ``attempts`` how many were made since the
    transport was lost (both shown by the sources as ``backoff_s`` / ``reopen_attempts``).
    """

    def __init__(self, max_s: float, first_s: float = BACKOFF_FIRST_S) -> None:
        self.max_s = max_s
        self.first_s = first_s
        self.delay_s = 0.0
        self.attempts = 0

    async def retry(
        self,
        connect: Callable[[], Awaitable[T]],
        *,
        closed: Callable[[], bool],
        on_failure: Callable[[Exception], None],
    ) -> tuple[bool, T | None]:
        """Wait, try ``connect``, double the wait (up to ``max_s``) after each failure.

        Returns (True, what connect returned), or (False, None) once ``closed()`` says to stop.
        """
        delay = self.first_s
        self.attempts = 0
        while not closed():
            self.delay_s = delay
            await asyncio.sleep(delay)
            self.attempts += 1
            try:
                return True, await connect()
            except Exception as err:  # the transport is still gone: report (rate-limited) and wait longer
                on_failure(err)
                delay = min(delay * 2, self.max_s)
        return False, None


class Reopening:
    """Mixin of the sources that reopen a lost transport through a ``ReopenBackoff``."""

    _backoff: ReopenBackoff

    @property
    def backoff_s(self) -> float:
        """The wait before the latest reopen attempt (s)."""
        return self._backoff.delay_s

    @property
    def reopen_attempts(self) -> int:
        """Reopen attempts since the transport was lost."""
        return self._backoff.attempts


class Source(ABC):
    """Base class of every marker source.

    Subclasses implement ``open``, ``read`` and ``close`` and set ``URL_FORMS``; ``aclose`` is
    idempotent. ``read`` returns the next frame, or ``None`` when the source has ended.
    """

    #: URL forms shown by ``vststream sources``.
    URL_FORMS: ClassVar[tuple[str, ...]] = ()
    #: One line for ``vststream sources``.
    DESCRIPTION: ClassVar[str] = ""

    def __init__(self, url: SourceUrl) -> None:
        self.url = url
        self.counters = SourceCounters()
        self._closed = False
        self._opened = False
        #: Set by the pipeline while the source is open: a source that gets its frames in an
        #: event-loop callback (UDP, serial, CAN) offers a lone one to it (``_hand_over``); True
        #: means the pipeline took the frame, and ``read`` never returns it.
        self.push: Callable[[MarkerFrame], bool] | None = None

    def _hand_over(self, channel: FrameChannel, frames: Sequence[MarkerFrame]) -> None:
        """The frames one event-loop callback brought. A lone frame with nothing queued is offered
        to ``push`` (the pipeline may label it right there); otherwise, and when it declines, they
        go to ``channel`` (several at once are a backlog, for its latest-wins), each frame the
        channel pushes out counted as dropped. Either way the frames stay in order."""
        push = self.push
        if push is not None and len(frames) == 1 and not len(channel) and push(frames[0]):
            self.counters.frames += 1
            return
        for f in frames:
            if channel.put(f):
                self.counters.dropped += 1

    @classmethod
    def from_url(cls, url: SourceUrl) -> Self:
        """Build (not open) the source from its URL; raise ``SourceError`` for a bad URL."""
        return cls(url)

    @property
    @abstractmethod
    def info(self) -> SourceInfo: ...

    @abstractmethod
    async def open(self) -> None:
        """Acquire the transport. Raise ``SourceError`` when it cannot be opened at all."""

    @abstractmethod
    async def read(self) -> MarkerFrame | None:
        """The next frame, or ``None`` when the source has ended. Never raises for bad input."""

    @abstractmethod
    async def close(self) -> None:
        """Release the transport."""

    async def aclose(self) -> None:
        if self._closed:
            return
        self._closed = True
        await self.close()

    async def __aenter__(self) -> Self:
        await self.open()
        self._opened = True
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.aclose()

    def __aiter__(self) -> Self:
        return self

    async def __anext__(self) -> MarkerFrame:
        frame = await self.read()
        if frame is None:
            raise StopAsyncIteration
        self.counters.frames += 1
        return frame
