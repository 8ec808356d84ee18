"""What a simulated frame costs: can the emitter run at 1 000 Hz?

    python benchmarks/bench_sim.py [--frames 2000] [--repeats 3]

Prints, for the demo model (the hand-built test body if the demo is missing), the median over
repeats of: set-up time per scenario; per-frame cost of sequential generation (amortised over
blocks of ``BLOCK_FRAMES``) for several fault settings and subject counts; the cost of a
random-access frame (a cache miss: its whole block is computed); ``to_marker_frame`` and
``truth_record``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from vststream.kinematics.tree import Skeleton
from vststream.sim import BLOCK_FRAMES, SCENARIOS, SimConfig, Simulator, preset, truth_record


def model() -> tuple[str, Skeleton]:
    try:
        from vststream.sim import load_model

        return load_model(None)[0]
    except Exception:
        from tests.skeletons import full_body

        return ("Body", full_body())


def per_frame_us(sim: Simulator, n: int) -> float:
    t = time.perf_counter()
    for i in range(n):
        sim.frame(i)
    return (time.perf_counter() - t) / n * 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    name, skel = model()
    print(f"model {name}: {skel.n_segments} segments, {skel.n_dof} DOF, {skel.n_markers} markers; block {BLOCK_FRAMES} frames")
    print(f"median of {args.repeats} runs, {args.frames} frames each\n")

    print("set-up (ms)")
    for sc in SCENARIOS:
        runs = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            Simulator(skel, SimConfig(scenario=sc))
            runs.append((time.perf_counter() - t) * 1e3)
        print(f"  {sc:10s} {statistics.median(runs):8.1f}")

    cases = {
        "walk, noise only": SimConfig(scenario="walk"),
        "target (10% bursty, 3+2 ghosts)": preset("target", frames=None),
        "realistic (+3 mm soft tissue)": preset("realistic"),
        "kicks, stress": preset("stress-kicks", frames=None),
        "two subjects": preset("stress-two", frames=None),
        "10 subjects (~400 markers)": SimConfig(scenario="neutral", subjects=10, subject_spacing_mm=500.0, occlusion=0.1, ghosts=5),
    }
    print("\nsequential generation, µs per frame (frames/s)")
    for label, cfg in cases.items():
        runs = [per_frame_us(Simulator(skel, cfg), args.frames) for _ in range(args.repeats)]
        m = statistics.median(runs)
        print(f"  {label:34s} {m:8.1f}  ({1e6 / m:8.0f}/s)")

    print("\nrandom access (cache miss: one block per frame), µs per frame")
    sim = Simulator(skel, preset("target", frames=None))
    runs = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        for k in range(20):
            sim.frame((k * 7 + 3) * BLOCK_FRAMES * 3 + 5)
        runs.append((time.perf_counter() - t) / 20 * 1e6)
    print(f"  {'target':34s} {statistics.median(runs):8.1f}")

    print("\nper frame extras, µs")
    frames = [sim.frame(i) for i in range(BLOCK_FRAMES)]
    for label, fn in (("to_marker_frame", lambda f: f.to_marker_frame()), ("truth_record", truth_record)):
        runs = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            for f in frames:
                fn(f)
            runs.append((time.perf_counter() - t) / len(frames) * 1e6)
        print(f"  {label:34s} {statistics.median(runs):8.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
