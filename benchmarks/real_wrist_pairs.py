"""Which way round the wrist bars sit in the cadop-pyCGM static trials, by the trials alone.

    python benchmarks/real_wrist_pairs.py [--frames 120]

A standing calibration pose is mirror-symmetric: the left arm is the mirror image of the right
one. So the direction from WRB to WRA (pinkie side to thumb side) of the left wrist, mirrored
about the subject's sagittal plane, points the way the right one does. Per trial this prints, in
the pelvis frame (x from LASI to RASI, z up, y forward; the mean of the first frames), both
directions and their agreement ``mirror(uL) . uR`` (+1: mirror images, -1: one pair the other way
round), under the file's labels and under the labels ``vststream process --unlabeled`` assigns
(the same labeler, every frame of ``--frames`` from an unlabeled, shuffled cloud). It needs
``../shared/data``. docs/labeling-real.md says what it shows.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vststream.commands.process import load_models, read_c3d_input  # noqa: E402
from vststream.labeling.processor import FrameProcessor  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
TRIALS = (("59993_Frame_SM.vsk", "59993_Frame_Static.c3d"), ("Sample_SM.vsk", "Sample_Static.c3d"),
          ("RoboSM.vsk", "RoboStatic.c3d"))
NAMES = ("LASI", "RASI", "LWRA", "LWRB", "RWRA", "RWRB")


def _directions(pos: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, float]:
    x = pos["RASI"] - pos["LASI"]
    x /= np.linalg.norm(x)
    z = np.array([0.0, 0.0, 1.0]) - x * x[2]
    z /= np.linalg.norm(z)
    rot = np.stack([x, np.cross(z, x), z])
    u = {}
    for s in "LR":
        d = rot @ (pos[s + "WRA"] - pos[s + "WRB"])
        u[s] = d / np.linalg.norm(d)
    mirrored = u["L"] * np.array([-1.0, 1.0, 1.0])
    return u["L"], u["R"], float(mirrored @ u["R"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=120, help="frames of each trial (from the first)")
    args = ap.parse_args()
    if not DATA.is_dir():
        print(f"real data not present: {DATA}", file=sys.stderr)
        return 2
    print("trial | labels | left WRB->WRA (x right, y forward, z up) | right WRB->WRA | mirror(uL).uR")
    for vsk, c3d in TRIALS:
        subjects = load_models([str(DATA / "vst" / "cadop-pyCGM" / vsk)])
        skel = subjects[0][1]
        want = [skel.marker_names.index(n) for n in NAMES]
        inp = read_c3d_input(DATA / "c3d" / "cadop-pyCGM" / c3d, subjects, unlabeled=True,
                             sel=f"0:{args.frames}", seed=0, rate=None)
        assert inp.truth is not None
        proc = FrameProcessor(subjects, rate_hz=inp.rate_hz)
        sums = {"file": {n: np.zeros(3) for n in NAMES}, "labeler": {n: np.zeros(3) for n in NAMES}}
        counts = {"file": dict.fromkeys(NAMES, 0), "labeler": dict.fromkeys(NAMES, 0)}
        for frame, truth in zip(inp.frames, inp.truth, strict=True):
            proc.process(frame)
            lab = proc.last_labels[0]
            for n, m in zip(NAMES, want, strict=True):
                hit = np.flatnonzero((truth[:, 0] == 0) & (truth[:, 1] == m))
                if hit.size:
                    sums["file"][n] += frame.points[hit[0]]
                    counts["file"][n] += 1
                if lab[m] >= 0:
                    sums["labeler"][n] += frame.points[lab[m]]
                    counts["labeler"][n] += 1
        for who in ("file", "labeler"):
            pos = {n: sums[who][n] / max(counts[who][n], 1) for n in NAMES}
            left, right, agree = _directions(pos)
            print(f"{c3d} | {who:7s} | {np.round(left, 2)} | {np.round(right, 2)} | {agree:+.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
