"""``Simulator``: subjects + ``SimConfig`` -> ``SimFrame`` s with their ground truth.

``Simulator(skeletons, config).frame(i)`` is a pure function of (models, config, i): the motion
is closed-form in time and every random draw comes from a generator seeded by (seed, block of
i), so ``frame(5000)`` computed first equals the 5000th frame of an iteration. Frames are
computed ``BLOCK_FRAMES`` at a time (forward kinematics of a batch costs about what one frame
costs), which is what makes a 1 kHz emitter affordable in numpy.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import orjson

from vststream.errors import ConfigError
from vststream.frames import MAX_POINTS, NO_ID, MarkerFrame, now_us
from vststream.geometry.rotations import matrix_to_quat
from vststream.kinematics.forward import forward
from vststream.kinematics.tree import Skeleton
from vststream.sim.markers import (
    BurstOcclusion,
    PersistentNearGhosts,
    SoftTissue,
    near_ghosts,
    static_reflections,
    uniform_ghosts,
)
from vststream.sim.motion import (
    EllipsePath,
    FourierSeries,
    MotionPlan,
    Placement,
    RootPath,
    analyse_body,
    build_plan,
)
from vststream.sim.scenarios import SimConfig

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

#: Frames computed together (one batched forward kinematics per subject).
BLOCK_FRAMES = 128
#: Computed blocks kept for random access.
BLOCK_CACHE = 2
#: Stride length as a multiple of hip height (normal adult gait).
STRIDE_PER_LEG = 1.45
#: Margin between a walking path (lanes included) and the volume's edge (mm).
PATH_MARGIN_MM = 800.0
#: Margin between a standing subject and the volume's edge (mm).
STAND_MARGIN_MM = 600.0
#: Smallest distance between two subjects placed at random (mm).
MIN_SEPARATION_MM = 900.0


@dataclass(frozen=True, slots=True, kw_only=True)
class SubjectTruth:
    """What one subject really did in one frame.

    q: (D,) joint state (layout of ``vststream.kinematics.Skeleton``).
    seg2world_R: (S, 3, 3); seg2world_t: (S, 3) mm.
    markers: (M, 3) mm, noiseless marker positions (forward kinematics of q).
    soft_tissue: (M, 3) mm, the skin offset added to each marker (world frame).
    visible: (M,) bool, markers present in the cloud.
    """

    name: str
    q: FloatArray
    seg2world_R: FloatArray
    seg2world_t: FloatArray
    markers: FloatArray
    soft_tissue: FloatArray
    visible: BoolArray


@dataclass(frozen=True, slots=True, kw_only=True)
class SimFrame:
    """One simulated capture frame.

    index: position in the simulation (0-based); frame: frame number (``first_frame + index``).
    points: (N, 3) mm world, the cloud as a camera system would send it (shuffled unless told).
    point_subject, point_marker: (N,) int64, the truth of each point: subject index and marker
        index in that subject's model, -1/-1 for a ghost.
    subjects: per subject the truth. n_ghosts: ghost points in ``points``.
    """

    index: int
    frame: int
    t_capture_us: int
    points: FloatArray
    point_subject: IntArray
    point_marker: IntArray
    subjects: tuple[SubjectTruth, ...]
    subject_names: tuple[str, ...]
    marker_names: tuple[tuple[str, ...], ...]
    segment_names: tuple[tuple[str, ...], ...]
    n_ghosts: int

    @property
    def truth(self) -> dict[str, Any]:
        """``truth_record(self)``: the JSON-ready ground truth of this frame."""
        return truth_record(self)

    def labels(self) -> list[str | None]:
        """Per point ``Subject:Marker`` (``Marker`` alone with one subject), None for ghosts."""
        one = len(self.subject_names) == 1
        out: list[str | None] = []
        for s, m in zip(self.point_subject.tolist(), self.point_marker.tolist(), strict=True):
            if s < 0:
                out.append(None)
            else:
                mk = self.marker_names[s][m]
                out.append(mk if one else f"{self.subject_names[s]}:{mk}")
        return out

    def to_marker_frame(self, *, with_ids: bool = False, source_id: str = "sim", t_receive_us: int | None = None) -> MarkerFrame:
        """The cloud as a ``MarkerFrame``. ``with_ids`` gives every real point an id (its marker's
        index in the concatenation of all subjects' markers, names in ``labels``; ``NO_ID`` for
        ghosts), as a labeled source would."""
        ids = None
        names = None
        if with_ids:
            offsets = np.cumsum([0] + [len(m) for m in self.marker_names])
            real = self.point_subject >= 0
            ids = np.full(self.points.shape[0], NO_ID, dtype=np.int64)
            ids[real] = offsets[self.point_subject[real]] + self.point_marker[real]
            one = len(self.subject_names) == 1
            names = tuple(
                mk if one else f"{sn}:{mk}" for sn, mks in zip(self.subject_names, self.marker_names, strict=True) for mk in mks
            )
        return MarkerFrame(
            points=self.points,
            ids=ids,
            frame=self.frame,
            t_capture_us=self.t_capture_us,
            t_receive_us=now_us() if t_receive_us is None else int(t_receive_us),
            source_id=source_id,
            labels=names,
        )


def truth_record(f: SimFrame) -> dict[str, Any]:
    """One JSON-ready line of ground truth (``simulators/emit.py --truth``)::

        {"frame": 12, "t_capture_us": 50000, "n_points": 44, "n_ghosts": 5,
         "labels": ["LASI", null, ...],              # per point, in the order sent
         "subject": [0, -1, ...], "marker": [3, -1, ...],
         "subjects": [{"name": "Body", "q": [...],
                       "segments": {"Pelvis": {"p": [x, y, z], "q": [x, y, z, w]}, ...},
                       "occluded": ["LTOE", ...]}]}

    Positions in mm, quaternions (x, y, z, w), q as in the model's joint-state layout."""
    subjects = []
    for si, st in enumerate(f.subjects):
        quat = matrix_to_quat(st.seg2world_R).tolist()
        segs = {name: {"p": p, "q": qq} for name, p, qq in zip(f.segment_names[si], st.seg2world_t.tolist(), quat, strict=True)}
        names = f.marker_names[si]
        hidden = [names[k] for k in np.flatnonzero(~st.visible).tolist()]
        subjects.append({"name": st.name, "q": st.q.tolist(), "segments": segs, "occluded": hidden})
    return {
        "frame": f.frame,
        "t_capture_us": f.t_capture_us,
        "n_points": int(f.points.shape[0]),
        "n_ghosts": f.n_ghosts,
        "labels": f.labels(),
        "subject": f.point_subject.tolist(),
        "marker": f.point_marker.tolist(),
        "subjects": subjects,
    }


def truth_json(f: SimFrame) -> bytes:
    """``truth_record(f)`` as one JSON line (with the newline), for a ``--truth`` file."""
    out: bytes = orjson.dumps(truth_record(f)) + b"\n"
    return out


@dataclass(frozen=True, slots=True)
class _Block:
    t: FloatArray  # (B,) s
    q: tuple[FloatArray, ...]  # per subject (B, D)
    seg_R: tuple[FloatArray, ...]  # per subject (B, S, 3, 3)
    seg_t: tuple[FloatArray, ...]  # per subject (B, S, 3)
    true: FloatArray  # (B, Mt, 3)
    sta: FloatArray  # (B, Mt, 3) world
    seen: FloatArray  # (B, Mt, 3) true + sta + noise
    visible: BoolArray  # (B, Mt)
    ghosts: FloatArray  # (B, G, 3)
    keys: FloatArray  # (B, Mt + G) shuffle keys


def _frozen(a: npt.NDArray[Any]) -> npt.NDArray[Any]:
    a.setflags(write=False)
    return a


class Simulator:
    """Subjects moving through a scenario, seen by a simulated camera system.

    ``skeletons``: one ``Skeleton`` (repeated ``config.subject_count`` times, numbered names
    when more than one) or a sequence of (name, skeleton) pairs, one per subject.
    """

    def __init__(self, skeletons: Sequence[tuple[str, Skeleton]] | Skeleton, config: SimConfig | None = None) -> None:
        cfg = SimConfig() if config is None else config
        self.config = cfg
        if isinstance(skeletons, Skeleton):
            pairs = [(skeletons.name, skeletons)]
        else:
            pairs = [(str(n), s) for n, s in skeletons]
            if not pairs:
                raise ValueError("Simulator needs at least one subject")
        if len(pairs) == 1 and cfg.subject_count > 1:
            name, sk = pairs[0]
            pairs = [(f"{name}{k + 1}", sk) for k in range(cfg.subject_count)]
        names = [n for n, _ in pairs]
        if len(set(names)) != len(names):
            raise ValueError(f"subject names must be unique, got {names}")
        self.subject_names: tuple[str, ...] = tuple(names)
        self.skeletons: tuple[Skeleton, ...] = tuple(s for _, s in pairs)
        self.marker_names = tuple(s.marker_names for s in self.skeletons)
        self.segment_names = tuple(s.segment_names for s in self.skeletons)
        n_mk = [s.n_markers for s in self.skeletons]
        n_sg = [s.n_segments for s in self.skeletons]
        self._mk_off = np.cumsum([0, *n_mk])
        self._sg_off = np.cumsum([0, *n_sg])
        self.n_markers_total = int(self._mk_off[-1])
        self.marker_subject = np.concatenate([np.full(m, k, dtype=np.int64) for k, m in enumerate(n_mk)] or [np.zeros(0, np.int64)])
        self.marker_index = np.concatenate([np.arange(m, dtype=np.int64) for m in n_mk] or [np.zeros(0, np.int64)])
        self.marker_segment = np.concatenate(
            [s.marker_segment + self._sg_off[k] for k, s in enumerate(self.skeletons)] or [np.zeros(0, np.int64)]
        )
        extra = cfg.ghosts + cfg.ghosts_near + cfg.reflections
        if self.n_markers_total + extra > MAX_POINTS:
            raise ConfigError(
                [f"sim: {self.n_markers_total} markers + {extra} ghosts per frame is over MAX_POINTS ({MAX_POINTS})"]
            )
        self.plans: tuple[MotionPlan, ...] = self._make_plans()
        self._sta = (
            SoftTissue.create(np.random.default_rng([cfg.seed, 3]), self.marker_segment, cfg.soft_tissue_mm)
            if cfg.soft_tissue_mm > 0.0 and self.n_markers_total
            else None
        )
        self.occlusion: BurstOcclusion | None = None
        if cfg.occlusion > 0.0 and cfg.occlusion_mode == "bursty":
            self.occlusion = BurstOcclusion(
                cfg.seed,
                self.marker_segment,
                cfg.occlusion,
                median_ms=cfg.burst_ms,
                sigma=cfg.burst_sigma,
                min_ms=cfg.burst_min_ms,
                max_ms=cfg.burst_max_ms,
                share=cfg.burst_marker_share,
            )
        self._persistent = (
            PersistentNearGhosts(cfg.seed, cfg.ghosts_near, self.n_markers_total, cfg.ghost_persist_ms / 1000.0, cfg.ghost_near_mm)
            if cfg.ghosts_near and cfg.ghost_persist_ms > 0.0
            else None
        )
        self._reflections = static_reflections(cfg.seed, cfg.reflections, cfg.volume_mm)
        self._blocks: OrderedDict[int, _Block] = OrderedDict()
        self._drops: OrderedDict[int, BoolArray] = OrderedDict()

    # ---------------------------------------------------------------- placement and motion

    def _make_plans(self) -> tuple[MotionPlan, ...]:
        cfg = self.config
        n = len(self.skeletons)
        rng = np.random.default_rng([cfg.seed, 2])
        bodies = [analyse_body(s) for s in self.skeletons]
        vx, vy, _ = cfg.volume_mm
        paths: list[RootPath] = []
        strides: list[float | None] = [None] * n
        if cfg.scenario in {"walk", "two"}:
            # pairs walk side by side (lanes ±spacing/2), pairs follow each other round the path
            groups = (n + 1) // 2
            half = 0.5 * cfg.subject_spacing_mm if n > 1 else 0.0
            a = max(300.0, min(3000.0, vx / 2.0 - PATH_MARGIN_MM - half))
            b = max(300.0, min(2000.0, vy / 2.0 - PATH_MARGIN_MM - half))
            half = min(half, 0.8 * min(a, b) ** 2 / max(a, b))  # the inner lane must not loop
            direction = 1 if rng.random() < 0.5 else -1
            s0 = float(rng.uniform(0.0, 1.0))
            perimeter = EllipsePath.create(np.zeros(2), a, b, cfg.walk_speed_mm_s).perimeter_mm
            for k in range(n):
                g, j = divmod(k, 2)
                lane = 0.0 if (g == groups - 1 and n % 2 == 1) else (half if j == 0 else -half)
                start = (s0 + g / groups) * perimeter
                paths.append(EllipsePath.create(np.zeros(2), a, b, cfg.walk_speed_mm_s, s0_mm=start, direction=direction, lane_mm=lane))
                stride_mm = STRIDE_PER_LEG * bodies[k].leg_length_mm
                strides[k] = cfg.walk_speed_mm_s / stride_mm if cfg.walk_speed_mm_s > 0 else 1.0
        elif cfg.scenario == "boot" and cfg.start_xy_mm is None:
            placed: list[FloatArray] = []
            for _ in range(n):
                xy = np.zeros(2)
                for _try in range(200):
                    xy = np.array([rng.uniform(-1.0, 1.0) * (vx / 2.0 - STAND_MARGIN_MM), rng.uniform(-1.0, 1.0) * (vy / 2.0 - STAND_MARGIN_MM)])
                    if all(float(np.linalg.norm(xy - o)) >= MIN_SEPARATION_MM for o in placed):
                        break
                placed.append(xy)
                heading = math.radians(cfg.heading_deg) if cfg.heading_deg is not None else float(rng.uniform(-math.pi, math.pi))
                paths.append(Placement(xy, heading))
        else:
            base = np.asarray(cfg.start_xy_mm if cfg.start_xy_mm is not None else (0.0, 0.0), dtype=np.float64)
            if cfg.heading_deg is not None:
                heading = math.radians(cfg.heading_deg)
            elif cfg.scenario == "boot":
                heading = float(rng.uniform(-math.pi, math.pi))
            else:
                heading = 0.0
            left = np.array([-math.sin(heading), math.cos(heading)])
            for k in range(n):
                paths.append(Placement(base + left * (k - (n - 1) / 2.0) * cfg.subject_spacing_mm, heading))
        plans = []
        cache: dict[tuple[int, str, float], FourierSeries] = {}
        for k, sk in enumerate(self.skeletons):
            plans.append(
                build_plan(
                    sk,
                    cfg.scenario,
                    paths[k],
                    np.random.default_rng([cfg.seed, 1, k]),
                    body=bodies[k],
                    kick_speed=cfg.kick_speed,
                    stride_hz=strides[k],
                    cache=cache,
                )
            )
        return tuple(plans)

    def joint_states(self, t_s: npt.ArrayLike) -> list[FloatArray]:
        """True joint states of every subject at times t_s (B,) seconds: a list of (B, D)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        return [p.joint_states(t) for p in self.plans]

    # ---------------------------------------------------------------- frames

    def __len__(self) -> int:
        if self.config.frames is None:
            raise TypeError("an endless simulation has no length (config.frames is None)")
        return self.config.frames

    def t_capture_us(self, i: int) -> int:
        return self.config.t0_us + round(i * 1e6 / self.config.rate_hz)

    def _block(self, k: int) -> _Block:
        hit = self._blocks.get(k)
        if hit is not None:
            self._blocks.move_to_end(k)
            return hit
        blk = self._compute_block(k)
        self._blocks[k] = blk
        while len(self._blocks) > BLOCK_CACHE:
            self._blocks.popitem(last=False)
        return blk

    def _compute_block(self, k: int) -> _Block:
        cfg = self.config
        idx = np.arange(k * BLOCK_FRAMES, (k + 1) * BLOCK_FRAMES, dtype=np.float64)
        t = idx / cfg.rate_hz
        qs, rs, ts, mks = [], [], [], []
        for plan in self.plans:
            q = plan.joint_states(t)
            poses = forward(plan.skel, q)
            qs.append(_frozen(q))
            rs.append(_frozen(poses.seg2world_R))
            ts.append(_frozen(poses.seg2world_t))
            mks.append(poses.markers)
        b = BLOCK_FRAMES
        mt = self.n_markers_total
        true = np.concatenate(mks, axis=1) if mks else np.zeros((b, 0, 3))
        marker_r = np.concatenate(rs, axis=1)[:, self.marker_segment] if mt else np.zeros((b, 0, 3, 3))
        sta = np.einsum("bmij,bmj->bmi", marker_r, self._sta(t)) if self._sta is not None else np.zeros_like(true)
        rng = np.random.default_rng([cfg.seed, 5, k + (1 << 40)])
        noise = rng.standard_normal((b, mt, 3)) * cfg.noise_mm
        seen = true + sta + noise
        u = rng.random((b, mt))
        if cfg.occlusion <= 0.0:
            visible = np.ones((b, mt), dtype=bool)
        elif cfg.occlusion_mode == "random":
            visible = u >= cfg.occlusion
        else:
            assert self.occlusion is not None
            visible = ~self.occlusion.hidden(t)
        parts = [uniform_ghosts(rng, (b, cfg.ghosts), cfg.volume_mm)]
        if cfg.ghosts_near and self._persistent is None:
            parts.append(near_ghosts(rng, true + sta, visible, cfg.ghosts_near, cfg.ghost_near_mm))
        elif self._persistent is not None:
            parts.append(self._persistent(t, true + sta, marker_r))
        if cfg.reflections:
            parts.append(self._reflections[None] + rng.standard_normal((b, cfg.reflections, 3)) * cfg.noise_mm)
        ghosts = np.concatenate(parts, axis=1)
        keys = rng.random((b, mt + ghosts.shape[1]))
        return _Block(
            t=_frozen(t),
            q=tuple(qs),
            seg_R=tuple(rs),
            seg_t=tuple(ts),
            true=_frozen(true),
            sta=_frozen(sta),
            seen=_frozen(seen),
            visible=_frozen(visible),
            ghosts=_frozen(ghosts),
            keys=_frozen(keys),
        )

    def frame(self, i: int) -> SimFrame:
        """Frame i (0-based), computed on its own or from the cache."""
        cfg = self.config
        if i < 0 or (cfg.frames is not None and i >= cfg.frames):
            raise IndexError(f"frame {i} is outside the simulation (frames={cfg.frames})")
        blk = self._block(i // BLOCK_FRAMES)
        j = i % BLOCK_FRAMES
        vis = blk.visible[j]
        idx = np.flatnonzero(vis)
        g = blk.ghosts.shape[1]
        pts = np.concatenate([blk.seen[j, idx], blk.ghosts[j]], axis=0)
        subj = np.concatenate([self.marker_subject[idx], np.full(g, -1, dtype=np.int64)])
        mk = np.concatenate([self.marker_index[idx], np.full(g, -1, dtype=np.int64)])
        if cfg.shuffle and pts.shape[0] > 1:
            kk = np.concatenate([blk.keys[j, idx], blk.keys[j, self.n_markers_total :]])
            order = np.argsort(kk, kind="stable")
            pts, subj, mk = pts[order], subj[order], mk[order]
        subjects = []
        for s in range(len(self.skeletons)):
            a, e = int(self._mk_off[s]), int(self._mk_off[s + 1])
            subjects.append(
                SubjectTruth(
                    name=self.subject_names[s],
                    q=blk.q[s][j],
                    seg2world_R=blk.seg_R[s][j],
                    seg2world_t=blk.seg_t[s][j],
                    markers=blk.true[j, a:e],
                    soft_tissue=blk.sta[j, a:e],
                    visible=vis[a:e],
                )
            )
        return SimFrame(
            index=i,
            frame=cfg.first_frame + i,
            t_capture_us=self.t_capture_us(i),
            points=np.ascontiguousarray(pts),
            point_subject=subj,
            point_marker=mk,
            subjects=tuple(subjects),
            subject_names=self.subject_names,
            marker_names=self.marker_names,
            segment_names=self.segment_names,
            n_ghosts=g,
        )

    def delivered(self, i: int) -> bool:
        """False for a frame the simulated camera system drops (``config.drop_frames``)."""
        p = self.config.drop_frames
        if p <= 0.0:
            return True
        k = i // BLOCK_FRAMES
        hit = self._drops.get(k)
        if hit is None:
            hit = np.random.default_rng([self.config.seed, 6, k + (1 << 40)]).random(BLOCK_FRAMES) >= p
            self._drops[k] = hit
            while len(self._drops) > BLOCK_CACHE:
                self._drops.popitem(last=False)
        return bool(hit[i % BLOCK_FRAMES])

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[SimFrame]:
        """Delivered frames from start up to stop (exclusive; default: the end, or forever)."""
        end = self.config.frames if stop is None else (stop if self.config.frames is None else min(stop, self.config.frames))
        i = start
        while end is None or i < end:
            if self.delivered(i):
                yield self.frame(i)
            i += 1

    def __iter__(self) -> Iterator[SimFrame]:
        return self.frames()
