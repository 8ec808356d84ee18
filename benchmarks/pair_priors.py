"""How far a walking subject's audited marker pairs sit from their joint prior (issue 4), which is
what ``LabelerConfig.swap_doubt_sd2`` and ``turn_doubt_sd2`` are set against.

    python benchmarks/pair_priors.py [--frames 1200] [--scenario walk]

For the demo model and (with ``../shared/data``) RoboSM, the simulator walks the subject (1 mm
noise, no occlusion, no ghosts, seed 1) and the labeler tracks it. After the first second, every
frame's fit gives each audited pair's prior cost (``chains.prior_cost`` over the joints of the
pair's segment and its parent, in mm², and in squared SDs of ``ChainConfig.prior_mm2``). Printed
per pair: median, 99th percentile and maximum. Swap pairs are doubted at swap_doubt_sd2, the
two-marker groups' pairs ("turn") at turn_doubt_sd2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vststream.kinematics import compile as compile_model  # noqa: E402
from vststream.labeling.chains import prior_cost  # noqa: E402
from vststream.labeling.processor import FrameProcessor  # noqa: E402
from vststream.sim import SimConfig, Simulator, load_model  # noqa: E402
from vststream.template import load_demo  # noqa: E402

DATA = ROOT.parent / "shared" / "data"


def run(name: str, pairs: list, frames: int, scenario: str) -> None:
    skel = pairs[0][1]
    sim = Simulator(pairs, SimConfig(scenario=scenario, rate_hz=240.0, noise_mm=1.0, occlusion=0.0, ghosts=0, seed=1))
    proc = FrameProcessor(pairs, rate_hz=240.0)
    lab = proc._labeler  # a benchmark reads the labeler's state
    cfg = lab.config
    costs: dict[int, list[float]] = {}
    for i in range(frames):
        proc.process(sim.frame(i).to_marker_frame())
        t = lab.tracks[0]
        if i < 240 or t.fit is None:
            continue
        for k in range(len(t.swap_pairs)):
            costs.setdefault(k, []).append(prior_cost(t.fit, t.swap_priors[k], cfg.chain))
    t = lab.tracks[0]
    print(f"{name}: {frames} frames of {scenario!r}; doubted at {cfg.swap_doubt_sd2:g} (swap) and "
          f"{cfg.turn_doubt_sd2:g} (turn) squared SDs of {cfg.chain.prior_mm2:g} mm²")
    print("pair | kind | median mm² | p99 mm² | max mm² | max SD²")
    for k, (a, b, _) in enumerate(t.swap_pairs):
        v = np.asarray(costs.get(k, [np.nan]))
        kind = "turn" if t.swap_turn[k] else "swap"
        print(f"{skel.marker_names[a]}/{skel.marker_names[b]} | {kind} | {np.median(v):.0f} | "
              f"{np.percentile(v, 99):.0f} | {v.max():.0f} | {v.max() / cfg.chain.prior_mm2:.1f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=1200)
    ap.add_argument("--scenario", default="walk")
    args = ap.parse_args()
    run("demo", [("demo", compile_model(load_demo()))], args.frames, args.scenario)
    robo = DATA / "vst" / "cadop-pyCGM" / "RoboSM.vsk"
    if robo.is_file():
        run("RoboSM", load_model(str(robo)), args.frames, args.scenario)
    else:
        print(f"real data not present: {robo} (RoboSM skipped)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
