"""Labeling accuracy against simulator ground truth (issue 4 targets), one scenario per line.

    python benchmarks/bench_labeling.py                      # target, 10 000 frames at 240 Hz
    python benchmarks/bench_labeling.py --preset stress-occlusion --frames 4000
    python benchmarks/bench_labeling.py --all --frames 3000  # target and every stress preset
    python benchmarks/bench_labeling.py --preset stress-kicks --rate 100 --frames 2000 --labeler-rate 240
    python benchmarks/bench_labeling.py --model ../shared/data/vst/cadop-pyCGM/RoboSM.vsk --frames 3000   # a real model

Prints, per subject: correct / wrong / missed % of visible markers, false labels, loss events
(a segment with visible markers none labeled correctly for >= 0.1 s), recovered, unrecovered,
time to recover p50/p99, marker RMS vs truth against the noise floor sqrt(D / M_visible) * noise,
segment orientation error mean / p99 (deg), and the labeler's counters. Frames before
``--settle`` (default 0.5 s, the boot window, whose own target is "labeled within 0.5 s") are
left out of the pose errors and of the first labeling line; the second line counts every frame.
``--rate`` simulates at another capture rate; ``--labeler-rate`` gives the labeler a rate of its own
(default: the simulation's; ``follow``: measured from the frames, as the daemon does).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vststream.kinematics import compile as compile_model
from vststream.kinematics import forward
from vststream.labeling.processor import FrameProcessor
from vststream.labeling.score import SubjectScore, noise_floor_mm, wanted_points
from vststream.sim import Simulator, preset
from vststream.template import load_demo


def run(name: str, frames: int, seed: int, settle_s: float, rate_hz: float | None = None,
        labeler_rate: str | None = None, model: str | None = None) -> dict[str, object]:
    if model:
        from vststream.sim.models import load_model

        skel = load_model(model)[0][1]
    else:
        skel = compile_model(load_demo())
    cfg = preset(name, frames=frames, seed=seed)
    if rate_hz is not None:
        cfg = cfg.replace(rate_hz=rate_hz)
    sim = Simulator(skel, cfg)
    first = sim.frame(0)
    subjects = [(n, skel) for n in first.subject_names]
    lab_rate = None if labeler_rate == "follow" else float(labeler_rate) if labeler_rate else cfg.rate_hz
    proc = FrameProcessor(subjects, rate_hz=lab_rate)
    scores = [SubjectScore(n_segments=skel.n_segments, marker_segment=skel.marker_segment,
                           loss_frames=max(1, round(0.1 * cfg.rate_hz))) for _ in subjects]
    scores_all = [SubjectScore(n_segments=skel.n_segments, marker_segment=skel.marker_segment,
                               loss_frames=max(1, round(0.1 * cfg.rate_hz))) for _ in subjects]
    perm = list(range(len(subjects)))
    settle = int(settle_s * cfg.rate_hz)
    n_vis = 0.0
    n_pose = 0
    t0 = time.perf_counter()
    for i in range(frames):
        f = sim.frame(i)
        pf = proc.process(f.to_marker_frame())
        labs = proc.last_labels
        if i == settle:
            # the same model twice: which body a subject booted on is arbitrary; fixed once here
            perm = []
            for lab in labs:
                owners = f.point_subject[lab[lab >= 0]]
                owners = owners[owners >= 0]
                perm.append(int(np.bincount(owners).argmax()) if owners.size else len(perm))
        for k, sc in enumerate(scores):
            want = wanted_points(f.point_subject, f.point_marker, perm[k], skel.n_markers)
            scores_all[k].add_labels(labs[k], want)
            if i >= settle:
                sc.add_labels(labs[k], want)
                tr = f.subjects[perm[k]]
                sp = pf.subjects[k]
                model = forward(skel, sp.q).markers[0]
                sc.add_pose(model[tr.visible], tr.markers[tr.visible], sp.seg2world_R, tr.seg2world_R)
                n_vis += float(tr.visible.sum())
                n_pose += 1
    wall = time.perf_counter() - t0
    floor = noise_floor_mm(cfg.noise_mm, skel.n_dof, n_vis / max(n_pose, 1))
    return {"preset": name, "frames": frames, "wall_s": wall, "floor_mm": floor, "scores": scores, "scores_all": scores_all,
            "stats": proc.stats, "rate": cfg.rate_hz, "labeler_rate": proc.rate_hz}


def report(res: dict[str, object]) -> None:
    scores = res["scores"]
    assert isinstance(scores, list)
    rate = float(res["rate"])  # type: ignore[arg-type]
    print(f"== {res['preset']}: {res['frames']} frames at {rate:g} Hz (labeler at {float(res['labeler_rate']):g} Hz),"  # type: ignore[arg-type]
          f" {len(scores)} subject(s), {float(res['wall_s']):.1f} s wall (label+solve+scoring)")
    for k, sc in enumerate(scores):
        s = sc.summary()
        rec = np.array(sc.recovery_frames, dtype=float) / rate * 1000.0
        rec_txt = f"{np.percentile(rec, 50):.0f}/{np.percentile(rec, 99):.0f} ms" if rec.size else "-"
        floor = float(res["floor_mm"])  # type: ignore[arg-type]
        a = res["scores_all"][k].summary()  # type: ignore[index]
        print(f"  subject {k}: after the boot window: correct {s['correct_pct']:.3f} %  wrong {s['wrong_pct']:.3f} %"
              f"  missed {s['missed_pct']:.3f} %  false labels {int(s['false_labels'])}")
        print(f"    all frames (boot included): correct {a['correct_pct']:.3f} %  wrong {a['wrong_pct']:.3f} %"
              f"  missed {a['missed_pct']:.3f} %")
        print(f"    loss events {int(s['loss_events'])}, recovered {int(s['recovered'])}, unrecovered {int(s['unrecovered'])},"
              f" time to recover p50/p99 {rec_txt}")
        print(f"    marker RMS vs truth {s['marker_rms_mm']:.2f} mm (noise floor {floor:.2f} mm,"
              f" ratio {s['marker_rms_mm'] / floor:.2f}); orientation error mean {s['orient_mean_deg']:.2f} deg,"
              f" p99 {s['orient_p99_deg']:.2f} deg")
    print(f"  counters: {res['stats']}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="target")
    ap.add_argument("--all", action="store_true", help="target and the stress presets")
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--settle", type=float, default=0.5, help="seconds left out of the pose errors (boot)")
    ap.add_argument("--rate", type=float, default=None, help="capture rate of the simulation (Hz; default the preset's)")
    ap.add_argument("--model", default=None, metavar="PATH",
                    help="a .vst/.vsk to simulate and label instead of the demo model")
    ap.add_argument("--labeler-rate", default=None,
                    help="the labeler's rate: Hz, or 'follow' (measured from the frames, as the daemon does)")
    args = ap.parse_args()
    names = ["target", "stress-occlusion", "stress-kicks", "stress-two"] if args.all else [args.preset]
    for name in names:
        report(run(name, args.frames, args.seed, args.settle, args.rate, args.labeler_rate, args.model))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
