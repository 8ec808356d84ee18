"""The one interface every publisher implements.

A publisher is an async context manager. ``publish`` never blocks the pipeline: it hands the
frame to the publisher's own task(s) or drops it (counted). ``set_topology`` tells it which
subjects (segments, markers, sticks) exist; it is called before the first frame and again when
the model changes (calibration).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Self

from vststream.frames import PoseFrame
from vststream.wire.pose_json import MarkerPlacement


@dataclass(frozen=True, slots=True, kw_only=True)
class SubjectTopology:
    """What clients need to know of a subject before its frames (the WebSocket hello)."""

    name: str
    segments: tuple[tuple[str, str | None], ...]  # (name, parent or None), topological order
    markers: tuple[str, ...]
    sticks: tuple[tuple[str, str], ...]
    #: marker -> (segment, local position mm): where the model puts each marker, so a viewer can
    #: draw predicted markers; None when unknown. Travels with the topology, so a model swapped
    #: by calibration updates it too.
    marker_positions: Mapping[str, MarkerPlacement] | None = None


class Publisher(ABC):
    """Base class of every publisher; ``aclose`` is idempotent."""

    def __init__(self) -> None:
        self._closed = False
        self.topology: tuple[SubjectTopology, ...] = ()

    @abstractmethod
    async def open(self) -> None: ...

    @abstractmethod
    def publish(self, frame: PoseFrame) -> None:
        """Hand one frame over without awaiting; never raises for a slow or broken peer."""

    @abstractmethod
    async def close(self) -> None: ...

    def set_topology(self, subjects: Sequence[SubjectTopology]) -> None:
        self.topology = tuple(subjects)

    async def aclose(self) -> None:
        if self._closed:
            return
        self._closed = True
        await self.close()

    async def __aenter__(self) -> Self:
        await self.open()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.aclose()
