"""Shared helpers of the pipeline/publisher/e2e tests: real skeletons, pose frames, daemon processes."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from vststream.daemon import topology_of
from vststream.frames import MarkerFrame, PoseFrame, SubjectPose, now_us
from vststream.kinematics import Skeleton, compile, forward
from vststream.publishers.base import SubjectTopology
from vststream.template import load_demo

ROOT = Path(__file__).resolve().parents[2]


def demo_skeleton() -> Skeleton:
    return compile(load_demo())


def pose_frame(skel: Skeleton, frame: int, *, t_receive_us: int | None = None, occlude: int = -1) -> PoseFrame:
    """A PoseFrame of the skeleton at its zero state moved along x by ``frame`` mm."""
    q = skel.zero_state()
    poses = forward(skel, q)
    seg_t = poses.seg2world_t[0].copy()
    seg_t[:, 0] += frame
    markers = poses.markers[0].copy()
    markers[:, 0] += frame
    markers[0] = np.nan
    occluded = np.zeros(skel.n_segments, dtype=bool)
    if occlude >= 0:
        occluded[occlude] = True
    parents = tuple(None if p < 0 else skel.segment_names[int(p)] for p in skel.parent)
    sp = SubjectPose(
        name=skel.name, segment_names=skel.segment_names, segment_parents=parents,
        seg2world_R=poses.seg2world_R[0], seg2world_t=seg_t,
        seg2parent_R=np.repeat(np.eye(3)[None], skel.n_segments, axis=0), seg2parent_t=np.zeros((skel.n_segments, 3)),
        occluded=occluded, q=q, marker_names=skel.marker_names, markers=markers,
        residuals=np.zeros(skel.n_markers), quality=0.9, residual_mm=1.25,
    )
    t = now_us() if t_receive_us is None else t_receive_us
    return PoseFrame(
        frame=frame, t_capture_us=t - 100, t_receive_us=t, subjects=(sp,),
        unlabeled=np.array([[1.0, 2.0, 3.0]]), latency_us={"label": 5, "solve": 7},
    )


def topology(skel: Skeleton) -> SubjectTopology:
    return topology_of(skel)


class EchoProcessor:
    """A stand-in processor for pipeline tests: every marker frame becomes one pose frame."""

    def __init__(self, skel: Skeleton) -> None:
        self.skel = skel
        self.seen: list[MarkerFrame] = []

    def process(self, frame: MarkerFrame) -> PoseFrame:
        self.seen.append(frame)
        pf = pose_frame(self.skel, frame.frame, t_receive_us=frame.t_receive_us)
        return PoseFrame(
            frame=pf.frame, t_capture_us=frame.t_capture_us, t_receive_us=frame.t_receive_us, subjects=pf.subjects,
            unlabeled=pf.unlabeled, latency_us={}, source_id=frame.source_id,
        )

    def topology(self) -> list[SubjectTopology]:
        return [topology(self.skel)]


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class DaemonProcess:
    """``python -m vststream serve ...`` as a subprocess; its stdout lines are kept."""

    def __init__(self, *args: str, env: dict[str, str] | None = None) -> None:
        self.ws_port = free_port()
        self.args = ["serve", "--ws", f"127.0.0.1:{self.ws_port}", *args]
        full_env = {k: v for k, v in os.environ.items() if not k.startswith("VSTSTREAM_")}
        full_env.update(env or {})
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "vststream", *self.args],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=full_env, cwd=ROOT, text=True,
        )
        # drain the output continuously so a chatty daemon never blocks on a full pipe
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._drain, daemon=True)
        self._reader.start()

    def _drain(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.ws_port}"

    def wait_listening(self, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                self._reader.join(5)
                raise RuntimeError(f"daemon exited with {self.proc.returncode}:\n{''.join(self.lines)}")
            try:
                with socket.create_connection(("127.0.0.1", self.ws_port), timeout=0.2):
                    return
            except OSError:
                time.sleep(0.05)
        raise TimeoutError("daemon did not listen in time")

    def stop(self, timeout_s: float = 10.0) -> tuple[int, str]:
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(5)
        return self.proc.returncode, "".join(self.lines)


def echo_factory(skel: Skeleton) -> EchoProcessor:
    """Picklable factory of an EchoProcessor (for processing in a child process)."""
    return EchoProcessor(skel)


class FailingProcessor(EchoProcessor):
    """Raises on odd frames, dies (exits the process) on frame 13."""

    def process(self, frame: MarkerFrame) -> PoseFrame:
        if frame.frame == 13:
            os._exit(3)
        if frame.frame % 2:
            raise ValueError(f"odd frame {frame.frame}")
        return super().process(frame)


def failing_factory(skel: Skeleton) -> FailingProcessor:
    return FailingProcessor(skel)
