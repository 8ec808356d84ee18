"""Calibration timing and round-trip accuracy on the simulated demo subject (prints medians).

    python -m benchmarks.bench_calibration [--repeats 3]     (from the repository root)

Truth: the demo model with every <Parameter> scaled by 10-15 % and its fitted marker coordinates
moved 2-4 mm (as tests/test_calibration.py), 1 s of neutral standing at 100 Hz, 1 mm noise.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from tests.test_calibration import _held_coords, _sim_frames
from vststream.calibration import calibrate_from_frames
from vststream.kinematics import compile
from vststream.template import load_demo


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    model = load_demo()
    rng = np.random.default_rng(7)
    base = model.parameter_values()
    over = {
        p.name: base[p.name] * (1.0 + rng.choice([-1.0, 1.0]) * rng.uniform(0.10, 0.15))
        for p in model.parameters
        if p.expression is None and not p.static
    }
    first = calibrate_from_frames(model, _sim_frames(compile(model, over)), write_vsk=False)
    held_p = {p.name for p in first.report.held}
    held = _held_coords(first.report.markers)
    truth_over = {k: (base[k] if k in held_p else v) for k, v in over.items()}
    move = rng.uniform(2.0, 4.0, held.shape) * rng.choice([-1.0, 1.0], held.shape)
    move[held] = 0.0
    sk = compile(model, truth_over)
    import dataclasses

    truth = dataclasses.replace(sk, marker_local=sk.marker_local + move)
    frames = _sim_frames(truth)
    times = []
    res = None
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        res = calibrate_from_frames(model, frames)
        times.append(time.perf_counter() - t0)
    assert res is not None
    print(f"calibrate_from_frames, demo subject, {len(frames)} frames given ({res.report.frames_used} used): "
          f"median {statistics.median(times):.2f} s over {args.repeats}")
    errs = [abs(p.value - truth_over[p.name]) for p in res.report.fitted]
    ses = [p.se for p in res.report.fitted]
    print(f"fitted parameters: {len(errs)}, |error| median {statistics.median(errs):.2f} mm, max {max(errs):.2f} mm; "
          f"within 2 mm: {sum(e <= 2.0 for e in errs)}; within 3 SE: {sum(e <= 3 * s for e, s in zip(errs, ses, strict=True))}")
    d = np.linalg.norm(res.marker_local - truth.marker_local, axis=1)
    print(f"marker positions (segment frames): |error| median {np.median(d):.2f} mm, max {d.max():.2f} mm "
          f"({res.report.markers[int(d.argmax())].name}); within 2 mm: {int((d <= 2.0).sum())} of {len(d)}")
    print(f"residual before {res.report.before.rms_mm:.2f} mm RMS, after {res.report.after.rms_mm:.2f} mm RMS; "
          f"held: {', '.join(p.name for p in res.report.held)}")


if __name__ == "__main__":
    main()
