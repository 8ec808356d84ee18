"""Pose encoding cost per frame: the WebSocket JSON and binary frames and the UDP pose datagram.

    python benchmarks/bench_encode.py                 # demo model, 200 processed simulator frames
    python benchmarks/bench_encode.py --subjects 2 --repeats 7

The frames are ``PoseFrame``s out of ``FrameProcessor`` on the simulator's target walk (what the
daemon publishes), made before timing. Each encoder runs over all of them per repeat; the figure
is the median over repeats of µs per frame (``time.perf_counter``), plus the share of it that
``matrix_to_quat`` takes (two calls per subject for JSON and binary, one for UDP).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vststream.frames import PoseFrame
from vststream.geometry.rotations import matrix_to_quat, matrix_to_quat_numpy
from vststream.kinematics import compile as compile_model
from vststream.labeling.processor import FrameProcessor
from vststream.sim import Simulator, preset
from vststream.template import load_demo
from vststream.wire import pose_binary, pose_udp
from vststream.wire.pose_json import FrameEncoder


def pose_frames(n: int, subjects: int = 1) -> list[PoseFrame]:
    """``n`` frames the daemon would publish: the demo model's simulated walk (``target``, or
    ``stress-two`` for several subjects) through ``FrameProcessor``, after 240 frames of boot."""
    skel = compile_model(load_demo())
    name = "target" if subjects == 1 else "stress-two"
    kw = {} if subjects == 1 else {"subjects": subjects, "subject_spacing_mm": 1200.0}
    warm = 240
    sim = Simulator(skel, preset(name, frames=warm + n, seed=1, **kw))
    first = sim.frame(0)
    proc = FrameProcessor([(nm, skel) for nm in first.subject_names], rate_hz=240.0)
    return [proc.process(sim.frame(i).to_marker_frame()) for i in range(warm + n)][warm:]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--subjects", type=int, default=1)
    args = ap.parse_args()
    frames = pose_frames(args.frames, args.subjects)

    def per_frame(fn: Callable[[PoseFrame], object]) -> float:
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            for pf in frames:
                fn(pf)
            times.append((time.perf_counter() - t0) / len(frames) * 1e6)
        return float(np.median(times))

    def udp(pf: PoseFrame) -> None:
        for k, sp in enumerate(pf.subjects):
            pose_udp.encode_pose(sp, subject_index=k, frame=pf.frame, t_capture_us=pf.t_capture_us,
                                 t_publish_us=1, topology_id=1)

    rot = frames[0].subjects[0].seg2world_R
    quat = per_frame(lambda pf: [matrix_to_quat(sp.seg2world_R) for sp in pf.subjects])
    quat_np = per_frame(lambda pf: [matrix_to_quat_numpy(sp.seg2world_R) for sp in pf.subjects])
    print(f"demo model, {len(frames)} frames, {args.subjects} subject(s), {rot.shape[0]} segments, median of {args.repeats}")
    print(f"  JSON frame (FrameEncoder.json)   {per_frame(lambda pf: FrameEncoder(pf, t_publish_us=1).json()):8.1f} us/frame")
    print(f"  binary frame (encode_frame)      {per_frame(lambda pf: pose_binary.encode_frame(pf, t_publish_us=1)):8.1f} us/frame")
    print(f"  UDP pose datagrams (encode_pose) {per_frame(udp):8.1f} us/frame")
    print(f"  matrix_to_quat, once per subject {quat:8.1f} us/frame (numpy reference {quat_np:.1f}, ratio {quat_np / max(quat, 1e-9):.0f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
