"""Where label + solve spends its CPU: the share of ``perf`` samples in the compiled kernels, the
Python interpreter, numpy, numba's dispatch and the C library.

    python benchmarks/bench_profile.py                    # demo model, 6 000 tracked frames
    python benchmarks/bench_profile.py --gc default       # Python's own collector settings
    python benchmarks/bench_profile.py --tree ../other-checkout

The frame processor boots on the first ``--warmup`` frames of the simulator's target walk (the
frames of ``bench_pipeline.py``), then ``perf record`` samples it (``-F 1999``, CPU clock) over the
next ``--frames`` only, under the daemon's garbage-collector settings (``--gc daemon``,
``vststream.daemon.freeze_gc``) or Python's own. Numba's machine code has no symbols: perf shows
it as ``[JIT]``, which is every compiled kernel together. A share is a share of this process's
CPU, so it holds on a VM whose speed moves between minutes (``bench_pipeline.py`` times it,
``bench_instructions.py`` counts it). Needs ``perf`` (``apt-get install -y linux-perf``) and
permission to attach to a process of the same user (``kernel.perf_event_paranoid`` ≤ 2).
"""

from __future__ import annotations

import argparse
import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: shared objects -> what they are, in the order printed (the first matching pattern wins)
GROUPS = (
    ("compiled kernels (numba)", re.compile(r"^\[JIT\]")),
    ("Python interpreter", re.compile(r"^libpython")),
    ("numpy", re.compile(r"^_multiarray|^_umath|^_pocketfft|^lapack_lite|^_linalg|openblas")),
    ("numba dispatch and runtime", re.compile(r"^_dispatcher|^_nrt_python|^_helperlib|^libllvmlite")),
    ("C library (malloc, memset) and libm", re.compile(r"^libc\.|^libm\.")),
)
#: the cyclic garbage collector's own symbols in libpython
GC_SYMBOLS = re.compile(r"\b(gc_collect_main|visit_decref|visit_reachable|move_unreachable|deduce_unreachable|"
                        r"update_refs|subtract_refs|move_legacy_finalizers)\b")


def _child(tree: Path, frames_file: Path, warmup: int, mark: Path, gc_mode: str) -> None:
    """Runs under perf: boot on the warm-up frames, signal, run the rest, signal."""
    sys.path.insert(0, str(tree))
    from vststream.daemon import freeze_gc
    from vststream.labeling.processor import FrameProcessor

    skel, name, frames = pickle.loads(frames_file.read_bytes())
    proc = FrameProcessor([(name, skel)], rate_hz=240.0)
    for f in frames[:warmup]:
        proc.process(f)
    if gc_mode == "daemon":
        freeze_gc()
    mark.write_text("sampling")
    while mark.exists():  # the parent starts perf, then removes the mark
        time.sleep(0.05)
    t0 = time.thread_time_ns()
    for f in frames[warmup:]:
        proc.process(f)
    cpu_us = (time.thread_time_ns() - t0) / 1000.0 / max(len(frames) - warmup, 1)
    _cpu_file(mark).write_text(f"{cpu_us:.1f}")  # before the mark: the parent reads it once the mark is there
    mark.write_text("done")


def _cpu_file(mark: Path) -> Path:
    return mark.with_suffix(".cpu")


def group_of(obj: str) -> str:
    """The ``GROUPS`` label of a shared object: the first whose pattern matches, else "other"."""
    return next((label for label, pat in GROUPS if pat.search(obj)), "other")


def shares(report: str) -> tuple[dict[str, float], dict[str, float]]:
    """``perf report --sort dso,sym --stdio`` text -> (per shared object, per symbol) % of samples."""
    dso: dict[str, float] = {}
    sym: dict[str, float] = {}
    for line in report.splitlines():
        m = re.match(r"\s*([\d.]+)%\s+(\S+(?: tid \d+)?)\s+\[\.\]\s+(.*)$", line)
        if m is None:
            continue
        pct, obj, name = float(m.group(1)), m.group(2), m.group(3).strip()
        dso[obj] = dso.get(obj, 0.0) + pct
        sym[name] = sym.get(name, 0.0) + pct
    return dso, sym


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=6000, help="sampled frames")
    ap.add_argument("--warmup", type=int, default=300, help="frames first, not sampled (boot)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--gc", choices=["daemon", "default"], default="daemon")
    ap.add_argument("--tree", type=Path, default=ROOT, help="the vststream checkout to measure")
    ap.add_argument("--child", nargs=4, metavar=("FRAMES", "WARMUP", "MARK", "GC"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    tree = a.tree.resolve()
    if a.child:
        _child(tree, Path(a.child[0]), int(a.child[1]), Path(a.child[2]), a.child[3])
        return
    if shutil.which("perf") is None:
        raise SystemExit("perf not found: install it (apt-get install -y linux-perf)")
    sys.path.insert(0, str(tree / "benchmarks"))
    from bench_instructions import _wait_for
    from bench_pipeline import _frames  # the checkout's own frames: the target walk of bench_pipeline

    skel, names, frames = _frames(1, a.warmup + a.frames, a.seed, 240.0)
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        frames_file = tmp / "frames.pkl"
        frames_file.write_bytes(pickle.dumps((skel, names[0], frames)))
        mark = tmp / "mark"
        data = tmp / "perf.data"
        env = dict(os.environ, PYTHONPATH=str(tree))
        child = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--tree", str(tree), "--child",
                                  str(frames_file), str(a.warmup), str(mark), a.gc], env=env)
        _wait_for(mark, child, "the warm-up ended")
        perf = subprocess.Popen(["perf", "record", "-F", "1999", "-p", str(child.pid), "-o", str(data)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        time.sleep(0.5)  # perf attaches before the sampled frames start
        mark.unlink()
        _wait_for(mark, child, "the sampled frames ended")
        cpu_us = float(_cpu_file(mark).read_text())
        perf.send_signal(signal.SIGINT)
        _, err = perf.communicate(timeout=60)
        child.wait(timeout=60)
        if not data.exists():
            raise SystemExit(f"perf recorded nothing: {err.decode(errors='replace')[-1000:]}")
        rep = subprocess.run(["perf", "report", "-i", str(data), "--sort", "dso,sym", "--stdio"],
                             capture_output=True, text=True, check=True).stdout
    dso, sym = shares(rep)
    total = sum(dso.values()) or 1.0
    print(f"tree {tree}, demo model, target walk seed {a.seed}: {a.frames} frames sampled after {a.warmup}, "
          f"gc {a.gc}, {cpu_us:.0f} µs CPU a frame while sampled")
    by_group: dict[str, float] = {}
    for obj, v in dso.items():
        g = group_of(obj)
        by_group[g] = by_group.get(g, 0.0) + v
    for label in [label for label, _ in GROUPS] + ["other"]:
        print(f"  {100.0 * by_group.get(label, 0.0) / total:5.1f} %  {label}")
    gc_share = sum(v for k, v in sym.items() if GC_SYMBOLS.search(k))
    print(f"  of which the garbage collector: {100.0 * gc_share / total:.1f} %")


if __name__ == "__main__":
    main()
