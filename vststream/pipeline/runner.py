"""The pipeline: sources → (merge) → processor (label + solve) → publishers, in one event loop.

Every hand-over is a ``LatestChannel``: when the processor falls behind, the newest frame wins
and the drop is counted. Each frame keeps its capture time and gets its per-stage latencies
stamped (µs): ``ingest`` = processing start − receive; the processor adds ``label`` and ``solve``,
and ``pack`` is the rest of its ``process()`` call; a frame that went through the worker thread
adds ``dispatch`` (handed over → the worker started it) and ``return`` (the worker finished → the
loop has it again); ``publish`` = hand-over to the publishers − end of processing; ``total`` =
publish − receive. The fan-out itself (encode + write to every client) is the metric stage
``fanout``; it cannot be in the frame it sends.

Processing modes: ``"auto"`` (the daemon's ``thread``) runs label + solve on the event loop while
frames are cheap and in the route's worker thread while they are slow (a boot); ``"thread"``
always in the worker (used for a child process, whose round trip must never block the loop);
``"inline"`` always on the loop. Measured with benchmarks/bench_e2e.py: on the loop a frame saves
the two thread wake-ups and the GIL hand-overs (a thread competing with the loop for the GIL cut
1 000 Hz to ~6 000 of 10 000 frames processed, with the daemon not even CPU-bound).

A source that gets its frames in an event-loop callback (UDP, serial, CAN) hands each one straight to the
pipeline (``Source.push``) when nothing is in flight and the route runs frames on the loop: the
frame is labeled, solved and published from that callback, without the two channel hand-overs
(each a task wake-up, dearest after the loop slept). Otherwise, and for a stale frame, it takes
the channels as every other source's frames do.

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
from collections.abc import Awaitable, Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from vststream.errors import SourceError
from vststream.frames import MarkerFrame, PoseFrame, now_us
from vststream.metrics import Histogram, Registry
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


#: ``processing`` modes of the pipeline: label + solve always in the route's worker thread; always
#: on the event loop; or on the event loop while frames are cheap and in the worker while they are
#: not ("auto").
#: "remote": the processor is a ``RemoteProcessor`` (a child process) whose pipe the loop reads
#: itself (``submit``), without a thread in between.
PROCESSING_MODES = ("auto", "thread", "inline", "remote")
#: "auto": a frame whose label + solve took longer than this (µs) sends the next ones to the worker
#: thread, and one that took less in the worker brings them back to the loop. Tracking costs ~0.5 ms
#: a frame here; booting a subject or searching for a lost one costs 2-100 ms, which on the loop
#: would hold back every socket. On the loop a frame saves the two thread wake-ups (~0.15 ms at
#: p50, ~0.6 ms at p99 measured at 240 Hz) and the GIL hand-overs.
INLINE_BUDGET_US = 10_000


#: A frame whose capture time is this much further behind the wall clock than the stream's usual
#: lag (µs) is stale: the loop fell behind and frames queued up (in the socket buffer, where the
#: latest-wins channel cannot see them). Stale frames are dropped unprocessed (counted) while a newer
#: one waits, which costs ~30 µs instead of a label + solve, until a frame is within
#: ``STALE_RESUME_US`` of the usual lag again (the backlog is drained, not kept at the threshold).
#: Measured at 1000 Hz on the loaded 2-core machine: without it a loop that fell behind published
#: frames 2-3 s late; a 10 ms threshold also dropped the catch-up bursts of a sender that was itself
#: descheduled; 50 ms without the resume level kept the stream ~50 ms behind.
STALE_AFTER_US = 20_000
STALE_RESUME_US = 5_000
#: How fast the usual lag may creep up (µs per frame): device clocks drift.
LAG_DRIFT_US_PER_FRAME = 1
#: Frames still stale after this long (µs) mean the capture clock jumped (a device restarted), not a
#: backlog (skipping drains a full socket buffer in ~0.2 s): the new lag becomes the usual one.
STALE_RESET_US = 1_000_000
#: Loop iterations a stale frame waits for a newer one (a datagram takes two to reach the channel).
STALE_LOOK_AHEAD_LOOPS = 3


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


#: A frame's result on its way back from the worker thread or the child: (pose, t_start, t_end).
_Future = asyncio.Future[tuple[PoseFrame, int, int]]


def _timed_process(proc: Processor, frame: MarkerFrame) -> tuple[PoseFrame, int, int]:
    """Runs in the worker thread: the pose and when ``process()`` started and ended (µs)."""
    t0 = now_us()
    pose = proc.process(frame)
    return pose, t0, now_us()


def declare_metrics(reg: Registry) -> None:
    reg.declare("vststream_frames_in_total", "counter", "Marker frames received, per source.")
    reg.declare("vststream_frames_processed_total", "counter", "Frames labeled and solved.")
    reg.declare("vststream_frames_inline_total", "counter",
                "Frames labeled and solved on the event loop rather than in the worker thread.")
    reg.declare("vststream_frames_direct_total", "counter",
                "Of those, frames labeled in the source's receive callback, not through the channels.")
    reg.declare("vststream_frames_out_total", "counter", "Pose frames handed to the publishers.")
    reg.declare("vststream_dropped_total", "counter", "Frames dropped because a stage fell behind, per stage.")
    reg.declare("vststream_stale_dropped_total", "counter",
                "Frames dropped unprocessed because they arrived too far behind the stream (included in dropped).")
    reg.declare("vststream_corrupt_total", "counter", "Corrupt input counted by the sources, per source and kind.")
    reg.declare("vststream_source_restarts_total", "counter", "Times a source was reopened after failing or ending.")
    reg.declare("vststream_process_errors_total", "counter", "Frames the processor raised on (dropped).")
    reg.declare("vststream_stage_latency_us", "histogram",
                "Per-stage latency of published frames, µs (stage fanout: handing one frame to every publisher).")
    reg.declare("vststream_subject_events_total", "counter",
                "Labeler events per subject and event: boots, boot_attempts, reinits (with root_, stuck_ and "
                "pose_reinits among them), pose_repairs, gap_boots(_found), lost_events, reacquisitions, wrong_ids.")
    reg.declare("vststream_subject_tracking", "gauge", "1 while the subject is tracked, 0 while it is being booted.")
    reg.declare("vststream_subject_quality", "gauge", "The subject's quality in [0, 1] in the last frame processed.")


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
        processing: str = "auto",
        queue_frames: int = PROCESS_CHANNEL_CAPACITY,
        stale_after_us: int = STALE_AFTER_US,
    ) -> None:
        if processing not in PROCESSING_MODES:
            raise ValueError(f"processing must be one of {', '.join(PROCESSING_MODES)}, got {processing!r}")
        self.processing = processing
        #: One worker thread per route ("thread" and "auto"): the loop keeps reading sockets and
        #: sending frames while a frame is labeled and solved, so the newest input is what gets
        #: processed next.
        self._executors = [
            ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"process{i}") for i in range(len(routes))
        ] if processing in ("auto", "thread") else []
        #: held while ``call_processors`` runs a method in a route's worker, so no frame is
        #: processed inline at the same time
        self._route_locks = [asyncio.Lock() for _ in routes]
        self.inline_budget_us = INLINE_BUDGET_US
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
        #: running totals, copied into the registry when it is rendered (cheaper than a labelled
        #: increment per frame)
        self.frames_out = 0
        self.frames_processed = 0
        self.frames_inline = 0
        #: frames being processed in a worker thread now (``daemon``'s busy polling pauses: its
        #: spinning would hold the GIL the worker needs)
        self.in_worker = 0
        self.dropped_process = 0
        #: of those, frames dropped unprocessed because they were stale (``STALE_AFTER_US``)
        self.dropped_stale = 0
        self._stopping = asyncio.Event()
        self._readers: list[asyncio.Task[None]] = []
        self._awaiting_frame = [False] * len(self.slots)
        #: per route: its processing loop waits on an empty channel with no frame in hand; and, set
        #: by that loop when it runs frames on the event loop, whether it would run one there now
        #: and running it (``_direct`` uses both)
        self._idle = [False] * len(self.routes)
        self._on_loop: list[tuple[Callable[[], bool], Callable[[MarkerFrame], object]] | None] = [None] * len(self.routes)
        #: per route, a frame ``_direct`` found stale and queued: ``_skip_stale`` does not judge it again
        self._judged_stale: list[MarkerFrame | None] = [None] * len(self.routes)
        #: frames labeled in the source's callback, not through the channels (``_direct``)
        self.frames_direct = 0
        #: exceptions raised by the raw taps (logged, the frame goes on)
        self.tap_errors = 0
        declare_metrics(metrics)
        self._stage_hists: dict[str, Histogram] = {}
        #: per route, the smallest (wall clock − capture time) seen, drifting up slowly (µs)
        self._lag_floor: list[int | None] = [None] * len(self.routes)
        self._stale_since: list[int | None] = [None] * len(self.routes)
        self._draining = [False] * len(self.routes)
        #: ``STALE_AFTER_US`` unless the config says otherwise (``pipeline.stale_after_ms``)
        self.stale_after_us = int(stale_after_us)
        #: while draining a backlog, "fresh" again within this (never above the threshold itself)
        self._stale_resume_us = min(STALE_RESUME_US, self.stale_after_us)
        self._fanout_hist = metrics.histogram("vststream_stage_latency_us", stage="fanout")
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
        for idx, slot in enumerate(self.slots):
            src = slot.factory()
            try:
                await src.__aenter__()
            except SourceError:
                raise
            except OSError as exc:
                raise SourceError(f"source {slot.url}: cannot open: {exc}") from exc
            slot.source = src
            self._install_push(idx, src)

    def start(self, tg: asyncio.TaskGroup) -> list[asyncio.Task[None]]:
        self._readers = [tg.create_task(self._read_source(i), name=f"source:{s.url}") for i, s in enumerate(self.slots)]
        tasks = list(self._readers)
        tasks += [tg.create_task(self._process(i), name=f"process:{i}") for i in range(len(self.routes))]
        return tasks

    def stop_sources(self) -> None:
        """Ask every source reader to stop; processing drains what is in the channels, then ends."""
        self._stopping.set()
        for i, task in enumerate(self._readers):
            # a reader waiting for its next frame is cancelled (it returns); one that is reopening
            # its source sees the event at its next step
            if self._awaiting_frame[i] and not task.done():
                task.cancel()
        for ch in self._channels:
            ch.close()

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
                self._install_push(idx, src)
                slot.corrupt_seen = {}
                slot.restarts += 1
                self.metrics.inc("vststream_source_restarts_total", source=slot.url)
                log.info("source %s reopened", slot.url)
            src = slot.source
            ended = False
            try:
                while True:
                    # awaited directly (no task, no asyncio.wait per frame): stop_sources()
                    # cancels this await
                    self._awaiting_frame[idx] = True
                    try:
                        frame = await src.__anext__()
                    except StopAsyncIteration:
                        ended = True
                        break
                    except asyncio.CancelledError:
                        if self._stopping.is_set():
                            return
                        raise
                    finally:
                        self._awaiting_frame[idx] = False
                    backoff = BACKOFF_FIRST_S
                    self._on_frame(idx, frame)
                    if self._stopping.is_set():
                        return
            except (OSError, SourceError) as exc:
                log.warning("source %s failed: %s", slot.url, exc)
            except Exception:  # a bug in one source must not stop the daemon: log it, reopen
                log.exception("source %s raised; reopening it", slot.url)
            if ended:
                log.info("source %s ended", slot.url)
            src.push = None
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

    async def _sleep_or_stop(self, seconds: float) -> None:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._stopping.wait(), timeout=seconds)

    def _install_push(self, idx: int, src: Source) -> None:
        """Let the source hand its frames to ``_direct`` when its route processes on the loop."""
        r_i = self._route_of.get(idx)
        if r_i is not None and len(self.routes[r_i].sources) == 1 and self.processing in ("auto", "inline"):
            src.push = lambda frame: self._direct(idx, r_i, frame)

    def _direct(self, idx: int, r_i: int, frame: MarkerFrame) -> bool:
        """A frame straight from the source's callback (``Source.push``): when nothing is in flight
        (the reader waits for its next frame, the route's loop for its next one, the channel is
        empty) and the route would run it on the loop, it is labeled, solved and published here,
        saving the two task wake-ups of the channels (~35 µs of ``ingest`` at 240 Hz after an idle
        gap). A stale frame is queued for the processing loop, which looks for a newer one first.
        False: the source queues the frame as usual."""
        on_loop = self._on_loop[r_i]
        ch = self._channels[r_i]
        if (on_loop is None or not self._awaiting_frame[idx] or not self._idle[r_i] or len(ch) or ch.closed
                or self._stopping.is_set() or not on_loop[0]()):
            return False
        self._count_frame(idx, frame)
        if self._stale(r_i, frame):
            self._judged_stale[r_i] = frame
            ch.put(frame)  # the channel is empty: nothing is dropped
            return True
        self.frames_direct += 1
        on_loop[1](frame)
        return True

    def _count_frame(self, idx: int, frame: MarkerFrame) -> None:
        slot = self.slots[idx]
        slot.frames += 1
        self.last_frame_monotonic = time.monotonic()
        for tap in self.raw_taps:
            try:
                tap(frame)
            except Exception:  # a failing tap (the raw recording) costs neither the frame nor the source
                self.tap_errors += 1
                if self.tap_errors <= 5 or self.tap_errors % 1000 == 0:
                    log.exception("raw tap failed on frame %d from %s (%d failures so far)", frame.frame,
                                  frame.source_id, self.tap_errors)

    def _on_frame(self, idx: int, frame: MarkerFrame) -> None:
        self._count_frame(idx, frame)
        r_i = self._route_of.get(idx)
        if r_i is None:
            return
        ch = self._channels[r_i]
        if ch.closed:  # stopping: the frame arrived after the channel was closed
            return
        if len(self.routes[r_i].sources) == 1:
            if not ch.put(frame):
                self.dropped_process += 1
            return
        for f in self._mergers[r_i].add(self.routes[r_i].sources.index(idx), frame):
            if not ch.put(f):
                self.dropped_process += 1

    async def _process(self, r_i: int) -> None:
        if self.processing == "inline":
            await self._process_inline(r_i)
        elif self.processing == "remote":
            await self._process_remote(r_i)
        else:
            await self._process_threaded(r_i, self._executors[r_i], auto=self.processing == "auto")

    async def _skip_stale(self, r_i: int, frame: MarkerFrame, ch: LatestChannel[MarkerFrame]) -> bool:
        """True when ``frame`` is stale and a newer one is there to take its place (the frame is
        then dropped, counted). A stale frame that is the newest there is gets processed: the loop
        runs a few times first, so frames waiting in the socket show up."""
        if self._judged_stale[r_i] is frame:
            self._judged_stale[r_i] = None  # found stale by _direct when it arrived
        elif not self._stale(r_i, frame):
            return False
        for _ in range(STALE_LOOK_AHEAD_LOOPS):
            if len(ch):
                break
            await asyncio.sleep(0)
        if not len(ch):
            return False
        self.dropped_process += 1
        self.dropped_stale += 1
        return True

    def _stale(self, r_i: int, frame: MarkerFrame) -> bool:
        """True when ``frame`` is stale: see ``STALE_AFTER_US``."""
        if frame.t_capture_us <= 0:
            return False
        now = now_us()
        lag = now - frame.t_capture_us
        floor = self._lag_floor[r_i]
        floor = lag if floor is None else min(floor + LAG_DRIFT_US_PER_FRAME, lag)
        self._lag_floor[r_i] = floor
        excess = lag - floor
        if excess <= (self._stale_resume_us if self._draining[r_i] else self.stale_after_us):
            self._stale_since[r_i] = None
            self._draining[r_i] = False
            return False
        self._draining[r_i] = True
        since = self._stale_since[r_i]
        if since is None:
            self._stale_since[r_i] = now
        elif now - since > STALE_RESET_US:
            log.info("route %d: capture times jumped by %.0f ms; following the new clock", r_i, (lag - floor) / 1000)
            self._lag_floor[r_i] = lag
            self._stale_since[r_i] = None
            self._draining[r_i] = False
            return False
        return True

    async def _process_inline(self, r_i: int) -> None:
        """Label + solve on the event loop: no thread hop, no GIL hand-over; the loop runs the
        sockets between two frames."""
        ch = self._channels[r_i]
        proc = self.routes[r_i].processor
        self._on_loop[r_i] = (lambda: True, lambda frame: self._run_inline(proc, frame))
        while True:
            try:
                self._idle[r_i] = True
                frame = await ch.get()
            except ChannelClosed:
                return
            finally:
                self._idle[r_i] = False
            if await self._skip_stale(r_i, frame, ch):
                continue
            self._run_inline(proc, frame)
            if len(ch):
                # a frame is already waiting: let the sockets and relays run before it
                await asyncio.sleep(0)

    def _run_inline(self, proc: Processor, frame: MarkerFrame) -> int | None:
        """Label + solve one frame on the event loop and publish it; its cost (µs), None if it failed."""
        t_start = now_us()
        try:
            pose = proc.process(frame)
        except Exception:
            self._process_failed(frame)
            return None
        t_done = now_us()
        self.frames_inline += 1
        self._processed(frame, pose, t_start, t_start, t_done, t_done)
        return t_done - t_start

    def _next_fresh(self, r_i: int, ch: LatestChannel[MarkerFrame]) -> MarkerFrame | None:
        """The frame waiting in the route's channel, skipping (and counting) stale ones while a newer
        one waits behind them; None when nothing waits."""
        nxt = ch.get_nowait()
        while nxt is not None and len(ch) and self._stale(r_i, nxt):
            self.dropped_process += 1
            self.dropped_stale += 1
            nxt = ch.get_nowait()
        return nxt

    async def _process_threaded(self, r_i: int, executor: ThreadPoolExecutor, *, auto: bool) -> None:
        """Label + solve in the route's worker thread. The next frame is handed to the worker
        *before* the current one is published, so label + solve of frame n+1 overlap the fan-out
        of frame n (as far as the GIL lets them).

        ``auto``: while frames cost less than ``inline_budget_us`` they run on the loop instead
        (no thread hop); one that costs more sends the following ones to the worker. The stream
        starts in the worker: the first frames boot the subjects.
        """
        ch = self._channels[r_i]
        proc = self.routes[r_i].processor
        lock = self._route_locks[r_i]
        loop = asyncio.get_running_loop()
        budget = self.inline_budget_us
        inline = False

        def submit(frame: MarkerFrame) -> _Future:
            fut = loop.run_in_executor(executor, _timed_process, proc, frame)
            self.in_worker += 1
            fut.add_done_callback(self._worker_done)
            return fut

        def on_loop() -> bool:
            return inline and not lock.locked()

        def run_on_loop(frame: MarkerFrame) -> int | None:
            """Run ``frame`` on the loop; one that costs more than the budget sends the next to the worker."""
            nonlocal inline
            cost = self._run_inline(proc, frame)
            if cost is not None and cost > budget:
                inline = False
            return cost

        async def ran_inline(frame: MarkerFrame) -> bool:
            if not on_loop():
                return False
            if run_on_loop(frame) is not None and len(ch):
                await asyncio.sleep(0)  # let the sockets run before the next frame
            return True

        def send_next(t_start: int, t_end: int) -> bool:
            nonlocal inline
            if auto:
                inline = t_end - t_start <= budget
            return not inline

        if auto:
            self._on_loop[r_i] = (on_loop, run_on_loop)

        await self._pipelined(r_i, submit, ran_inline, send_next)

    def _worker_done(self, _fut: _Future) -> None:
        self.in_worker -= 1

    async def _process_remote(self, r_i: int) -> None:
        """Label + solve in a child process; the loop writes each frame to its pipe and reads the
        answer when the pipe is readable. The next frame is sent before the current one is
        published, so the child works while the loop fans out."""
        proc: Any = self.routes[r_i].processor
        lock = self._route_locks[r_i]

        async def wait_for_swap(_frame: MarkerFrame) -> bool:
            if lock.locked():  # a model swap is being sent: frames wait for it
                async with lock:
                    pass
            return False

        await self._pipelined(r_i, proc.submit, wait_for_swap, lambda _s, _e: not lock.locked())

    async def _pipelined(
        self,
        r_i: int,
        submit: Callable[[MarkerFrame], _Future],
        handled: Callable[[MarkerFrame], Awaitable[bool]],
        send_next: Callable[[int, int], bool],
    ) -> None:
        """The loop of the worker and child-process modes: a fresh frame from the route's channel
        goes to ``submit`` (unless ``handled(frame)`` took it), its result is awaited, and, when
        ``send_next(t_start, t_end)`` says so, the next waiting frame is submitted before this
        one is published."""
        ch = self._channels[r_i]
        pending: tuple[MarkerFrame, int, _Future] | None = None
        try:
            while True:
                if pending is None:
                    try:
                        self._idle[r_i] = True
                        frame = await ch.get()
                    except ChannelClosed:
                        return
                    finally:
                        self._idle[r_i] = False
                    if await self._skip_stale(r_i, frame, ch):
                        continue
                    if await handled(frame):
                        continue
                    pending = (frame, now_us(), submit(frame))
                frame, t_submit, fut = pending
                pending = None
                try:
                    pose, t_start, t_end = await fut
                except Exception:
                    self._process_failed(frame)
                    continue
                t_back = now_us()
                if send_next(t_start, t_end):
                    nxt = self._next_fresh(r_i, ch)
                    if nxt is not None:
                        pending = (nxt, now_us(), submit(nxt))
                self._processed(frame, pose, t_submit, t_start, t_end, t_back)
        finally:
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
            afn = getattr(r.processor, "a" + method, None)
            if self.processing == "remote" and afn is not None:
                async with self._route_locks[i]:
                    await afn(*args)
            elif self._executors:
                async with self._route_locks[i]:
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

    def _processed(
        self, frame: MarkerFrame, pose: PoseFrame, t_submit: int, t_start: int, t_end: int, t_back: int
    ) -> None:
        """Stamp the stages up to the end of processing and publish.

        ``t_submit``: handed to processing; ``t_start`` / ``t_end``: ``process()`` ran (in the
        worker thread, or inline: then ``t_start == t_submit``); ``t_back``: the event loop has the
        result again.
        """
        self.frames_processed += 1
        lat = pose.latency_us
        lat["ingest"] = max(0, t_submit - frame.t_receive_us)
        if t_start != t_submit or t_back != t_end:
            lat["dispatch"] = max(0, t_start - t_submit)  # worker thread wake-up
            lat["return"] = max(0, t_back - t_end)  # event loop wake-up (and the GIL)
        if "label" not in lat and "solve" not in lat:
            lat["solve"] = t_end - t_start
        else:
            # process() time outside label and solve (prediction bookkeeping, pose packing)
            lat["pack"] = max(0, t_end - t_start - lat.get("label", 0) - lat.get("solve", 0))
        self.publish(pose, t_back)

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
        hists = self._stage_hists
        for stage, v in lat.items():
            h = hists.get(stage)
            if h is None:
                h = hists[stage] = self.metrics.histogram("vststream_stage_latency_us", stage=stage)
            h.observe(v)
        # the fan-out of this frame (encode + write to every client) cannot be in the frame itself
        self._fanout_hist.observe(now_us() - t_pub)

    def _collect(self) -> None:
        m = self.metrics
        m.set("vststream_frames_processed_total", self.frames_processed)
        m.set("vststream_frames_inline_total", self.frames_inline)
        m.set("vststream_frames_direct_total", self.frames_direct)
        m.set("vststream_frames_out_total", self.frames_out)
        m.set("vststream_dropped_total", self.dropped_process, stage="process")
        m.set("vststream_stale_dropped_total", self.dropped_stale)
        for slot in self.slots:
            m.set("vststream_frames_in_total", slot.frames, source=slot.url)
        for route in self.routes:
            stats_fn = getattr(route.processor, "subject_stats", None)
            if stats_fn is None:
                continue
            try:
                per_subject = stats_fn()
            except Exception:  # a processor's bookkeeping must not break /metrics
                log.exception("subject_stats of %s failed", type(route.processor).__name__)
                continue
            for name, row in per_subject.items():
                for key, v in row.items():
                    if key == "tracking":
                        m.set("vststream_subject_tracking", v, subject=name)
                    elif key == "quality":
                        m.set("vststream_subject_quality", v, subject=name)
                    else:
                        m.set("vststream_subject_events_total", v, subject=name, event=key)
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
