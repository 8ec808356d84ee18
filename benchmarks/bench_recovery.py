"""Recovery of a real subject file's subject from a stream with frames dropped (issue 4, "zero
unrecovered losses"), one line per seed.

    python benchmarks/bench_recovery.py [--seeds 0:30] [--model RoboSM.vsk] [--after-boots] [--old-gaps]

The simulator walks the cadop-pyCGM RoboSM subject (a PiG subject file: Thorax and Head joined to
the Pelvis by Free joints; ``../shared/data``), 1 mm noise, no occlusion, no ghosts, at 240 Hz.
Between 0.25 s and 2.5 s, each frame starts a burst of 5-60 dropped frames with probability
0.04, as a daemon that fell behind on a slow machine dropped them. Per seed it prints the
labeler's quality (median), the markers labeled (fewest) and labeled right (fewest, and the
percentage of all marker-frames) over frames 1 100-1 600 (from 2.1 s after the last burst), and
its re-initialisations.

``--after-boots`` drops frames as a daemon on a slow machine does instead: after every boot
attempt the next 30-90 frames (a boot of 125-375 ms, the frames meanwhile dropped: latest wins),
over 12 s, scored over the last 2 s (frames 2 400-2 880).

``--old-gaps`` runs the labeler with the gap handling of 2026-12-24 and before (poses held after
a gap of more than 8 frames, no warm boot, an unseen pelvis held still: the tests' ``OLD_GAPS``).
Today's gap handling recovers every seed without a re-initialisation, so this is the stress that
still reaches wrong states: what the labeler's searches and rules get out of, and what they do not.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vststream.kinematics.tree import Skeleton  # noqa: E402
from vststream.labeling.labeler import LabelerConfig  # noqa: E402
from vststream.labeling.processor import FrameProcessor  # noqa: E402
from vststream.labeling.score import wanted_points  # noqa: E402
from vststream.sim import SimConfig, Simulator, load_model  # noqa: E402

DATA = ROOT.parent / "shared" / "data"


#: ``--old-gaps``: the gap handling of 2026-12-24 and before (tests/test_labeling_recovery.py's OLD_GAPS)
OLD_GAPS = LabelerConfig(max_gap_s=8 / 240.0, gap_boot=False, root_velocity=False)


def run(pairs: list[tuple[str, Skeleton]], seed: int, after_boots: bool = False,
        config: LabelerConfig | None = None) -> tuple[float, int, int, float, dict[str, int]]:
    skel = pairs[0][1]
    sim = Simulator(pairs, SimConfig(scenario="walk", rate_hz=240.0, noise_mm=1.0, occlusion=0.0, ghosts=0, seed=seed))
    rng = np.random.default_rng(seed)
    proc = FrameProcessor(pairs, rate_hz=240.0, config=config)
    q: list[float] = []
    n_lab: list[int] = []
    n_right: list[int] = []
    end, scored = (2880, 2400) if after_boots else (1600, 1100)
    boots = 0
    i = 0
    while i < end:
        if not after_boots and 60 < i < 600 and rng.random() < 0.04:
            i += int(rng.integers(5, 60))
        f = sim.frame(i)
        pf = proc.process(f.to_marker_frame())
        if i >= scored:
            lab = proc.last_labels[0]
            want = wanted_points(f.point_subject, f.point_marker, 0, skel.n_markers)
            q.append(pf.subjects[0].quality)
            n_lab.append(int((lab >= 0).sum()))
            n_right.append(int(((lab == want) & (lab >= 0)).sum()))
        if after_boots and proc.stats["boot_attempts"] > boots:
            boots = proc.stats["boot_attempts"]
            i += int(rng.integers(30, 90))  # the frames that came while the boot ran
        i += 1
    counts = {k: v for k, v in proc.stats.items() if k.endswith("reinits") or k.startswith("gap_boots")}
    return float(np.median(q)), min(n_lab), min(n_right), 100.0 * sum(n_right) / (len(n_right) * skel.n_markers), counts


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0:30", help="A:B, half open")
    ap.add_argument("--model", default="RoboSM.vsk", help="a subject file of ../shared/data/vst/cadop-pyCGM")
    ap.add_argument("--after-boots", action="store_true", help="drop 30-90 frames after every boot attempt instead")
    ap.add_argument("--old-gaps", action="store_true", help="the gap handling of 2026-12-24 and before (a stress)")
    args = ap.parse_args()
    path = DATA / "vst" / "cadop-pyCGM" / args.model
    if not path.is_file():
        print(f"real data not present: {path}", file=sys.stderr)
        return 2
    pairs = load_model(str(path))
    n = pairs[0][1].n_markers
    a, b = (int(x) for x in args.seeds.split(":"))
    if args.after_boots:
        print(f"{args.model}: {n} markers; frames 2400-2880, 30-90 frames dropped after every boot attempt")
    else:
        print(f"{args.model}: {n} markers; frames 1100-1600 after drops in frames 60-600"
              + (" (the gap handling of 2026-12-24)" if args.old_gaps else ""))
    print("seed | quality median | labeled (fewest) | right (fewest) | right % | re-initialisations")
    full = 0
    pcts = []
    for seed in range(a, b):
        qm, lab, right, pct, counts = run(pairs, seed, args.after_boots, OLD_GAPS if args.old_gaps else None)
        full += right == n
        pcts.append(pct)
        print(f"{seed:4d} | {qm:14.2f} | {lab:16d} | {right:14d} | {pct:7.2f} | {counts}")
    print(f"every marker right on every frame: {full} of {b - a} seeds; markers right {np.mean(pcts):.2f} % "
          f"(seeds below 90 %: {sum(p < 90 for p in pcts)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
