"""Instructions per frame of label + solve, counted by valgrind (callgrind): a figure the VM's
noise does not move.

    python benchmarks/bench_instructions.py                  # demo model, 600 timed frames
    python benchmarks/bench_instructions.py --frames 300 --tree ../other-checkout

On this shared VM two runs of ``bench_pipeline.py`` of the same code differ by 10-20 % (even two
at the same time, one per core), so a change of a few per cent cannot be timed. Instructions
can: this runs the frame processor under ``valgrind --tool=callgrind --instr-atstart=no``, boots
it on the first ``--warmup`` frames of the simulator's target walk (uncounted), then counts the
next ``--frames`` frames only (``callgrind_control -i on`` / ``off`` around them) and prints the
instructions per frame. The run is nearly deterministic: runs of the same kernels here differed by up
to 0.25 % (4 000 instructions a frame). It takes about a minute here once numba's cache holds the kernels for
the CPU valgrind presents; the first run of a checkout compiles them under valgrind (about
12 minutes). ``--tree`` measures another checkout of vststream (its own package, with this
checkout). Instructions are not time: an expression whose cost is cache misses, allocation or
page faults shows less here than in ``bench_pipeline.py``.
"""

from __future__ import annotations

import argparse
import os
import pickle
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _child(tree: Path, frames_file: Path, warmup: int, mark: Path) -> None:
    """Runs under valgrind: boot on the warm-up frames, signal, count the rest, signal."""
    sys.path.insert(0, str(tree))
    from vststream.labeling.processor import FrameProcessor

    skel, name, frames = pickle.loads(frames_file.read_bytes())
    proc = FrameProcessor([(name, skel)], rate_hz=240.0)
    for f in frames[:warmup]:
        proc.process(f)
    mark.write_text("counting")
    while mark.exists():  # the parent turns the count on, then removes the mark
        time.sleep(0.05)
    for f in frames[warmup:]:
        proc.process(f)
    mark.write_text("done")
    while mark.exists():
        time.sleep(0.05)


def _wait_for(path: Path, proc: subprocess.Popen[bytes], what: str) -> None:
    while not path.exists():
        if proc.poll() is not None:
            raise SystemExit(f"the measured process exited ({proc.returncode}) before {what}")
        time.sleep(0.5)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=600, help="counted frames")
    ap.add_argument("--warmup", type=int, default=500, help="uncounted frames first (boot)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tree", type=Path, default=ROOT, help="the vststream checkout to measure")
    ap.add_argument("--child", nargs=3, metavar=("FRAMES", "WARMUP", "MARK"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    tree = a.tree.resolve()
    if a.child:
        _child(tree, Path(a.child[0]), int(a.child[1]), Path(a.child[2]))
        return
    for tool in ("valgrind", "callgrind_control"):
        if shutil.which(tool) is None:
            raise SystemExit(f"{tool} not found: install valgrind (apt-get install -y valgrind)")
    sys.path.insert(0, str(tree / "benchmarks"))
    from bench_pipeline import _frames  # the checkout's own frames: the target walk of bench_pipeline

    skel, names, frames = _frames(1, a.warmup + a.frames, a.seed, 240.0)
    name = names[0]
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        frames_file = tmp / "frames.pkl"
        frames_file.write_bytes(pickle.dumps((skel, name, frames)))
        mark = tmp / "mark"
        out = tmp / "callgrind.out"
        env = dict(os.environ, PYTHONPATH=str(tree))
        cmd = ["valgrind", "--tool=callgrind", "--instr-atstart=no", f"--callgrind-out-file={out}",
               sys.executable, str(Path(__file__).resolve()), "--tree", str(tree),
               "--child", str(frames_file), str(a.warmup), str(mark)]
        t0 = time.perf_counter()
        log = tmp / "valgrind.log"  # a file, not a pipe: a full pipe would stop the child mid-run
        with log.open("wb") as log_f:
            proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=log_f)
            _wait_for(mark, proc, "the warm-up ended")
            subprocess.run(["callgrind_control", "-i", "on", str(proc.pid)], check=True, capture_output=True)
            mark.unlink()
            _wait_for(mark, proc, "the counted frames ended")
            subprocess.run(["callgrind_control", "-i", "off", str(proc.pid)], check=True, capture_output=True)
            mark.unlink()
            proc.wait()
        err = log.read_bytes()
        m = re.search(rb"Collected\s*:\s*(\d+)", err)
        if proc.returncode != 0 or m is None:
            raise SystemExit(f"valgrind failed ({proc.returncode}): {err.decode(errors='replace')[-2000:]}")
        total = int(m.group(1))
    print(f"tree {tree}, demo model, target walk seed {a.seed}: {a.frames} frames counted after {a.warmup} "
          f"(valgrind run {time.perf_counter() - t0:.0f} s)")
    print(f"instructions: {total:,} in all, {total / a.frames:,.0f} per frame")


if __name__ == "__main__":
    main()
