"""Named scenarios and the ``SimConfig`` record that selects one and its faults.

A scenario is a motion (``vststream.sim.motion``); the faults (noise, soft tissue, occlusion,
ghosts, shuffling) are orthogonal settings of ``SimConfig``. ``PRESETS`` name the
configurations the labeler and solver are measured on (issue 4), so a benchmark, a test and
``simulators/emit.py`` can all say ``preset("target")`` and mean the same thing.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from vststream.errors import ConfigError

#: Scenario name -> one line for humans (``vststream sources``, ``emit.py --help``).
SCENARIOS: dict[str, str] = {
    "neutral": "standing at the neutral pose with a small postural sway",
    "walk": "walking at ~1.2 m/s around an ellipse inside the volume: pelvis bob, list and turn, legs and arms in phase",
    "rom": "range of motion: the root, then every segment in turn, swept by up to its prior spread",
    "kicks": "standing, kicking left and right in turn: hip and knee speeds of 15-30 rad/s",
    "boot": "standing near the neutral pose anywhere in the volume, facing any direction",
    "two": "two subjects walking side by side about 1 m apart",
}

OCCLUSION_MODES = ("random", "bursty")

#: Largest ghost count per frame (a bound; MAX_POINTS in vststream.frames is the hard one).
MAX_GHOSTS = 1000
#: Largest number of subjects in one simulation.
MAX_SUBJECTS = 16


@dataclass(frozen=True, slots=True, kw_only=True)
class SimConfig:
    """Everything that makes a simulation; same config and seed -> the same frames, bit for bit.

    scenario: one of ``SCENARIOS``.
    rate_hz: capture rate. frames: how many frames (None = endless).
    noise_mm: Gaussian noise, standard deviation per axis (mm).
    soft_tissue_mm: RMS per axis of slowly varying (0.2-1.5 Hz) marker offsets in the segment
        frame, 60 % shared by the markers of a segment, 40 % each marker's own.
    occlusion: fraction of marker-frames hidden, in [0, 0.95].
    occlusion_mode: ``random`` (each marker, each frame, independently) or ``bursty`` (bursts
        on one segment that hide each of its markers with probability ``burst_marker_share``,
        lengths log-normal with median ``burst_ms`` and log-sd ``burst_sigma``, clipped to
        [``burst_min_ms``, ``burst_max_ms``]; started at random so the hidden fraction of every
        marker is ``occlusion``).
    ghosts: points per frame uniform in the volume. ghosts_near: points per frame at
        ``ghost_near_mm`` (min, max) from a random visible marker (the hard case); with
        ``ghost_persist_ms`` > 0 each near ghost follows one marker (visible or not) at a fixed
        offset in its segment frame for that long, then moves to another.
    reflections: fixed points in the volume, present in every frame (static reflections).
    shuffle: points in random order (True) or markers first in model order, then ghosts.
    seed: the seed of everything random.
    subjects: how many subjects when one model is given (the same model under numbered names);
        ``two`` makes it at least 2. subject_spacing_mm: side-by-side distance between subjects.
    start_xy_mm, heading_deg: where the subject stands and faces (neutral, rom, kicks, boot);
        None = the volume centre facing +X, or anywhere / any heading for ``boot``.
    volume_mm: capture volume (x, y, z) extents; centred on the origin in x and y, z from the floor.
    walk_speed_mm_s: walking speed. kick_speed: kick speed scale (1 = hip ~16 rad/s, knee ~19 rad/s).
    drop_frames: fraction of frames the camera system never delivers (frame numbers jump);
        iteration and the sim source skip them, ``Simulator.frame(i)`` still computes them.
    t0_us: capture time of frame 0; first_frame: frame number of frame 0.
    """

    scenario: str = "walk"
    rate_hz: float = 240.0
    frames: int | None = None
    noise_mm: float = 1.0
    soft_tissue_mm: float = 0.0
    occlusion: float = 0.0
    occlusion_mode: str = "bursty"
    burst_ms: float = 120.0
    burst_sigma: float = 0.6
    burst_min_ms: float = 20.0
    burst_max_ms: float = 600.0
    burst_marker_share: float = 0.75
    ghosts: int = 0
    ghosts_near: int = 0
    ghost_near_mm: tuple[float, float] = (10.0, 30.0)
    ghost_persist_ms: float = 0.0
    reflections: int = 0
    shuffle: bool = True
    seed: int = 1
    subjects: int = 1
    subject_spacing_mm: float = 1000.0
    start_xy_mm: tuple[float, float] | None = None
    heading_deg: float | None = None
    volume_mm: tuple[float, float, float] = (8000.0, 6000.0, 2500.0)
    walk_speed_mm_s: float = 1200.0
    kick_speed: float = 1.0
    drop_frames: float = 0.0
    t0_us: int = 0
    first_frame: int = 0

    def __post_init__(self) -> None:
        problems = self.problems()
        if problems:
            raise ConfigError(problems)

    def problems(self) -> list[str]:
        p: list[str] = []

        def finite(name: str, v: float) -> bool:
            if not math.isfinite(v):
                p.append(f"sim.{name}: {v!r} is not a finite number")
                return False
            return True

        if self.scenario not in SCENARIOS:
            p.append(f"sim.scenario: {self.scenario!r} is not one of {', '.join(SCENARIOS)}")
        if finite("rate_hz", self.rate_hz) and not 0.0 < self.rate_hz <= 100_000.0:
            p.append(f"sim.rate_hz: {self.rate_hz} must be in (0, 100000]")
        if self.frames is not None and self.frames < 0:
            p.append(f"sim.frames: {self.frames} must be >= 0")
        for name in ("noise_mm", "soft_tissue_mm", "walk_speed_mm_s", "subject_spacing_mm"):
            v = float(getattr(self, name))
            if finite(name, v) and v < 0.0:
                p.append(f"sim.{name}: {v} must be >= 0")
        if finite("occlusion", self.occlusion) and not 0.0 <= self.occlusion <= 0.95:
            p.append(f"sim.occlusion: {self.occlusion} must be in [0, 0.95]")
        if self.occlusion_mode not in OCCLUSION_MODES:
            p.append(f"sim.occlusion_mode: {self.occlusion_mode!r} is not one of {', '.join(OCCLUSION_MODES)}")
        if (
            finite("burst_ms", self.burst_ms)
            and finite("burst_min_ms", self.burst_min_ms)
            and finite("burst_max_ms", self.burst_max_ms)
            and not 0.0 < self.burst_min_ms <= self.burst_ms <= self.burst_max_ms <= 5000.0
        ):
            p.append(
                f"sim.burst_ms: need 0 < burst_min_ms ({self.burst_min_ms}) <= burst_ms ({self.burst_ms})"
                f" <= burst_max_ms ({self.burst_max_ms}) <= 5000"
            )
        if finite("burst_sigma", self.burst_sigma) and not 0.0 <= self.burst_sigma <= 3.0:
            p.append(f"sim.burst_sigma: {self.burst_sigma} must be in [0, 3]")
        if finite("burst_marker_share", self.burst_marker_share) and not 0.0 < self.burst_marker_share <= 1.0:
            p.append(f"sim.burst_marker_share: {self.burst_marker_share} must be in (0, 1]")
        if finite("ghost_persist_ms", self.ghost_persist_ms) and not 0.0 <= self.ghost_persist_ms <= 60_000.0:
            p.append(f"sim.ghost_persist_ms: {self.ghost_persist_ms} must be in [0, 60000]")
        for name in ("ghosts", "ghosts_near", "reflections"):
            v = int(getattr(self, name))
            if not 0 <= v <= MAX_GHOSTS:
                p.append(f"sim.{name}: {v} must be in [0, {MAX_GHOSTS}]")
        lo, hi = self.ghost_near_mm
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo <= hi):
            p.append(f"sim.ghost_near_mm: ({lo}, {hi}) must be 0 <= min <= max")
        if not 1 <= self.subjects <= MAX_SUBJECTS:
            p.append(f"sim.subjects: {self.subjects} must be in [1, {MAX_SUBJECTS}]")
        if any(not (math.isfinite(v) and v > 0.0) for v in self.volume_mm):
            p.append(f"sim.volume_mm: {self.volume_mm} must be three positive extents")
        if finite("kick_speed", self.kick_speed) and not 0.25 <= self.kick_speed <= 4.0:
            p.append(f"sim.kick_speed: {self.kick_speed} must be in [0.25, 4]")
        if self.start_xy_mm is not None and not all(math.isfinite(v) for v in self.start_xy_mm):
            p.append(f"sim.start_xy_mm: {self.start_xy_mm} must be finite")
        if self.heading_deg is not None:
            finite("heading_deg", self.heading_deg)
        if finite("drop_frames", self.drop_frames) and not 0.0 <= self.drop_frames <= 0.5:
            p.append(f"sim.drop_frames: {self.drop_frames} must be in [0, 0.5]")
        if self.first_frame < 0:
            p.append(f"sim.first_frame: {self.first_frame} must be >= 0")
        return p

    def replace(self, **changes: Any) -> SimConfig:
        return dataclasses.replace(self, **changes)

    @property
    def subject_count(self) -> int:
        """Subjects made from one model: ``subjects``, at least 2 for the ``two`` scenario."""
        return max(self.subjects, 2) if self.scenario == "two" else self.subjects


#: Named configurations (issue 4 targets and stress cases); ``preset(name, **overrides)``.
PRESETS: dict[str, SimConfig] = {
    # the labeler/solver target: 1 mm noise, 10 % bursty occlusion, 5 ghosts per frame (3 anywhere,
    # 2 near markers), walking, 10 000 frames at 240 Hz
    "target": SimConfig(scenario="walk", noise_mm=1.0, occlusion=0.1, occlusion_mode="bursty", ghosts=3, ghosts_near=2, frames=10_000),
    "stress-occlusion": SimConfig(scenario="walk", noise_mm=1.0, occlusion=0.3, occlusion_mode="bursty", ghosts=3, ghosts_near=2, frames=10_000),
    "stress-kicks": SimConfig(scenario="kicks", noise_mm=1.0, occlusion=0.1, occlusion_mode="bursty", ghosts=3, ghosts_near=2, kick_speed=1.5, frames=10_000),
    "stress-two": SimConfig(scenario="two", noise_mm=1.0, occlusion=0.1, occlusion_mode="bursty", ghosts=3, ghosts_near=2, frames=10_000),
    # boot: 0.5 s at 240 Hz of a subject standing anywhere, any heading
    "boot": SimConfig(scenario="boot", noise_mm=1.0, occlusion=0.05, occlusion_mode="random", ghosts=3, frames=120),
    # closer to a real lab: skin motion, ghosts that follow markers for a while, static reflections
    "realistic": SimConfig(
        scenario="walk", noise_mm=0.8, soft_tissue_mm=3.0, occlusion=0.1, occlusion_mode="bursty", ghosts=3, ghosts_near=2,
        ghost_persist_ms=150.0, reflections=2,
    ),
}


def preset(name: str, **overrides: Any) -> SimConfig:
    """A named configuration with some fields changed (``preset("target", seed=3)``)."""
    if name not in PRESETS:
        raise ConfigError([f"sim preset {name!r} is not one of {', '.join(PRESETS)}"])
    return PRESETS[name].replace(**overrides)
