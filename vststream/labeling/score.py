"""Scoring a labeling against ground truth (simulator truth, or a C3D file's own labels).

Metric definitions (DESIGN.md section 5, notes/algorithms.md 7.4), per subject, per frame:

- a *visible* marker has a point in the cloud; it is **correct** when the labeler gave it that
  point, **wrong** when it gave it another point, **missed** when it gave it none; a marker that
  is not visible but got a point is a **false label** (a ghost or another marker taken);
- a **loss event** is a segment with visible markers none of which is labeled correctly for at
  least ``loss_frames`` consecutive frames; it is **recovered** when a visible marker of it is
  labeled correctly again; an event still open at the end is **unrecovered**;
- marker error: model markers of the fit against the noiseless true markers (mm RMS), and
  segment orientation error: geodesic angle between fitted and true segment rotations (deg).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(slots=True)
class SubjectScore:
    n_segments: int
    marker_segment: IntArray
    loss_frames: int = 24
    visible: int = 0
    correct: int = 0
    wrong: int = 0
    missed: int = 0
    false_labels: int = 0
    frames: int = 0
    loss_events: int = 0
    recovered: int = 0
    recovery_frames: list[int] = field(default_factory=list)
    marker_sq: float = 0.0
    marker_n: int = 0
    orient_deg: list[float] = field(default_factory=list)
    _bad_run: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    _in_loss: BoolArray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def __post_init__(self) -> None:
        self._bad_run = np.zeros(self.n_segments, dtype=np.int64)
        self._in_loss = np.zeros(self.n_segments, dtype=bool)

    def add_labels(self, got: IntArray, want: IntArray) -> None:
        """got: (M,) point index the labeler gave each marker (-1 none); want: the true point (-1 not visible)."""
        vis = want >= 0
        ok = vis & (got == want)
        self.frames += 1
        self.visible += int(vis.sum())
        self.correct += int(ok.sum())
        self.wrong += int(np.sum(vis & (got >= 0) & (got != want)))
        self.missed += int(np.sum(vis & (got < 0)))
        self.false_labels += int(np.sum(~vis & (got >= 0)))
        seg_vis = np.bincount(self.marker_segment[vis], minlength=self.n_segments) > 0
        seg_ok = np.bincount(self.marker_segment[ok], minlength=self.n_segments) > 0
        bad = seg_vis & ~seg_ok
        good = seg_ok
        back = self._in_loss & good
        if back.any():
            self.recovered += int(back.sum())
            self.recovery_frames.extend(self._bad_run[back].tolist())
            self._in_loss &= ~back
        self._bad_run = np.where(bad, self._bad_run + 1, np.where(good, 0, self._bad_run))
        new = bad & ~self._in_loss & (self._bad_run >= self.loss_frames)
        self.loss_events += int(new.sum())
        self._in_loss |= new

    def add_pose(self, model_markers: FloatArray, true_markers: FloatArray, fit_R: FloatArray, true_R: FloatArray) -> None:
        d = model_markers - true_markers
        self.marker_sq += float(np.sum(d * d))
        self.marker_n += int(d.shape[0])
        rel = np.einsum("sji,sjk->sik", fit_R, true_R)
        tr = np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
        self.orient_deg.extend(np.degrees(np.arccos(tr)).tolist())

    @property
    def unrecovered(self) -> int:
        return int(self._in_loss.sum())

    def summary(self) -> dict[str, float]:
        v = max(self.visible, 1)
        return {
            "frames": float(self.frames),
            "correct_pct": 100.0 * self.correct / v,
            "wrong_pct": 100.0 * self.wrong / v,
            "missed_pct": 100.0 * self.missed / v,
            "false_labels": float(self.false_labels),
            "loss_events": float(self.loss_events),
            "recovered": float(self.recovered),
            "unrecovered": float(self.unrecovered),
            "marker_rms_mm": float(np.sqrt(self.marker_sq / max(self.marker_n, 1))),
            "orient_mean_deg": float(np.mean(self.orient_deg)) if self.orient_deg else float("nan"),
            "orient_p99_deg": float(np.percentile(self.orient_deg, 99)) if self.orient_deg else float("nan"),
        }


def wanted_points(point_subject: IntArray, point_marker: IntArray, subject: int, n_markers: int) -> IntArray:
    """(M,) the true point index of each marker of ``subject`` (-1 when not in the cloud)."""
    want = np.full(n_markers, -1, dtype=np.int64)
    sel = np.flatnonzero(point_subject == subject)
    want[point_marker[sel]] = sel
    return want


def noise_floor_mm(noise_mm: float, n_dof: int, n_visible: float) -> float:
    """Expected RMS (3D, per marker) of a least-squares fit's model markers vs truth: σ·√(D / M_vis)."""
    return float(noise_mm * np.sqrt(n_dof / max(n_visible, 1.0)))
