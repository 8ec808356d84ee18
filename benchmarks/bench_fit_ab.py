"""The solver kernel against its version at another git revision, interleaved in one process.

    python benchmarks/bench_fit_ab.py                      # working tree against HEAD, demo model
    python benchmarks/bench_fit_ab.py --rev HEAD~3 --model robo --iterations 0 2

On this shared VM the speed of a process drifts by 10-50 % over minutes, so two benchmark runs
one after the other cannot show a change of a few per cent. Here both versions of
``vststream/solving/kernels.py`` (the working tree's and ``git show REV:...``, imported from a
temporary directory) fit the same frame in alternating chunks (``--chunks`` x ``--calls``
``Solver.fit`` calls each), so both see the same spells; the figures are the medians of the
chunk medians, and their ratio. Only ``nb_fit`` is swapped: the rest of the package (forward
kinematics, the Jacobian helpers it imports) is the working tree's.

The frame: ``--model demo`` is the bundled demo model after 800 frames of the simulator's target
walk, ``--model robo`` the cadop-pyCGM RoboSM subject after its own static trial, unlabeled
(``../shared/data``; 56 DOF, 35 markers). The fit starts from the tracked state, with 1 mm noise
added to the model markers.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vststream.labeling.processor import FrameProcessor  # noqa: E402
from vststream.solving import kernels as current  # noqa: E402

DATA = ROOT.parent / "shared" / "data"


def _kernel_at(rev: str, tmp: Path) -> Any:
    src = subprocess.run(["git", "show", f"{rev}:vststream/solving/kernels.py"], cwd=ROOT, check=True,
                         capture_output=True, text=True).stdout
    path = tmp / "kernels_at_rev.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("kernels_at_rev", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["kernels_at_rev"] = mod  # numba's cache locates the module by name
    spec.loader.exec_module(mod)
    return mod.nb_fit


def _tracked(model: str) -> tuple[Any, np.ndarray, np.ndarray]:
    if model == "demo":
        sys.path.insert(0, str(ROOT / "benchmarks"))
        import bench_pipeline

        skel, names, frames = bench_pipeline._frames(1, 800, 0, 240.0)
        subjects = [(n, skel) for n in names]
        rate = 240.0
    else:
        from vststream.commands.process import load_models, read_c3d_input

        vsk = DATA / "vst" / "cadop-pyCGM" / "RoboSM.vsk"
        trial = DATA / "c3d" / "cadop-pyCGM" / "RoboStatic.c3d"
        if not vsk.is_file() or not trial.is_file():
            raise SystemExit(f"--model robo needs {vsk} and {trial}")
        subjects = load_models([str(vsk)])
        inp = read_c3d_input(trial, subjects, unlabeled=True, sel=None, seed=0, rate=None)
        frames, rate = inp.frames, inp.rate_hz
    proc = FrameProcessor(subjects, rate_hz=rate)
    for f in frames:
        proc.process(f)
    track = proc._labeler.tracks[0]
    fit = track.fit
    obs = np.asarray(fit.model_markers) + np.random.default_rng(0).normal(0, 1.0, (track.skel.n_markers, 3))
    return track.solver, obs, np.asarray(fit.q)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rev", default="HEAD", help="git revision of the kernel to compare with (default HEAD)")
    ap.add_argument("--model", choices=["demo", "robo"], default="demo")
    ap.add_argument("--iterations", type=int, nargs="+", default=[0, 2], help="LM iterations per fit")
    ap.add_argument("--chunks", type=int, default=20)
    ap.add_argument("--calls", type=int, default=200)
    args = ap.parse_args()
    solver, obs, q0 = _tracked(args.model)
    with tempfile.TemporaryDirectory() as tmp:
        kernels = {args.rev: _kernel_at(args.rev, Path(tmp)), "working tree": current.nb_fit}
        skel = solver.skel
        print(f"{args.model}: {skel.n_dof} DOF, {skel.n_segments} segments, {skel.n_markers} markers; "
              f"{args.chunks} chunks x {args.calls} fits per version, alternated")
        for k in kernels.values():  # compile / load both before timing
            solver._kernel = k
            solver.fit(obs, q0, iterations=2)
        for it in args.iterations:
            res: dict[str, list[float]] = {name: [] for name in kernels}
            for _ in range(args.chunks):
                for name, k in kernels.items():
                    solver._kernel = k
                    ts = np.empty(args.calls)
                    for c in range(args.calls):
                        t0 = time.perf_counter_ns()
                        solver.fit(obs, q0, iterations=it)
                        ts[c] = time.perf_counter_ns() - t0
                    res[name].append(float(np.median(ts)) / 1e3)
            med = {name: float(np.median(v)) for name, v in res.items()}
            a, b = med[args.rev], med["working tree"]
            print(f"  {it} iterations: {args.rev} {a:7.1f} µs   working tree {b:7.1f} µs   ratio {b / a:.3f}")
        solver._kernel = current.nb_fit
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
