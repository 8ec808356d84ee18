"""Label + solve speed of ``FrameProcessor`` on one core: frames/s, p50/p99 per stage.

    python benchmarks/bench_pipeline.py                 # demo model, 1 / 2 / 4 subjects (~40/80/160 markers)
    python benchmarks/bench_pipeline.py --frames 5000
    python benchmarks/bench_pipeline.py --subjects 1 --gap-ms 3.5 --gap sleep   # paced: idle 3.5 ms before each frame
    python benchmarks/bench_pipeline.py --subjects 1 --gap-ms 3.5 --gap spin    # the same gap, busy-waited
    python benchmarks/bench_pipeline.py --subjects 1 --gap-ms 3.5 --gap sleep-spin --spin-ms 0.5   # its last 0.5 ms spun
    python benchmarks/bench_pipeline.py --subjects 1 --gap-ms 3.5 --gap sleep --cpu-latency-us 0   # idle CPUs poll
    python benchmarks/bench_pipeline.py --subjects 1 --rate 1000 --labeler-rate 240   # 1 000 Hz, labeler told 240

Frames come from the simulator's target scenario (1 mm noise, 10 % bursty occlusion, 5 ghosts per
frame, walking at 240 Hz; ``two`` for several subjects), generated before timing. The first
``--warmup`` frames (boot, numba compile) are not timed. Per frame the processor's own stage times
(``latency_us['label']``, ``latency_us['solve']``, ``time.perf_counter_ns``) and the wall and
thread-CPU time of ``process()`` (everything: prediction, both rounds, fits, PoseFrame packing) are
recorded; the figures are medians over ``--repeats`` runs of the whole sequence. On a shared
machine the wall figures carry other processes' load; the CPU figures are what one core gives.

``--gap-ms`` paces the frames as a live stream does: before each timed frame the thread sleeps
(``--gap sleep``, the CPU may go idle, as a daemon waiting for its next datagram) or busy-waits
(``--gap spin``, as with ``pipeline.busy_poll``) that long. Comparing the two shows what idling
between frames costs on this machine (docs/latency.md). ``--gap sleep-spin`` sleeps and then
busy-waits the last ``--spin-ms`` of the gap, as a loop that woke just before each frame would.
``--cpu-latency-us`` holds a CPU latency request while timing, as ``pipeline.cpu_latency_us`` does
in the daemon (0: the kernel's idle loop polls instead of halting; needs write access to
/dev/cpu_dma_latency).

``--rate`` simulates another capture rate; ``--labeler-rate`` gives the labeler a rate of its own
(default: the simulation's; ``follow``: measured from the frames, as the daemon does).

``--gc daemon`` (the default) times the frames under the garbage-collector settings ``vststream
serve`` runs with (``vststream.daemon.freeze_gc``: what start-up built frozen out of the collector,
a young-generation threshold of 10 000), set after the warm-up; ``--gc default`` under Python's
own (700 allocations, nothing frozen).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vststream.cpu_latency import CpuLatencyRequest, latency_in_force
from vststream.daemon import freeze_gc, unfreeze_gc
from vststream.kinematics import compile as compile_model
from vststream.labeling.processor import FrameProcessor
from vststream.sim import Simulator, preset
from vststream.template import load_demo


def _frames(n_subjects: int, frames: int, seed: int, rate_hz: float) -> list:
    skel = compile_model(load_demo())
    if n_subjects == 1:
        cfg = preset("target", frames=frames, seed=seed, rate_hz=rate_hz)
    else:
        cfg = preset("stress-two", frames=frames, seed=seed, subjects=n_subjects, subject_spacing_mm=1200.0,
                     rate_hz=rate_hz)
    sim = Simulator(skel, cfg)
    first = sim.frame(0)
    return [skel, list(first.subject_names), [sim.frame(i).to_marker_frame() for i in range(frames)]]


def _pause(gap_s: float, mode: str, spin_s: float = 0.0) -> None:
    if gap_s <= 0:
        return
    if mode == "sleep":
        time.sleep(gap_s)
        return
    end = time.perf_counter() + gap_s
    if mode == "sleep-spin" and gap_s > spin_s:
        time.sleep(gap_s - spin_s)
    while time.perf_counter() < end:
        pass


def bench(n_subjects: int, frames: int, warmup: int, repeats: int, seed: int, gap_s: float = 0.0,
          gap_mode: str = "sleep", rate_hz: float = 240.0, labeler_rate: str | None = None,
          spin_s: float = 0.0, gc_mode: str = "daemon") -> dict[str, float]:
    skel, names, mfs = _frames(n_subjects, frames + warmup, seed, rate_hz)
    lab_rate = None if labeler_rate == "follow" else float(labeler_rate) if labeler_rate else rate_hz
    runs = []
    for _ in range(repeats):
        proc = FrameProcessor([(n, skel) for n in names], rate_hz=lab_rate)
        for f in mfs[:warmup]:
            proc.process(f)
        gc_before = freeze_gc() if gc_mode == "daemon" else None
        wall = np.empty(frames)
        cpu = np.empty(frames)
        lab = np.empty(frames)
        sol = np.empty(frames)
        for i, f in enumerate(mfs[warmup:]):
            _pause(gap_s, gap_mode, spin_s)
            c0 = time.thread_time_ns()
            t0 = time.perf_counter_ns()
            pf = proc.process(f)
            wall[i] = (time.perf_counter_ns() - t0) / 1000.0
            cpu[i] = (time.thread_time_ns() - c0) / 1000.0
            lab[i] = pf.latency_us["label"]
            sol[i] = pf.latency_us["solve"]
        if gc_before is not None:
            unfreeze_gc(gc_before)
        tracking = proc.stats["subjects_tracking"]
        runs.append({
            "fps": frames / (wall.sum() / 1e6),
            "cpu_fps": frames / (cpu.sum() / 1e6),
            "cpu_p50": float(np.percentile(cpu, 50)), "cpu_p99": float(np.percentile(cpu, 99)),
            "wall_p50": float(np.percentile(wall, 50)), "wall_p99": float(np.percentile(wall, 99)),
            "label_p50": float(np.percentile(lab, 50)), "label_p99": float(np.percentile(lab, 99)),
            "solve_p50": float(np.percentile(sol, 50)), "solve_p99": float(np.percentile(sol, 99)),
            "tracking": float(tracking),
        })
    out = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
    out["markers"] = float(skel.n_markers * len(names))
    out["subjects"] = float(len(names))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--warmup", type=int, default=240)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--subjects", default="1,2,4")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--gap-ms", type=float, default=0.0, help="pause before each timed frame (ms)")
    ap.add_argument("--gap", choices=["sleep", "spin", "sleep-spin"], default="sleep",
                    help="how the pause is spent (sleep-spin: sleep, then busy-wait its last --spin-ms)")
    ap.add_argument("--spin-ms", type=float, default=0.5, help="with --gap sleep-spin: the busy-waited end of the pause")
    ap.add_argument("--rate", type=float, default=240.0, help="capture rate of the simulation (Hz)")
    ap.add_argument("--labeler-rate", default=None,
                    help="the labeler's rate: Hz, or 'follow' (measured from the frames, as the daemon does)")
    ap.add_argument("--gc", choices=["daemon", "default"], default="daemon",
                    help="garbage-collector settings while timing: the daemon's (freeze_gc) or Python's own")
    ap.add_argument("--cpu-latency-us", type=int, default=None, metavar="US",
                    help="hold a CPU latency request while timing (pipeline.cpu_latency_us; 0: idle CPUs poll)")
    args = ap.parse_args()
    request = None
    if args.cpu_latency_us is not None:
        request = CpuLatencyRequest(args.cpu_latency_us)
        try:
            request.open()
        except OSError as e:
            print(f"--cpu-latency-us: {e.strerror}", file=sys.stderr)
            return 2
    print(f"cpu count {os.cpu_count()}, load average {os.getloadavg()[0]:.2f}, frames {args.frames} x {args.repeats} repeats"
          + (f", {args.gap_ms} ms {args.gap} before each frame" if args.gap_ms > 0 else ", back to back")
          + (f" (the last {args.spin_ms} ms spun)" if args.gap == "sleep-spin" else "")
          + f", {args.rate:g} Hz, labeler at {args.labeler_rate or args.rate}, gc {args.gc}"
          + (f", CPU latency in force {latency_in_force()} us" if request is not None else ""))
    print("wall = elapsed time (includes other processes on a shared machine); cpu = this thread's CPU time")
    print("subjects markers | frames/s wall | frames/s cpu | process() wall p50/p99 us | cpu p50/p99 us"
          " | label p50/p99 us | solve p50/p99 us | tracking")
    for ns in (int(x) for x in args.subjects.split(",")):
        r = bench(ns, args.frames, args.warmup, args.repeats, args.seed, args.gap_ms / 1000.0, args.gap, args.rate,
                  args.labeler_rate, args.spin_ms / 1000.0, args.gc)
        print(f"{int(r['subjects']):8d} {int(r['markers']):7d} | {r['fps']:13.0f} | {r['cpu_fps']:12.0f}"
              f" | {r['wall_p50']:7.0f} / {r['wall_p99']:6.0f} | {r['cpu_p50']:6.0f} / {r['cpu_p99']:6.0f}"
              f" | {r['label_p50']:6.0f} / {r['label_p99']:6.0f} | {r['solve_p50']:6.0f} / {r['solve_p99']:6.0f}"
              f" | {int(r['tracking'])}/{int(r['subjects'])}")
    if request is not None:
        request.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
