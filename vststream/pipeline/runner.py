"""The pipeline: sources → (merge) → processor (label + solve) → publishers, in one event loop.

Every hand-over is a ``LatestChannel``: when the processor falls behind, the newest frame wins
and the drop is counted. Each frame keeps its capture time and gets its per-stage latencies
stamped (``ingest`` = processing start − receive; the processor adds ``label`` and ``solve``;
``publish`` = hand-over to publishers − end of processing; ``total`` = publish − receive).

Sources are opened through factories so a source that fails or ends can be reopened with a capped
backoff (the one reconnect loop of the daemon). Frames from several sources are either merged by
capture time into one frame for one processor (``Route`` with several sources) or routed one
source per processor (one ``Route`` each).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from vststream.errors import SourceError
from vststream.frames import MarkerFrame, PoseFrame, now_us
from vststream.metrics import Registry
from vststream.pipeline.channel import ChannelClosed, LatestChannel
from vststream.publishers.base import Publisher, SubjectTopology
from vststream.sources.base import Source

log = logging.getLogger(__name__)

#: Reconnect backoff of a failed source: first wait, cap (s).
BACKOFF_FIRST_S = 0.2
BACKOFF_MAX_S = 5.0
#: Frames from different sources whose capture times differ by less than this are merged (µs).
DEFAULT_MERGE_WINDOW_US = 2000
#: Default capacity of the channel in front of each processor: frames that wait while one is being
#: labeled and solved. Beyond it the oldest is dropped (latest wins). 2 absorbs one slow frame (a
#: re-acquisition) without a drop while keeping the added delay to two frame periods.
PROCESS_CHANNEL_CAPACITY = 2


class Processor(Protocol):
    """What the pipeline needs of the labeler + solver (``vststream.labeling.processor``)."""

    def process(self, frame: MarkerFrame) -> PoseFrame: ...

    def topology(self) -> list[SubjectTopology]: ...


@dataclass(slots=True, kw_only=True)
class SourceSlot:
    """One configured source: how to build it, and its live state."""

    url: str
    factory: Callable[[], Source]
    source: Source | None = None
    frames: int = 0
    restarts: int = 0
    ended: bool = False
    corrupt_seen: dict[str, int] = field(default_factory=dict)


@dataclass(slots=True, kw_only=True)
class Route:
    """Frames of ``sources`` (indices into the pipeline's slots) go to ``processor``."""

    sources: tuple[int, ...]
    processor: Processor


class _Merger:
    """Combines the frames of several sources that belong to one capture instant.

    A bucket collects at most one frame per source; it is emitted when every source has given
    one, or when a frame arrives that does not fit it (its source is already in the bucket, or its
    capture time is more than ``window_us`` away).
    """

    def __init__(self, n_sources: int, window_us: int) -> None:
        self.n = n_sources
        self.window_us = window_us
        self.bucket: dict[int, MarkerFrame] = {}

    def add(self, idx: int, frame: MarkerFrame) -> list[MarkerFrame]:
        out: list[MarkerFrame] = []
        if self.bucket:
            t0 = next(iter(self.bucket.values())).t_capture_us
            if idx in self.bucket or abs(frame.t_capture_us - t0) > self.window_us:
                out.append(self.flush())
        self.bucket[idx] = frame
        if len(self.bucket) >= self.n:
            out.append(self.flush())
        return out

    def flush(self) -> MarkerFrame:
        frames = [self.bucket[k] for k in sorted(self.bucket)]
        self.bucket = {}
        if len(frames) == 1:
            return frames[0]
        points = np.concatenate([f.points for f in frames], axis=0)
        residuals = None
        if all(f.residuals is not None for f in frames):
            residuals = np.concatenate([f.residuals for f in frames if f.residuals is not None])
        first = frames[0]
        return MarkerFrame(
            points=points,
            ids=None,  # ids of different devices do not share a name space
            residuals=residuals,
            frame=first.frame,
            t_capture_us=first.t_capture_us,
            t_receive_us=min(f.t_receive_us for f in frames),
            source_id="+".join(f.source_id for f in frames),
        )


def declare_metrics(reg: Registry) -> None:
    reg.declare("vststream_frames_in_total", "counter", "Marker frames received, per source.")
    reg.declare("vststream_frames_processed_total", "counter", "Frames labeled and solved.")
    reg.declare("vststream_frames_out_total", "counter", "Pose frames handed to the publishers.")
    reg.declare("vststream_dropped_total", "counter", "Frames dropped because a stage fell behind, per stage.")
    reg.declare("vststream_corrupt_total", "counter", "Corrupt input counted by the sources, per source and kind.")
    reg.declare("vststream_source_restarts_total", "counter", "Times a source was reopened after failing or ending.")
    reg.declare("vststream_process_errors_total", "counter", "Frames the processor raised on (dropped).")
    reg.declare("vststream_stage_latency_us", "histogram", "Per-stage latency of published frames, µs.")


class Pipeline:
    """Runs every source, route and the publish hand-over as tasks of the caller's TaskGroup."""

    def __init__(
        self,
        *,
        sources: Sequence[SourceSlot],
        routes: Sequence[Route],
        publishers: Sequence[Publisher],
        metrics: Registry,
        raw_taps: Sequence[Callable[[MarkerFrame], None]] = (),
        merge_window_us: int = DEFAULT_MERGE_WINDOW_US,
        restart_sources: bool = True,
        processing: str = "thread",
        queue_frames: int = PROCESS_CHANNEL_CAPACITY,
    ) -> None:
        if processing not in ("thread", "inline"):
            raise ValueError(f"processing must be 'thread' or 'inline', got {processing!r}")
        self.processing = processing
        #: One worker thread per route: the loop keeps reading sockets and sending frames while a
        #: frame is labeled and solved, so the newest input is what gets processed next.
        self._executors = [
            ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"process{i}") for i in range(len(routes))
        ] if processing == "thread" else []
        self.slots = list(sources)
        self.routes = list(routes)
        self.publishers = list(publishers)
        self.metrics = metrics
        self.raw_taps = list(raw_taps)
        self.restart_sources = restart_sources
        self._route_of: dict[int, int] = {}
        for r_i, r in enumerate(self.routes):
            for s in r.sources:
                self._route_of[s] = r_i
        self._channels = [LatestChannel[MarkerFrame](queue_frames, name=f"route{i}") for i in range(len(self.routes))]
        self._mergers = [_Merger(len(r.sources), merge_window_us) for r in self.routes]
        #: monotonic time of the last frame from any source (None = none yet).
        self.last_frame_monotonic: float | None = None
        self.frames_out = 0
        self._stopping = asyncio.Event()
        declare_metrics(metrics)
        metrics.add_collector(self._collect)

    # -- topology --------------------------------------------------------------------------

    def topology(self) -> list[SubjectTopology]:
        out: list[SubjectTopology] = []
        for r in self.routes:
            topo = getattr(r.processor, "topology", None)
            if topo is None:
                return []  # the caller falls back to the skeletons
            out.extend(topo())
        return out

    def push_topology(self) -> None:
        topo = self.topology()
        for p in self.publishers:
            p.set_topology(topo)

    # -- running ---------------------------------------------------------------------------

    async def open_sources(self) -> None:
        """Open every source once; a source that cannot be opened at start is a user error."""
        for slot in self.slots:
            src = slot.factory()
            try:
                await src.__aenter__()
            except SourceError:
                raise
            except OSError as exc:
                raise SourceError(f"source {slot.url}: cannot open: {exc}") from exc
            slot.source = src

    def start(self, tg: asyncio.TaskGroup) -> list[asyncio.Task[None]]:
        tasks = [tg.create_task(self._read_source(i), name=f"source:{s.url}") for i, s in enumerate(self.slots)]
        tasks += [tg.create_task(self._process(i), name=f"process:{i}") for i in range(len(self.routes))]
        return tasks

    def stop_sources(self) -> None:
        """Ask every source reader to stop; processing drains what is in the channels."""
        self._stopping.set()

    async def close_sources(self) -> None:
        for slot in self.slots:
            if slot.source is not None:
                try:
                    await slot.source.aclose()
                except Exception:  # a broken transport must not stop the shutdown
                    log.exception("closing source %s", slot.url)

    async def _read_source(self, idx: int) -> None:
        slot = self.slots[idx]
        backoff = BACKOFF_FIRST_S
        stop = asyncio.ensure_future(self._stopping.wait())
        try:
            while not self._stopping.is_set():
                if slot.source is None:
                    src = slot.factory()
                    try:
                        await src.__aenter__()
                    except (SourceError, OSError) as exc:
                        log.warning("source %s: cannot reopen (%s); retrying in %.1f s", slot.url, exc, backoff)
                        await self._sleep_or_stop(backoff)
                        backoff = min(backoff * 2, BACKOFF_MAX_S)
                        continue
                    slot.source = src
                    slot.corrupt_seen = {}
                    slot.restarts += 1
                    self.metrics.inc("vststream_source_restarts_total", source=slot.url)
                    log.info("source %s reopened", slot.url)
                src = slot.source
                ended = False
                try:
                    while True:
                        nxt = asyncio.ensure_future(src.__anext__())
                        done, _ = await asyncio.wait({nxt, stop}, return_when=asyncio.FIRST_COMPLETED)
                        if nxt not in done:
                            nxt.cancel()
                            return
                        try:
                            frame = nxt.result()
                        except StopAsyncIteration:
                            ended = True
                            break
                        backoff = BACKOFF_FIRST_S
                        self._on_frame(idx, frame)
                except (OSError, SourceError) as exc:
                    log.warning("source %s failed: %s", slot.url, exc)
                except Exception:  # a bug in one source must not stop the daemon: log it, reopen
                    log.exception("source %s raised; reopening it", slot.url)
                if ended:
                    log.info("source %s ended", slot.url)
                try:
                    await src.aclose()
                except Exception:
                    log.exception("closing source %s", slot.url)
                slot.source = None
                if ended and not self.restart_sources:
                    slot.ended = True
                    return
                await self._sleep_or_stop(backoff)
                backoff = min(backoff * 2, BACKOFF_MAX_S)
        finally:
            stop.cancel()

    async def _sleep_or_stop(self, seconds: float) -> None:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._stopping.wait(), timeout=seconds)

    def _on_frame(self, idx: int, frame: MarkerFrame) -> None:
        slot = self.slots[idx]
        slot.frames += 1
        self.last_frame_monotonic = time.monotonic()
        self.metrics.inc("vststream_frames_in_total", source=slot.url)
        for tap in self.raw_taps:
            tap(frame)
        r_i = self._route_of.get(idx)
        if r_i is None:
            return
        ch = self._channels[r_i]
        if len(self.routes[r_i].sources) == 1:
            outs = [frame]
        else:
            outs = self._mergers[r_i].add(self.routes[r_i].sources.index(idx), frame)
        for f in outs:
            if not ch.put(f):
                self.metrics.inc("vststream_dropped_total", stage="process")

    async def _next_frame(self, ch: LatestChannel[MarkerFrame], stop: asyncio.Future[Any]) -> MarkerFrame | None:
        """The next frame to process, or None when the pipeline stops."""
        frame = ch.get_nowait()
        if frame is not None:
            return frame
        if self._stopping.is_set():
            return None
        getter: asyncio.Future[Any] = asyncio.ensure_future(ch.get())
        done, _ = await asyncio.wait({getter, stop}, return_when=asyncio.FIRST_COMPLETED)
        if getter not in done:
            getter.cancel()
            return None
        try:
            got: MarkerFrame = getter.result()
            return got
        except ChannelClosed:
            return None

    async def _process(self, r_i: int) -> None:
        ch = self._channels[r_i]
        proc = self.routes[r_i].processor
        loop = asyncio.get_running_loop()
        stop = asyncio.ensure_future(self._stopping.wait())
        executor = self._executors[r_i] if self._executors else None
        # thread mode: the next frame is handed to the worker *before* the current one is published,
        # so label + solve of frame n+1 overlap the fan-out of frame n
        pending: tuple[MarkerFrame, int, asyncio.Future[PoseFrame]] | None = None
        try:
            while True:
                if pending is None:
                    frame = await self._next_frame(ch, stop)
                    if frame is None:
                        return
                    t_start = now_us()
                    if executor is None:
                        try:
                            pose = proc.process(frame)
                        except Exception:
                            self._process_failed(frame)
                            continue
                        self._processed(frame, pose, t_start)
                        await asyncio.sleep(0)  # let the relays and the sockets run between frames
                        continue
                    pending = (frame, t_start, loop.run_in_executor(executor, proc.process, frame))
                frame, t_start, fut = pending
                pending = None
                try:
                    pose = await fut
                except Exception:
                    self._process_failed(frame)
                    continue
                nxt = ch.get_nowait()
                if nxt is not None:
                    pending = (nxt, now_us(), loop.run_in_executor(executor, proc.process, nxt))
                self._processed(frame, pose, t_start)
                await asyncio.sleep(0)
        finally:
            stop.cancel()
            if pending is not None:
                pending[2].cancel()

    async def call_processors(self, method: str, *args: object) -> int:
        """Call ``method(*args)`` on every route's processor that has it, in that route's worker
        thread (so it never runs during a frame); returns how many were called."""
        loop = asyncio.get_running_loop()
        n = 0
        for i, r in enumerate(self.routes):
            fn = getattr(r.processor, method, None)
            if fn is None:
                continue
            if self._executors:
                await loop.run_in_executor(self._executors[i], fn, *args)
            else:
                fn(*args)
            n += 1
        return n

    def shutdown_executors(self) -> None:
        for ex in self._executors:
            ex.shutdown(wait=False, cancel_futures=True)

    def _process_failed(self, frame: MarkerFrame) -> None:
        self.metrics.inc("vststream_process_errors_total")
        log.exception("processor failed on frame %d from %s (frame dropped)", frame.frame, frame.source_id)

    def _processed(self, frame: MarkerFrame, pose: PoseFrame, t_start: int) -> None:
        self.metrics.inc("vststream_frames_processed_total")
        t_done = now_us()
        lat = pose.latency_us
        lat["ingest"] = max(0, t_start - frame.t_receive_us)
        if "label" not in lat and "solve" not in lat:
            lat["solve"] = t_done - t_start
        self.publish(pose, t_done)

    def publish(self, pose: PoseFrame, t_processed_us: int) -> None:
        t_pub = now_us()
        lat = pose.latency_us
        lat["publish"] = max(0, t_pub - t_processed_us)
        lat["total"] = max(0, t_pub - pose.t_receive_us)
        for p in self.publishers:
            try:
                p.publish(pose)
            except Exception:
                log.exception("publisher %s failed on frame %d", type(p).__name__, pose.frame)
        self.frames_out += 1
        self.metrics.inc("vststream_frames_out_total")
        for stage, v in lat.items():
            self.metrics.histogram("vststream_stage_latency_us", stage=stage).observe(v)

    def _collect(self) -> None:
        for slot in self.slots:
            src = slot.source
            if src is None:
                continue
            c = src.counters
            for kind, v in (
                ("bytes", c.corrupt_bytes),
                ("messages", c.corrupt_messages),
                ("invalid_points", c.invalid_points),
                ("dropped", c.dropped),
            ):
                key = f"{kind}"
                prev = slot.corrupt_seen.get(key, 0)
                if v > prev:
                    self.metrics.inc("vststream_corrupt_total", v - prev, source=slot.url, kind=kind)
                slot.corrupt_seen[key] = v
