"""Kinematic-fit speed and accuracy: per-frame solve time p50/p99, frames/s, cost vs markers.

    python benchmarks/bench_solver.py                 # demo model, simulated walk, 240 Hz
    python benchmarks/bench_solver.py --frames 3000 --cpu 0

What it measures (labels are known from the simulator, so this is the solver alone):

1. the demo model (``vststream.template.load_demo()``) on the ``target`` walk (1 mm noise, 10 %
   bursty occlusion, no ghosts), warm-started from the previous frame, 1 / 2 / 3 iterations per
   frame: solve time p50 / p99 (µs), frames/s (1 / mean), marker RMS vs truth over the seen
   markers and its ratio to the noise floor √3 σ √(D / 3M), RMS over all markers (occluded
   ones are predictions), mean segment orientation error (all segments, and the determined ones);
2. cost vs markers: 1, 2 and 4 copies of the demo model solved as one multi-root skeleton
   (≈ 40 / 80 / 160 markers), and 2 subjects as two solvers one after the other;
3. the numpy reference backend on a few frames, for the ratio;
4. numba compile time: first construction with an empty cache directory, then with it filled.

Timings are medians of ``time.perf_counter_ns`` around ``Solver.fit`` on this (shared) machine.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace

import numpy as np

from vststream.geometry.rotations import matrix_to_helical
from vststream.kinematics import Skeleton, compile
from vststream.sim import SimFrame, Simulator, preset
from vststream.solving import Solver
from vststream.template import load_demo


def stack(skels: list[Skeleton], name: str) -> Skeleton:
    """Several skeletons as one multi-root skeleton (segment, DOF and marker indices shifted)."""
    parent, dof_start, mseg, sticks = [], [], [], []
    seg_off = dof_off = mk_off = 0
    for i, s in enumerate(skels):
        parent.append(np.where(s.parent >= 0, s.parent + seg_off, -1))
        dof_start.append(s.dof_start + dof_off)
        mseg.append(s.marker_segment + seg_off)
        sticks.append(s.sticks + mk_off)
        seg_off += s.n_segments
        dof_off += s.n_dof
        mk_off += s.n_markers
        del i
    cov = np.zeros((dof_off, dof_off))
    o = 0
    for s in skels:
        cov[o : o + s.n_dof, o : o + s.n_dof] = s.covariance
        o += s.n_dof
    cat = np.concatenate
    first = skels[0]
    return replace(
        first,
        name=name,
        segment_names=tuple(f"{k}:{n}" for k, s in enumerate(skels) for n in s.segment_names),
        parent=cat(parent),
        joint_type=cat([s.joint_type for s in skels]),
        joint_names=tuple(f"{k}:{n}" for k, s in enumerate(skels) for n in s.joint_names),
        dof_start=cat(dof_start),
        dof_count=cat([s.dof_count for s in skels]),
        pre_R=cat([s.pre_R for s in skels]),
        pre_t=cat([s.pre_t for s in skels]),
        post_R=cat([s.post_R for s in skels]),
        post_t=cat([s.post_t for s in skels]),
        axes=cat([s.axes for s in skels]),
        dof_locked=cat([s.dof_locked for s in skels]),
        dof_lock_value=cat([s.dof_lock_value for s in skels]),
        mean=cat([s.mean for s in skels]),
        covariance=cov,
        marker_names=tuple(f"{k}:{n}" for k, s in enumerate(skels) for n in s.marker_names),
        marker_segment=cat(mseg),
        marker_local=cat([s.marker_local for s in skels]),
        marker_covariance=cat([s.marker_covariance for s in skels]),
        marker_weight=cat([s.marker_weight for s in skels]),
        marker_status=tuple(x for s in skels for x in s.marker_status),
        sticks=cat(sticks),
    )


def labeled(frame: SimFrame, n_markers: int, subject: int) -> np.ndarray:
    obs = np.full((n_markers, 3), np.nan)
    sel = frame.point_subject == subject
    obs[frame.point_marker[sel]] = frame.points[sel]
    return obs


def pct(ns: list[int]) -> tuple[float, float, float]:
    a = np.asarray(ns, dtype=np.float64) / 1000.0
    return float(np.median(a)), float(np.percentile(a, 99)), float(1e6 / a.mean())


def bench_walk(skel: Skeleton, frames: list[SimFrame], iterations: int) -> None:
    solver = Solver(skel, max_iterations=iterations)
    obs0 = labeled(frames[0], skel.n_markers, 0)
    q = solver.fit(obs0, solver.fit_root_rigid(obs0), iterations=30).q
    obs_all = [labeled(f, skel.n_markers, 0) for f in frames]
    ns: list[int] = []
    seen_sq, all_sq, ori_all, ori_det, n_seen = [], [], [], [], []
    iters = 0
    for i, (f, obs) in enumerate(zip(frames, obs_all)):
        t0 = time.perf_counter_ns()
        res = solver.fit(obs, q)
        ns.append(time.perf_counter_ns() - t0)
        q = res.q
        iters += res.iterations
        if i < 10:
            continue
        truth = f.subjects[0]
        seen = np.isfinite(obs[:, 0])
        e2 = np.sum((res.model_markers - truth.markers) ** 2, axis=1)
        seen_sq.append(e2[seen].mean())
        all_sq.append(e2.mean())
        n_seen.append(int(seen.sum()))
        d = np.einsum("sji,sjk->sik", res.seg2world_R, truth.seg2world_R)
        err = np.degrees(np.linalg.norm(matrix_to_helical(d), axis=1))
        ori_all.append(err.mean())
        ori_det.extend(err[~res.occluded])
    p50, p99, fps = pct(ns)
    n_free = int((~skel.dof_locked).sum())
    floor = float(np.sqrt(3.0) * np.sqrt(n_free / (3.0 * np.mean(n_seen))))
    rms_seen = float(np.sqrt(np.mean(seen_sq)))
    print(
        f"  {iterations} it/frame: p50 {p50:6.1f} µs  p99 {p99:6.1f} µs  {fps:7.0f} frames/s  "
        f"(mean {iters / len(frames):.2f} solves)  RMS seen {rms_seen:.3f} mm = {rms_seen / floor:.2f}x floor "
        f"{floor:.3f}  RMS all {np.sqrt(np.mean(all_sq)):.3f} mm  orient mean all {np.mean(ori_all):.2f}° "
        f"determined {np.mean(ori_det):.2f}°"
    )


def bench_scaling(base: Skeleton, n_frames: int, rate: float) -> None:
    print("cost vs markers (one multi-root skeleton; subjects simulated side by side):")
    for copies in (1, 2, 4):
        sim = Simulator([(f"S{k}", base) for k in range(copies)],
                        preset("target", frames=n_frames, ghosts=0, ghosts_near=0, seed=5, rate_hz=rate))
        frames = list(sim.frames())
        skel = stack([base] * copies, f"x{copies}")
        obs = [np.concatenate([labeled(f, base.n_markers, k) for k in range(copies)]) for f in frames]
        for iterations in (1, 3):
            solver = Solver(skel, max_iterations=iterations)
            q = solver.fit(obs[0], solver.fit_root_rigid(obs[0]), iterations=40).q
            ns = []
            for o in obs:
                t0 = time.perf_counter_ns()
                r = solver.fit(o, q)
                ns.append(time.perf_counter_ns() - t0)
                q = r.q
            p50, p99, fps = pct(ns)
            print(f"  {skel.n_markers:4d} markers / {skel.n_dof:3d} DOF, {iterations} it: p50 {p50:7.1f} µs  "
                  f"p99 {p99:7.1f} µs  {fps:7.0f} frames/s  (final RMS {r.rms_mm:.2f} mm)")
        if copies == 2:
            solvers = [Solver(base, max_iterations=1) for _ in range(2)]
            qs = []
            for k, s in enumerate(solvers):
                o0 = labeled(frames[0], base.n_markers, k)
                qs.append(s.fit(o0, s.fit_root_rigid(o0), iterations=40).q)
            per = [[labeled(f, base.n_markers, k) for k in range(2)] for f in frames]
            ns = []
            for pair in per:
                t0 = time.perf_counter_ns()
                for k in range(2):
                    qs[k] = solvers[k].fit(pair[k], qs[k]).q
                ns.append(time.perf_counter_ns() - t0)
            p50, p99, fps = pct(ns)
            print(f"  2 subjects as 2 solvers, 1 it each: p50 {p50:7.1f} µs  p99 {p99:7.1f} µs  {fps:7.0f} frames/s")


def bench_numpy(skel: Skeleton, frames: list[SimFrame]) -> None:
    fast = Solver(skel, max_iterations=1)
    ref = Solver(skel, max_iterations=1, backend="numpy")
    obs0 = labeled(frames[0], skel.n_markers, 0)
    q = fast.fit(obs0, fast.fit_root_rigid(obs0), iterations=30).q
    ns_ref, ns_fast, diff = [], [], 0.0
    for f in frames[:100]:
        obs = labeled(f, skel.n_markers, 0)
        t0 = time.perf_counter_ns()
        a = ref.fit(obs, q)
        ns_ref.append(time.perf_counter_ns() - t0)
        t0 = time.perf_counter_ns()
        b = fast.fit(obs, q)
        ns_fast.append(time.perf_counter_ns() - t0)
        diff = max(diff, float(np.abs(a.q - b.q).max()))
        q = b.q
    print(f"numpy reference, 1 it: p50 {np.median(ns_ref) / 1000:.0f} µs vs numba {np.median(ns_fast) / 1000:.1f} µs "
          f"(x{np.median(ns_ref) / np.median(ns_fast):.0f}); max |q_numpy - q_numba| = {diff:.1e}")


COMPILE_SNIPPET = """
import time
t0 = time.perf_counter()
from vststream.kinematics import compile
from vststream.template import load_demo
skel = compile(load_demo())
t1 = time.perf_counter()
from vststream.solving import Solver
s = Solver(skel)
t2 = time.perf_counter()
print(f"{t1 - t0:.2f} {t2 - t1:.2f} {s.warmup_s:.2f}")
"""


def bench_compile() -> None:
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        out = []
        for _ in range(2):
            r = subprocess.run([sys.executable, "-c", COMPILE_SNIPPET], env=env, capture_output=True, text=True,
                               timeout=600, check=True)
            out.append(r.stdout.split())
    print(f"numba: first Solver() with an empty cache {float(out[0][1]):.1f} s (first fit {float(out[0][2]):.1f} s); "
          f"with the cache filled {float(out[1][1]):.2f} s (first fit {float(out[1][2]):.2f} s)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=2000, help="frames of the walk (default 2000)")
    ap.add_argument("--rate", type=float, default=240.0, help="capture rate in Hz (default 240)")
    ap.add_argument("--cpu", type=int, default=None, help="pin to this CPU")
    ap.add_argument("--skip-compile", action="store_true", help="skip the compile-time measurement")
    args = ap.parse_args()
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
    skel = compile(load_demo())
    print(f"demo model: {skel.n_segments} segments, {skel.n_dof} DOF ({int((~skel.dof_locked).sum())} free), "
          f"{skel.n_markers} markers; walk, 1 mm noise, 10 % bursty occlusion, {args.rate:.0f} Hz, {args.frames} frames")
    sim = Simulator(skel, preset("target", frames=args.frames, ghosts=0, ghosts_near=0, seed=3, rate_hz=args.rate))
    frames = list(sim.frames())
    for it in (1, 2, 3):
        bench_walk(skel, frames, it)
    bench_scaling(skel, min(args.frames, 1000), args.rate)
    bench_numpy(skel, frames)
    if not args.skip_compile:
        bench_compile()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
