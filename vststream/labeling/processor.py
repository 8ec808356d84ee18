"""``FrameProcessor``: MarkerFrame in, PoseFrame out, for one or more subjects.

This is what the daemon (and ``vststream process``) calls once per capture frame::

    proc = FrameProcessor([("Demo", skel), ("Other", skel2)], rate_hz=240)
    pose_frame = proc.process(marker_frame)

With ``rate_hz=None`` (the daemon) the labeler's rate follows the stream's, measured from the frames'
capture times (``rate.py``), starting from ``LabelerConfig.rate_hz``.

It runs the labeler (``labeler.py``: prediction, two gated assignment rounds around the fit,
loss detection, re-acquisition, re-initialisation, boot) with the project's solver
(``vststream.solving.Solver``)
and packs the result into ``PoseFrame``/``SubjectPose`` records. ``latency_us`` gains ``label``
and ``solve`` (µs, ``time.perf_counter_ns``). It never raises for any frame content: an internal
failure is counted (``stats["errors"]``) and the frame is published with the last poses at
quality 0.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from vststream.frames import NO_ID, MarkerFrame, PoseFrame, SubjectPose
from vststream.kinematics.forward import forward, seg2parent
from vststream.kinematics.tree import Skeleton
from vststream.labeling.boot import SolverLike
from vststream.labeling.kernels import nb_finite_rows, nb_pose_markers, nb_unclaimed_rows
from vststream.labeling.labeler import Labeler, LabelerConfig, LabelResult
from vststream.labeling.rate import RateEstimator
from vststream.solving import Solver

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

log = logging.getLogger(__name__)

#: Largest subject count of one processor (a bound on per-frame work).
MAX_SUBJECTS = 16
#: Largest id a MarkerFrame may name (VSTM ids are 16-bit).
MAX_ID = 0xFFFF


def default_solver_factory(skel: Skeleton) -> SolverLike:
    """The project's solver (``vststream.solving.Solver``)."""
    solver: SolverLike = Solver(skel)
    return solver


def _split_label(name: str) -> tuple[str | None, str]:
    """'Subject:Marker' -> ('Subject', 'Marker'); 'Marker' -> (None, 'Marker')."""
    if ":" in name:
        subj, _, mk = name.rpartition(":")
        return subj, mk
    return None, name


class FrameProcessor:
    """Labels and solves every subject of a stream (see the module docstring)."""

    def __init__(
        self,
        subjects: Sequence[tuple[str, Skeleton]],
        *,
        rate_hz: float | None = None,
        config: LabelerConfig | None = None,
        solver_factory: Callable[[Skeleton], SolverLike] | None = None,
    ) -> None:
        subs = list(subjects)
        if len(subs) > MAX_SUBJECTS:
            raise ValueError(f"{len(subs)} subjects is over the limit of {MAX_SUBJECTS}")
        names = [n for n, _ in subs]
        if len(set(names)) != len(names):
            raise ValueError(f"subject names must be unique, got {names}")
        cfg = config or LabelerConfig()
        if rate_hz is not None and rate_hz > 0:
            from dataclasses import replace

            cfg = replace(cfg, rate_hz=float(rate_hz))
        #: None when the rate is given; else it follows the stream's (rate.py)
        self._rate: RateEstimator | None = None if rate_hz is not None and rate_hz > 0 else RateEstimator(cfg.rate_hz)
        self._factory = solver_factory or default_solver_factory
        self._labeler = Labeler(subs, self._factory, cfg)
        self._skeletons: list[tuple[str, Skeleton]] = subs
        self._id_cache: tuple[tuple[str, ...] | None, list[dict[int, int]]] = (None, [])
        self._errors = 0
        self._frames = 0
        self._static: list[dict[str, Any]] = []
        self._last_labels: list[IntArray] = [np.full(s.n_markers, -1, dtype=np.int64) for _, s in subs]
        self._last_subjects: tuple[SubjectPose, ...] = ()
        self._rebuild_static()

    # -- public API -----------------------------------------------------------------------
    @property
    def skeletons(self) -> list[tuple[str, Skeleton]]:
        return list(self._skeletons)

    def follow_rate(self) -> None:
        """From the next frame on, measure the stream's rate afresh (after a warm-up on other frames),
        starting from the rate in use."""
        self._rate = RateEstimator(self._labeler.config.rate_hz)

    @property
    def rate_hz(self) -> float:
        """The rate (Hz) the labeler converts its times with: given, or the stream's as measured."""
        return float(self._labeler.config.rate_hz)

    @property
    def stats(self) -> dict[str, int]:
        """Counters since start: ``frames``; ``boots`` (subjects initialised) and ``boot_attempts``;
        ``reinits`` (a tracked subject lost, booted again; ``root_reinits``, ``stuck_reinits`` and
        ``pose_reinits`` count three of the reasons; ``pose_repairs``: a fit turning a joint that far
        refitted instead, its labels kept); ``lost_events`` (a segment dropped because
        its residuals blew up); ``reacquisitions`` (a segment unseen for a while labeled again);
        ``segment_searches_found`` (lost groups found by the joint-centre search); ``ring_searches_found``
        (a Hinge-jointed segment found by its one marker in view, on its circle); ``root_matches_undone``
        (a root audit's cluster put back to its one label); ``audit_relabels``;
        ``lone_labels_taken`` (a group's only label, which nothing rigid confirmed, taken back by a
        rigid labeling of another group: a heel booted on the ankle's point);
        ``rigid_drops`` (labels breaking their rigid body's distances); ``swap_audits`` /
        ``swaps_fixed`` (a marker pair's exchange fitted / taken); ``order_ties`` (a swap pair's points
        found with only their order in doubt, left to its audit); ``rejected`` (labels dropped on
        residual); ``wrong_ids`` / ``wrong_ids_caught`` (ids that failed the gate and were relabeled);
        ``absurd_points``; ``errors`` (frames whose labeling failed internally, published at quality 0);
        ``subjects_tracking`` (now)."""
        out = dict(self._labeler.stats)
        out["errors"] = self._errors
        out["frames"] = self._frames
        out["wrong_ids_caught"] = out.get("wrong_ids", 0)
        out["subjects_tracking"] = sum(1 for t in self._labeler.tracks if t.status == 1)
        return out

    def reset_stats(self) -> None:
        """Zero ``stats`` and ``subject_stats`` (the daemon does, after its warm-up frames)."""
        self._labeler.reset_stats()
        self._errors = 0
        self._frames = 0
        self._last_subjects = ()

    def subject_stats(self) -> dict[str, dict[str, float]]:
        """Per subject: the labeler's ``SUBJECT_EVENTS`` counters since start, ``tracking`` (1 or
        0) and the ``quality`` of the last frame (0 before any). What the daemon's ``/metrics``
        shows per subject."""
        out: dict[str, dict[str, float]] = {}
        quality = {s.name: s.quality for s in self._last_subjects}
        for name, ev in self._labeler.subject_stats().items():
            row: dict[str, float] = dict(ev)
            row["quality"] = float(quality.get(name, 0.0))
            out[name] = row
        return out

    @property
    def last_labels(self) -> list[IntArray]:
        """Per subject, (M,) the index into the last frame's points given to each marker (-1 none)."""
        return [a.copy() for a in self._last_labels]

    def replace_subject(self, name: str, skel: Skeleton) -> None:
        """Swap the model of subject ``name`` (calibration); it boots again on the new model."""
        self._labeler.replace_subject(name, skel)
        self._skeletons = [(n, skel if n == name else s) for n, s in self._skeletons]
        self._id_cache = (None, [])
        self._last_labels = [np.full(s.n_markers, -1, dtype=np.int64) for _, s in self._skeletons]
        self._rebuild_static()

    def process(self, frame: MarkerFrame) -> PoseFrame:
        self._frames += 1
        latency: dict[str, int] = {}
        try:
            pts = np.asarray(frame.points, dtype=np.float64).reshape(-1, 3)
            finite, n_nonfinite = nb_finite_rows(pts)
            if n_nonfinite:
                pts = np.where(finite[:, None], pts, 1e12)  # never labeled (absurd), dropped below
            forced = self._forced(frame, pts.shape[0])
            if self._rate is not None:
                new_rate = self._rate.observe(int(frame.frame), int(frame.t_capture_us))
                if new_rate is not None:
                    log.info("stream rate %.1f Hz: the labeler's gates and times follow it", new_rate)
                    self._labeler.set_rate(new_rate)
            res = self._labeler.step(pts, frame=int(frame.frame), forced=forced)
            subjects = tuple(self._subject_pose(i, res, pts) for i in range(len(self._skeletons)))
            self._last_labels = [r.labels for r in res.subjects]
            unl = nb_unclaimed_rows(pts, res.claimed, finite)
            latency["label"] = res.label_ns // 1000
            latency["solve"] = res.solve_ns // 1000
        except Exception:  # the contract: no frame content may stop the stream
            self._errors += 1
            if self._errors <= 5 or self._errors % 1000 == 0:
                log.exception("frame %s: labeling failed (%d failures so far)", frame.frame, self._errors)
            subjects = tuple(self._fallback_pose(i) for i in range(len(self._skeletons)))
            self._last_labels = [np.full(s.n_markers, -1, dtype=np.int64) for _, s in self._skeletons]
            unl = np.zeros((0, 3))
            latency.setdefault("label", 0)
            latency.setdefault("solve", 0)
        self._last_subjects = subjects
        return PoseFrame(
            frame=int(frame.frame),
            t_capture_us=int(frame.t_capture_us),
            t_receive_us=int(frame.t_receive_us),
            subjects=subjects,
            unlabeled=np.ascontiguousarray(unl, dtype=np.float64).reshape(-1, 3),
            latency_us=latency,
            source_id=frame.source_id,
        )

    # -- internals ------------------------------------------------------------------------
    def _rebuild_static(self) -> None:
        self._static = []
        for _, skel in self._skeletons:
            parents = tuple(None if p < 0 else skel.segment_names[int(p)] for p in skel.parent)
            poses = forward(skel, skel.zero_state())
            rel_R, rel_t = seg2parent(skel, poses.seg2world_R[0], poses.seg2world_t[0])
            self._static.append(
                {
                    "parents": parents,
                    "rest_q": skel.zero_state(),
                    "rest_R": poses.seg2world_R[0],
                    "rest_t": poses.seg2world_t[0],
                    "rest_rel_R": rel_R,
                    "rest_rel_t": rel_t,
                }
            )

    def _id_maps(self, labels: tuple[str, ...] | None) -> list[dict[int, int]]:
        if self._id_cache[0] is labels and self._id_cache[1]:
            return self._id_cache[1]
        maps: list[dict[int, int]] = [{} for _ in self._skeletons]
        if labels is not None:
            single = len(self._skeletons) == 1
            for pid, full in enumerate(labels[: MAX_ID + 1]):
                subj, mk = _split_label(str(full).strip())
                for k, (name, skel) in enumerate(self._skeletons):
                    if subj is not None and subj != name and not single:
                        continue
                    if mk in skel.marker_names:
                        maps[k][pid] = skel.marker_names.index(mk)
                        break
        self._id_cache = (labels, maps)
        return maps

    def _forced(self, frame: MarkerFrame, n: int) -> list[IntArray | None] | None:
        ids = frame.ids
        if ids is None or frame.labels is None:
            return None
        ids_a = np.asarray(ids, dtype=np.int64).reshape(-1)
        if ids_a.shape[0] != n:
            return None
        maps = self._id_maps(frame.labels)
        out: list[IntArray | None] = []
        for k, (_, skel) in enumerate(self._skeletons):
            f = np.full(skel.n_markers, -1, dtype=np.int64)
            mp = maps[k]
            if mp:
                for j in np.flatnonzero((ids_a != NO_ID) & (ids_a >= 0)):
                    mk = mp.get(int(ids_a[j]))
                    if mk is not None and f[mk] < 0:
                        f[mk] = j
            out.append(f if (f >= 0).any() else None)
        return out

    def _subject_pose(self, i: int, res: LabelResult, pts: FloatArray) -> SubjectPose:
        name, skel = self._skeletons[i]
        sr = res.subjects[i]
        st = self._static[i]
        m = skel.n_markers
        lab = sr.labels
        fit = sr.fit
        if fit is None:
            markers = np.full((m, 3), np.nan)
            lm = lab >= 0
            markers[lm] = pts[lab[lm]]
            return SubjectPose(
                name=name,
                segment_names=skel.segment_names,
                segment_parents=st["parents"],
                seg2world_R=st["rest_R"].copy(),
                seg2world_t=st["rest_t"].copy(),
                seg2parent_R=st["rest_rel_R"].copy(),
                seg2parent_t=st["rest_rel_t"].copy(),
                occluded=np.ones(skel.n_segments, dtype=bool),
                q=st["rest_q"].copy(),
                marker_names=skel.marker_names,
                markers=markers,
                residuals=np.full(m, np.nan),
                quality=0.0,
                residual_mm=float("nan"),
            )
        markers, resid, rms = nb_pose_markers(np.ascontiguousarray(lab, dtype=np.int64), pts,
                                              np.ascontiguousarray(fit.model_markers, dtype=np.float64))
        occluded = np.asarray(fit.occluded, dtype=bool).copy()
        quality = float(fit.quality) if sr.tracking else 0.0
        if not sr.tracking:
            occluded[:] = True
        return SubjectPose(
            name=name,
            segment_names=skel.segment_names,
            segment_parents=st["parents"],
            seg2world_R=np.asarray(fit.seg2world_R, dtype=np.float64),
            seg2world_t=np.asarray(fit.seg2world_t, dtype=np.float64),
            seg2parent_R=np.asarray(fit.seg2parent_R, dtype=np.float64),
            seg2parent_t=np.asarray(fit.seg2parent_t, dtype=np.float64),
            occluded=occluded,
            q=np.asarray(fit.q, dtype=np.float64),
            marker_names=skel.marker_names,
            markers=markers,
            residuals=resid,
            quality=min(max(quality, 0.0), 1.0),
            residual_mm=float(rms),
        )

    def _fallback_pose(self, i: int) -> SubjectPose:
        name, skel = self._skeletons[i]
        st = self._static[i]
        m = skel.n_markers
        tr = self._labeler.tracks[i] if i < len(self._labeler.tracks) else None
        fit = tr.fit if tr is not None else None
        if fit is not None:
            seg_R = np.asarray(fit.seg2world_R, dtype=np.float64)
            seg_t = np.asarray(fit.seg2world_t, dtype=np.float64)
            rel_R = np.asarray(fit.seg2parent_R, dtype=np.float64)
            rel_t = np.asarray(fit.seg2parent_t, dtype=np.float64)
            q = np.asarray(fit.q, dtype=np.float64)
        else:
            seg_R, seg_t, rel_R, rel_t, q = st["rest_R"], st["rest_t"], st["rest_rel_R"], st["rest_rel_t"], st["rest_q"]
        return SubjectPose(
            name=name,
            segment_names=skel.segment_names,
            segment_parents=st["parents"],
            seg2world_R=seg_R.copy(),
            seg2world_t=seg_t.copy(),
            seg2parent_R=rel_R.copy(),
            seg2parent_t=rel_t.copy(),
            occluded=np.ones(skel.n_segments, dtype=bool),
            q=q.copy(),
            marker_names=skel.marker_names,
            markers=np.full((m, 3), np.nan),
            residuals=np.full(m, np.nan),
            quality=0.0,
            residual_mm=float("nan"),
        )
