"""Tracking through bursts of dropped frames at a high rate (issue 4, "zero unrecovered losses").

    python benchmarks/bench_gaps.py [--rate 1000] [--seeds 0:4]

The demo model walking (1 mm noise, no occlusion, no ghosts). From 0.5 s to 5 s of the stream,
each frame starts a burst of 20-250 dropped frames with probability 0.01 (at 1 kHz: gaps of
20-250 ms, as a daemon that fell behind drops them). Per seed: the markers labeled right over
6-8 s, the re-initialisations and the warm boots after gaps (``gap_boots``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vststream.kinematics import compile as compile_model  # noqa: E402
from vststream.labeling.processor import FrameProcessor  # noqa: E402
from vststream.labeling.score import wanted_points  # noqa: E402
from vststream.sim import SimConfig, Simulator  # noqa: E402
from vststream.template import load_demo  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rate", type=float, default=1000.0, help="capture rate (Hz)")
    ap.add_argument("--seeds", default="0:4", help="A:B, half open")
    args = ap.parse_args()
    skel = compile_model(load_demo())
    pairs = [("Demo", skel)]
    a, b = (int(x) for x in args.seeds.split(":"))
    r = args.rate
    full = 0
    print(f"demo at {r:.0f} Hz: bursts of 20-250 dropped frames in 0.5-5 s, scored over 6-8 s")
    for seed in range(a, b):
        sim = Simulator(pairs, SimConfig(scenario="walk", rate_hz=r, seed=seed))
        rng = np.random.default_rng(seed)
        proc = FrameProcessor(pairs, rate_hz=r)
        i = right = n = 0
        while i < int(8 * r):
            if 0.5 * r < i < 5 * r and rng.random() < 0.01:
                i += int(rng.integers(20, 250))
            f = sim.frame(i)
            proc.process(f.to_marker_frame())
            if i >= int(6 * r):
                want = wanted_points(f.point_subject, f.point_marker, 0, skel.n_markers)
                lab = proc.last_labels[0]
                right += int(((lab == want) & (lab >= 0)).sum())
                n += skel.n_markers
            i += 1
        st = proc.stats
        full += right == n
        print(f"seed {seed}: right {100.0 * right / n:.2f} %  reinits {st['reinits']}  "
              f"gap boots {st['gap_boots']} (found {st['gap_boots_found']})")
    print(f"every marker right: {full} of {b - a} seeds")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
