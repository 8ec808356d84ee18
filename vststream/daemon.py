"""The composition root of ``vststream serve``: build everything from a ``Config`` and run it.

Start order (mopidy's pattern): models → processors → publishers (listening) → sources → the
pipeline tasks, all in one ``asyncio.TaskGroup``. On SIGTERM/SIGINT: stop the sources, let the
in-flight frame drain, close the publishers in reverse order (WebSocket clients get 1001, the
recordings are flushed and closed), exit 0 within about a second; a second signal exits at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import gc
import importlib
import logging
import os
import signal
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vststream.config import Config, parse_host_port
from vststream.cpu_latency import CpuLatencyRequest
from vststream.errors import VstStreamError
from vststream.frames import PoseFrame
from vststream.kinematics.tree import Skeleton
from vststream.metrics import Registry
from vststream.pipeline.runner import Pipeline, Processor, Route, SourceSlot
from vststream.pipeline.worker import RemoteProcessor
from vststream.publishers.base import Publisher, SubjectTopology
from vststream.publishers.recorder import RecordPublisher, RecordSettings
from vststream.publishers.udp import UdpPublisher, UdpSettings
from vststream.publishers.websocket import WebSocketPublisher, WebSocketSettings
from vststream.sources.base import Source
from vststream.wire.pose_json import MarkerPlacement

log = logging.getLogger(__name__)

#: Exit status when a second signal forces an immediate exit.
FORCED_EXIT_STATUS = 1
#: Most time given to the in-flight frames on shutdown (s).
DRAIN_TIMEOUT_S = 0.3
#: Period of the event-loop lag probe (s).
LOOP_LAG_PERIOD_S = 0.01
#: ``pipeline.busy_poll`` stops spinning after this long without input (s).
BUSY_POLL_IDLE_S = 0.2
#: ... and checks this often (s) while a frame is in the worker thread.
BUSY_POLL_WORKER_PAUSE_S = 0.001
#: ``pipeline.busy_poll_above_hz``: the input rate is measured over windows this long (s). Spinning
#: starts after two windows in a row at the threshold or above (a slower source catching up on a
#: backlog, as the simulator does for up to 0.5 s, cannot fill two), and stops after one below 90 %
#: of it (no flapping at a rate near it).
BUSY_POLL_RATE_WINDOW_S = 0.5
BUSY_POLL_RATE_WINDOWS_TO_START = 2
BUSY_POLL_RATE_HYSTERESIS = 0.9
#: GIL switch interval with a processing thread (Python's default is 5 ms, longer than a frame).
GIL_SWITCH_INTERVAL_S = 0.0005
#: Young-generation threshold of the garbage collector once the daemon runs (Python's default is
#: 700 allocations). Everything built at start-up is frozen out of the collector first, so a
#: collection only walks what the last frames allocated; a higher threshold makes them rarer.
GC_GEN0_THRESHOLD = 10_000


@dataclass(frozen=True, slots=True, kw_only=True)
class Subject:
    name: str
    skeleton: Skeleton


def load_subjects(models: Sequence[str], templates: dict[str, Any] | None = None) -> list[Subject]:
    """Load and compile every model; ``"demo"`` is the bundled demo subject.

    ``templates``, when given, receives subject name -> template model (for calibration).
    """
    from vststream import kinematics, template
    from vststream.template.symmetry import model_pair_warnings

    out: list[Subject] = []
    seen: dict[str, int] = {}
    for m in models:
        model = template.load_spec(m)
        skel = kinematics.compile(model)
        for msg in model_pair_warnings(model):
            log.warning("model %s: %s", m, msg)
        # the same model twice (two people in one suit size) gets numbered names, as in the
        # simulator: Demo, Demo2
        base = skel.name or "Subject"
        seen[base] = seen.get(base, 0) + 1
        name = base if seen[base] == 1 else f"{base}{seen[base]}"
        if name != skel.name:
            skel = dataclasses.replace(skel, name=name)
        out.append(Subject(name=name, skeleton=skel))
        if templates is not None:
            templates[name] = model
    return out


def topology_of(skel: Skeleton) -> SubjectTopology:
    parents = [None if p < 0 else skel.segment_names[int(p)] for p in skel.parent]
    return SubjectTopology(
        name=skel.name,
        segments=tuple(zip(skel.segment_names, parents)),
        markers=tuple(skel.marker_names),
        sticks=tuple((skel.marker_names[int(a)], skel.marker_names[int(b)]) for a, b in skel.sticks),
        marker_positions=marker_positions_of(skel),
    )


def marker_positions_of(skel: Skeleton) -> dict[str, MarkerPlacement]:
    local = skel.marker_local.tolist()
    return {
        m: MarkerPlacement(segment=skel.segment_names[int(skel.marker_segment[i])], position=tuple(local[i]))
        for i, m in enumerate(skel.marker_names)
    }


def freeze_gc() -> tuple[int, int, int]:
    """The daemon's garbage-collector settings once it runs: everything built so far frozen out of
    the collector, the young-generation threshold ``GC_GEN0_THRESHOLD``. Returns the thresholds
    before, for ``unfreeze_gc``."""
    before = gc.get_threshold()
    if GC_GEN0_THRESHOLD > 0:
        gc.collect()
        gc.freeze()
        gc.set_threshold(GC_GEN0_THRESHOLD, before[1], before[2])
    return before


def unfreeze_gc(threshold: tuple[int, int, int]) -> None:
    """Undo ``freeze_gc``: the thresholds it returned, nothing frozen."""
    gc.set_threshold(*threshold)
    gc.unfreeze()


def default_processor_factory(subjects: Sequence[Subject]) -> Processor:
    """The labeler + solver (``vststream.labeling.processor.FrameProcessor``), warmed up."""
    t0 = time.perf_counter()
    # the first start compiles the numba kernels here (88-90 s on a slow 2-core VM), with nothing
    # else to show for it: say so, and how long it took
    log.info("preparing the labeler and solver (the first start compiles their kernels: a minute or two;"
             " later starts take seconds)")
    mod = importlib.import_module("vststream.labeling.processor")
    proc: Processor = mod.FrameProcessor([(s.name, s.skeleton) for s in subjects])
    _warm_up(proc, [s.skeleton for s in subjects])
    log.info("labeler and solver ready in %.1f s", time.perf_counter() - t0)
    for s in subjects:  # start the real stream from nothing
        proc.replace_subject(s.name, s.skeleton)  # type: ignore[attr-defined]
    proc.reset_stats()  # type: ignore[attr-defined]  # /metrics counts the stream's boots, not the warm-up's
    proc.follow_rate()  # type: ignore[attr-defined]  # the stream's rate, measured from its own frames
    return proc


def _warm_up(proc: Any, skeletons: Sequence[Skeleton]) -> None:
    """Run the processor over a few frames of the models' neutral poses, then over a short simulated
    walk, before the stream starts.

    The first frames load (or compile) the numba kernels and fill caches: hundreds of ms that would
    otherwise be published as the first real frame's solve time. The neutral frames load the boot's
    kernels; the walk (occlusion, ghosts) those that only tracking uses: losing and searching a
    segment, the second round, the chain search. Without it, the first tracked frame of the real
    stream loaded them, 30-70 ms on the event loop. The caller then resets every subject, so the
    stream starts from nothing.
    """
    from vststream.frames import MarkerFrame
    from vststream.kinematics import forward

    clouds = []
    for k, skel in enumerate(skeletons):
        pts = forward(skel, skel.zero_state()).markers[0]
        clouds.append(pts + np.array([1500.0 * k, 0.0, 0.0]))
    points = np.concatenate(clouds) if clouds else np.zeros((0, 3))
    t0 = time.perf_counter()
    for i in range(WARM_UP_FRAMES):
        proc.process(MarkerFrame.create(points, frame=i, t_capture_us=i * 4167, t_receive_us=0))
    t1 = time.perf_counter()
    n_walk = 0
    if skeletons:
        try:
            from vststream.sim import Simulator, preset

            sim = Simulator([(f"warm{k}", s) for k, s in enumerate(skeletons)],
                            preset("target", frames=WARM_UP_WALK_FRAMES, seed=1))
            for i in range(WARM_UP_WALK_FRAMES):
                f = sim.frame(i).to_marker_frame()
                proc.process(dataclasses.replace(f, frame=WARM_UP_FRAMES + i))
                n_walk += 1
        except Exception as exc:  # a model the simulator cannot move: the neutral frames did what they could
            log.debug("warm-up walk stopped after %d frames: %s", n_walk, exc)
    log.debug("processor warmed up: %d neutral frames in %.0f ms, %d walking frames in %.0f ms", WARM_UP_FRAMES,
              (t1 - t0) * 1e3, n_walk, (time.perf_counter() - t1) * 1e3)


#: Frames of the models' neutral poses a throwaway processor sees before the real one starts.
WARM_UP_FRAMES = 5
#: Then frames of a simulated walk (240 Hz): enough to boot and then lose and find segments.
WARM_UP_WALK_FRAMES = 120


def default_source_factory(url: str) -> Callable[[], Source]:
    """A factory building (not opening) the source of ``url`` through the source registry."""
    mod = importlib.import_module("vststream.sources.registry")

    def make() -> Source:
        src: Source = mod.open_source(url)
        return src

    return make


#: Most frames collected per subject for a live calibration.
MAX_CALIBRATION_COLLECT = 20_000


class _CalibrationTap(Publisher):
    """Collects each subject's labeled markers (model order, NaN = unseen) while ``collecting``."""

    def __init__(self, names: Sequence[str]) -> None:
        super().__init__()
        self.frames: dict[str, list[Any]] = {n: [] for n in names}
        self.collecting = True

    async def open(self) -> None:
        pass

    async def close(self) -> None:
        pass

    def publish(self, frame: PoseFrame) -> None:
        if not self.collecting:
            return
        for s in frame.subjects:
            got = self.frames.get(s.name)
            if got is not None and len(got) < MAX_CALIBRATION_COLLECT and s.quality > 0:
                got.append(s.markers.copy())


class Daemon:
    def __init__(
        self,
        cfg: Config,
        *,
        processor_factory: Callable[[Sequence[Subject]], Processor] = default_processor_factory,
        source_factory: Callable[[str], Callable[[], Source]] = default_source_factory,
        announce: Callable[[str], None] | None = None,
    ) -> None:
        self.cfg = cfg
        self.processor_factory = processor_factory
        self.source_factory = source_factory
        self.announce = announce or self._print_announcement
        self.metrics = Registry()
        self.stop_event = asyncio.Event()
        self.signals = 0
        self.pipeline: Pipeline | None = None
        self.websocket: WebSocketPublisher | None = None
        self.recorder: RecordPublisher | None = None
        self.publishers: list[Publisher] = []
        self._started = time.monotonic()
        self._remotes: list[RemoteProcessor] = []
        self._templates: dict[str, Any] = {}
        self._skeletons: dict[str, Skeleton] = {}
        self._calibration_tap: _CalibrationTap | None = None
        self._gc_restore: tuple[Callable[[str, dict[str, int]], None], tuple[int, int, int]] | None = None
        self._cpu_latency: CpuLatencyRequest | None = None

    # -- health ----------------------------------------------------------------------------

    def health(self) -> tuple[bool, str]:
        stale = float(self.cfg.get("health", "stale_after_s"))
        p = self.pipeline
        if p is None:
            return False, "starting"
        last = p.last_frame_monotonic
        now = time.monotonic()
        if last is None:
            return False, f"no frame received yet ({now - self._started:.1f} s since start)"
        age = now - last
        if age > stale:
            return False, f"source silent for {age:.1f} s (threshold {stale:g} s)"
        return True, f"ok: {p.frames_out} frames published, last input {age * 1000:.0f} ms ago"

    # -- signals ---------------------------------------------------------------------------

    def _on_signal(self, signame: str) -> None:
        self.signals += 1
        if self.signals == 1:
            log.info("%s received: shutting down (send it again to exit at once)", signame)
            self.stop_event.set()
        else:
            log.warning("second %s: exiting now", signame)
            with contextlib.suppress(Exception):
                if self.recorder is not None:
                    self.recorder.flush()
            os._exit(FORCED_EXIT_STATUS)

    def request_stop(self) -> None:
        self.stop_event.set()

    # -- building --------------------------------------------------------------------------

    def _build_publishers(self, subjects: Sequence[Subject]) -> None:
        cfg = self.cfg
        ws = cfg.values["websocket"]
        if ws["enabled"]:
            host, port = parse_host_port(ws["listen"])
            self.websocket = WebSocketPublisher(
                WebSocketSettings(
                    host=host, port=port, token=ws["token"] or None,
                    allowed_origins=tuple(ws["allowed_origins"]),
                    tls_cert=ws["tls_cert"] or None, tls_key=ws["tls_key"] or None,
                    compression=ws["compression"], max_message_bytes=ws["max_message_bytes"],
                    ping_interval_s=ws["ping_interval_s"] or None, ping_timeout_s=ws["ping_timeout_s"] or None,
                    stall_timeout_s=float(ws["stall_timeout_s"]), max_clients=ws["max_clients"],
                ),
                metrics=self.metrics,
                health=self.health,
                marker_positions={s.name: marker_positions_of(s.skeleton) for s in subjects},
            )
            self.publishers.append(self.websocket)
        udp = cfg.values["udp"]
        if udp["targets"]:
            targets = tuple(parse_host_port(t) for t in udp["targets"])
            self.publishers.append(
                UdpPublisher(
                    UdpSettings(targets=targets, multicast=udp["multicast"], multicast_ttl=udp["multicast_ttl"]),
                    metrics=self.metrics,
                )
            )
        rec = cfg.values["record"]
        if rec["directory"]:
            self.recorder = RecordPublisher(
                RecordSettings(
                    directory=rec["directory"], raw=rec["raw"], solved=rec["solved"],
                    rotate_bytes=int(float(rec["rotate_mb"]) * 1024 * 1024),
                    flush_interval_s=float(rec["flush_interval_s"]),
                ),
                metrics=self.metrics,
            )
            self.publishers.append(self.recorder)

    def _processor(self, subjects: Sequence[Subject]) -> Processor:
        if self.cfg.get("pipeline", "processing") == "process":
            remote = RemoteProcessor(self.processor_factory, list(subjects))
            self._remotes.append(remote)
            return remote
        return self.processor_factory(subjects)

    def source_urls(self, subjects: Sequence[Subject]) -> list[str]:
        """The configured source URLs; a ``sim://`` one that names no model simulates the served
        models (all of them; with ``merge = "per-subject"``, source i the model of subject i)."""
        from vststream.sources.sim import simulate_served

        urls: list[str] = list(self.cfg.get("", "sources"))
        models: list[str] = list(self.cfg.get("", "models"))
        if self.cfg.get("pipeline", "merge") == "per-subject" and len(models) == len(urls) == len(subjects):
            return [simulate_served(u, [m]) for u, m in zip(urls, models, strict=True)]
        return [simulate_served(u, models) for u in urls]

    def _build_pipeline(self, subjects: Sequence[Subject]) -> Pipeline:
        urls = self.source_urls(subjects)
        slots = [SourceSlot(url=u, factory=self.source_factory(u)) for u in urls]
        if self.cfg.get("pipeline", "merge") == "per-subject":
            routes = [Route(sources=(i,), processor=self._processor([s])) for i, s in enumerate(subjects)]
        else:
            routes = [Route(sources=tuple(range(len(slots))), processor=self._processor(subjects))]
        taps = [self.recorder.record_raw] if self.recorder is not None and self.recorder.settings.raw else []
        return Pipeline(
            sources=slots, routes=routes, publishers=self.publishers, metrics=self.metrics, raw_taps=taps,
            merge_window_us=int(self.cfg.get("pipeline", "merge_window_us")),
            restart_sources=bool(self.cfg.get("pipeline", "restart_sources")),
            processing=_pipeline_mode(str(self.cfg.get("pipeline", "processing"))),
            queue_frames=int(self.cfg.get("pipeline", "queue_frames")),
            stale_after_us=round(1000 * float(self.cfg.get("pipeline", "stale_after_ms"))),
        )

    # -- running ---------------------------------------------------------------------------

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, self._on_signal, sig.name)
        try:
            return await self._run()
        finally:
            for sig in (signal.SIGTERM, signal.SIGINT):
                with contextlib.suppress(NotImplementedError, RuntimeError):
                    loop.remove_signal_handler(sig)

    async def _run(self) -> int:
        subjects = load_subjects(self.cfg.get("", "models"), self._templates)
        self._skeletons = {s.name: s.skeleton for s in subjects}
        if self.cfg.get("pipeline", "processing") != "inline":
            # the solver thread holds the GIL in its Python parts: hand it back to the loop often
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        self._build_publishers(subjects)
        if float(self.cfg.get("calibration", "seconds")) > 0:
            self._calibration_tap = _CalibrationTap([s.name for s in subjects])
            self.publishers.append(self._calibration_tap)
        pipeline = self._build_pipeline(subjects)
        self.pipeline = pipeline
        topo = pipeline.topology() or [topology_of(s.skeleton) for s in subjects]
        opened: list[Publisher] = []
        try:
            for p in self.publishers:
                await p.open()
                opened.append(p)
                p.set_topology(topo)
            await pipeline.open_sources()
            self._tune_gc()
            self._request_cpu_latency()
            self._announce(subjects)
            async with asyncio.TaskGroup() as tg:
                tasks = pipeline.start(tg)
                lag = tg.create_task(self._loop_lag_probe(), name="loop-lag")
                spin = None
                always = bool(self.cfg.get("pipeline", "busy_poll"))
                above_hz = float(self.cfg.get("pipeline", "busy_poll_above_hz"))
                if always or above_hz > 0:
                    spin = tg.create_task(self._busy_poll(pipeline, always=always, above_hz=above_hz),
                                          name="busy-poll")
                calib = None
                if self._calibration_tap is not None:
                    calib = tg.create_task(self._calibrate(subjects), name="calibration")
                await self.stop_event.wait()
                lag.cancel()
                if spin is not None:
                    spin.cancel()
                if calib is not None:
                    calib.cancel()
                log.info("stopping sources")
                pipeline.stop_sources()
                _, pending = await asyncio.wait(tasks, timeout=DRAIN_TIMEOUT_S)
                for t in pending:
                    t.cancel()
        finally:
            self._untune_gc()
            if self._cpu_latency is not None:
                self._cpu_latency.close()
                self._cpu_latency = None
            if self.pipeline is not None:
                await pipeline.close_sources()
                pipeline.shutdown_executors()
            for remote in self._remotes:
                remote.detach_loop()
                await asyncio.to_thread(remote.close)
            for p in reversed(opened):
                try:
                    await p.aclose()
                except Exception:
                    log.exception("closing publisher %s", type(p).__name__)
        log.info("stopped: %d frames published", pipeline.frames_out)
        return 0

    async def _calibrate(self, subjects: Sequence[Subject]) -> None:
        """Collect ``calibration.seconds`` of live input, calibrate each subject, save it, switch to it."""
        tap = self._calibration_tap
        pipeline = self.pipeline
        assert tap is not None and pipeline is not None
        seconds = float(self.cfg.get("calibration", "seconds"))
        out_dir = Path(self.cfg.get("calibration", "output_dir"))
        log.info("calibration: the subject(s) should stand still; collecting %.1f s of frames", seconds)
        await asyncio.sleep(seconds)
        tap.collecting = False
        from vststream.calibration.calibrate import calibrate_from_frames
        from vststream.errors import CalibrationError

        for s in subjects:
            frames = tap.frames.get(s.name, [])
            if not frames:
                log.error("calibration of %s: no frame with the subject found in %.1f s; keeping the model", s.name, seconds)
                continue
            skel = self._skeletons[s.name]
            try:
                result = await asyncio.to_thread(
                    calibrate_from_frames, self._templates[s.name], frames,
                    marker_names=skel.marker_names, subject=s.name,
                )
            except (CalibrationError, VstStreamError) as exc:
                log.error("calibration of %s failed: %s; keeping the model", s.name, exc)
                continue
            path = out_dir / f"{s.name}.vsk"
            try:
                await asyncio.to_thread(path.write_bytes, result.vsk_bytes)
            except OSError as exc:
                log.error("calibration of %s: cannot write %s: %s", s.name, path, exc)
            new_skel = result.skeleton
            called = await pipeline.call_processors("replace_subject", s.name, new_skel)
            if not called:
                log.error("calibration of %s: the processor cannot switch models live", s.name)
                continue
            self._skeletons[s.name] = new_skel
            if self.websocket is not None:
                self.websocket.marker_positions[s.name] = marker_positions_of(new_skel)
            topo = [topology_of(sk) for sk in self._skeletons.values()]
            for p in self.publishers:
                p.set_topology(topo)
            log.info("calibration of %s: %d frames, saved %s, now live\n%s",
                     s.name, len(frames), path, result.report.format())
            self.announce(f"vststream: calibrated {s.name} -> {path}")

    def _tune_gc(self) -> None:
        """Freeze what start-up built (models, compiled kernels, the processor's caches) out of the
        garbage collector, raise the young-generation threshold, and time every collection
        (``vststream_gc_pause_us``): a collection is a pause of the loop and of label + solve."""
        self.metrics.declare(
            "vststream_gc_pause_us", "histogram", "Garbage-collector pauses of the daemon, µs, per generation."
        )
        hists = [self.metrics.histogram("vststream_gc_pause_us", generation=str(g)) for g in range(3)]
        started = [0]

        def on_gc(phase: str, info: dict[str, int]) -> None:
            if phase == "start":
                started[0] = time.perf_counter_ns()
            else:
                hists[min(2, int(info.get("generation", 2)))].observe((time.perf_counter_ns() - started[0]) / 1000.0)

        gc.callbacks.append(on_gc)
        self._gc_restore = (on_gc, freeze_gc())

    def _untune_gc(self) -> None:
        if self._gc_restore is None:
            return
        cb, threshold = self._gc_restore
        self._gc_restore = None
        with contextlib.suppress(ValueError):
            gc.callbacks.remove(cb)
        unfreeze_gc(threshold)

    def _request_cpu_latency(self) -> None:
        """``pipeline.cpu_latency_us`` ≥ 0: hold a CPU latency request while the daemon runs
        (``vststream.cpu_latency``). One that cannot be placed is a warning: the daemon runs
        without it."""
        us = int(self.cfg.get("pipeline", "cpu_latency_us"))
        if us < 0:
            return
        req = CpuLatencyRequest(us)
        try:
            req.open()
        except OSError as e:
            log.warning("pipeline.cpu_latency_us = %d: %s; running without it (docs/latency.md)", us, e.strerror or e)
            return
        self._cpu_latency = req
        log.info("holding a CPU latency request of %d µs (%s) while running%s", us, req.device,
                 ": idle CPUs poll instead of halting" if us == 0 else "")

    async def _loop_lag_probe(self) -> None:
        """How late the event loop wakes a 10 ms timer: the cost of everything else sharing the loop."""
        self.metrics.declare(
            "vststream_loop_lag_us", "histogram", "How late the event loop ran a 10 ms timer (µs): loop starvation."
        )
        hist = self.metrics.histogram("vststream_loop_lag_us")
        while True:
            t0 = time.perf_counter()
            await asyncio.sleep(LOOP_LAG_PERIOD_S)
            hist.observe(max(0.0, (time.perf_counter() - t0 - LOOP_LAG_PERIOD_S) * 1e6))

    def _print_announcement(self, line: str) -> None:
        """Where to connect (and other start-up news): a plain line on stdout, for people and
        scripts; with ``--log-format json`` also a log record, so a log collector has it too."""
        print(line, flush=True)
        if self.cfg.get("", "log_format") == "json":
            log.info("%s", line.removeprefix("vststream: "))

    async def _busy_poll(self, pipeline: Pipeline, *, always: bool = True, above_hz: float = 0.0) -> None:
        """Keep the event loop running (a zero-timeout poll per turn) while frames arrive, so the
        CPU never drops into an idle state between frames. Measured on a 2-core VM: label + solve
        of a frame after a 4 ms idle gap took 1.6-1.8x as long as back to back (docs/latency.md).

        ``always`` (``pipeline.busy_poll``): whatever the rate. Otherwise only while the input
        rate is at least ``above_hz`` (``pipeline.busy_poll_above_hz``; measured over
        ``BUSY_POLL_RATE_WINDOW_S`` windows, see there): at 1 kHz the daemon is most of a core
        busy anyway, and the idle gaps cost the most there. After ``BUSY_POLL_IDLE_S`` without
        input it sleeps between checks: a daemon with a silent (or slow) source costs nothing.
        While a frame is in the worker thread it pauses too."""
        if always:
            log.info("busy polling between frames while input flows (one core stays busy)")
        seen = -1
        last = time.monotonic()
        win_start, win_frames = last, 0
        fast = always
        high_windows = 0  # windows in a row at the threshold or above
        while True:
            n = sum(slot.frames for slot in pipeline.slots)
            now = time.monotonic()
            if n != seen:
                seen = n
                last = now
            if not always and now - win_start >= BUSY_POLL_RATE_WINDOW_S:
                rate = (n - win_frames) / (now - win_start)
                was = fast
                high_windows = high_windows + 1 if rate >= above_hz else 0
                if was:
                    fast = rate >= above_hz * BUSY_POLL_RATE_HYSTERESIS
                else:
                    fast = high_windows >= BUSY_POLL_RATE_WINDOWS_TO_START
                if fast != was:
                    log.info("input at %.0f Hz: %s", rate,
                             "busy polling between frames (one core stays busy)" if fast
                             else f"event loop idles between frames again (below {above_hz:g} Hz)")
                win_start, win_frames = now, n
            if not fast or now - last >= BUSY_POLL_IDLE_S:
                await asyncio.sleep(BUSY_POLL_IDLE_S / 4)
            elif pipeline.in_worker:
                # a slow frame (a boot) runs in the worker thread: spinning would take the GIL from
                # it (measured 1.5x slower); the loop wakes for its result anyway
                await asyncio.sleep(BUSY_POLL_WORKER_PAUSE_S)
            else:
                await asyncio.sleep(0.0)

    def _announce(self, subjects: Sequence[Subject]) -> None:
        names = ", ".join(s.name for s in subjects)
        srcs = ", ".join(self.source_urls(subjects))
        self.announce(f"vststream: subjects {names}; sources {srcs}")
        if self.websocket is not None:
            url = self.websocket.url
            http_url = url.replace("wss://", "https://").replace("ws://", "http://")
            self.announce(f"vststream: viewer   {http_url}/")
            self.announce(f"vststream: websocket {url}")
            self.announce(f"vststream: health   {http_url}/healthz   metrics {http_url}/metrics")
        for p in self.publishers:
            if isinstance(p, UdpPublisher):
                self.announce("vststream: udp out  " + ", ".join(f"{h}:{pt}" for h, pt in p.settings.targets))
            if isinstance(p, RecordPublisher):
                self.announce(f"vststream: recording into {p.settings.directory}")


def _pipeline_mode(processing: str) -> str:
    """The config's ``pipeline.processing`` → the pipeline's mode."""
    if processing == "inline":
        return "inline"
    if processing == "process":
        return "remote"  # the loop reads the child's pipe itself
    # "thread": label + solve on the loop while frames are cheap (no thread hop, no GIL hand-over),
    # in the worker thread while they are slow (booting a subject), so the loop stays responsive
    return "auto"


def _first_leaf(exc: BaseException) -> BaseException:
    while isinstance(exc, BaseExceptionGroup) and exc.exceptions:
        exc = exc.exceptions[0]
    return exc


def run_daemon(cfg: Config, **kwargs: Any) -> int:
    """Run until stopped; user errors propagate as ``VstStreamError`` (unwrapped from task groups)."""
    try:
        return asyncio.run(Daemon(cfg, **kwargs).run())
    except BaseExceptionGroup as group:
        leaf = _first_leaf(group)
        if isinstance(leaf, VstStreamError):
            raise leaf from None
        if isinstance(leaf, OSError):
            print(f"vststream serve: error: {leaf}", file=sys.stderr)
            return 1
        raise
