"""Seeded, smooth, random-access joint trajectories for any ``Skeleton``.

A motion plan maps a time ``t`` (seconds since the start of the simulation) to a joint state
``q`` (D,) of one subject. Everything is a closed-form function of ``t`` (Fourier series of a
periodic cycle, sums of incommensurate sines, an arc-length parametrised ellipse), so frame
``i`` can be computed without computing frames ``0 .. i-1`` and every trajectory is C∞ in time
(continuous velocities and bounded accelerations), except where the joint state itself wraps:
the rotation part of a Free root is the canonical helical vector (norm ≤ π, as Vicon outputs
it), which jumps when the heading passes ±180°; the pose it describes does not.

How a plan is built for an arbitrary model (``analyse_body``):

- World axes are Vicon's: Z up. The body's lateral axis ``L`` (its left) comes from the markers
  and segments whose names start with L/R (``LKNE``, ``RFemur``, ``Left...``); forward
  ``F = L × U``. Without side names, +X is forward.
- Each segment gets a role from its name (Femur/Thigh → hip, Tibia/Shank → knee, Foot → ankle,
  Humerus → shoulder, Radius/Forearm → elbow, Thorax/Spine → spine, ...) and a side from its
  name or from where its joint centre lies. Roles drive the gait and kick patterns; a segment
  with an unknown name only sways.
- A role pattern is a rotation about the body's axes (hip flexion = rotation about ``-L``, ...);
  it is carried into each joint's own frame at the neutral pose and projected onto the joint's
  DOFs (Ball: all three, Hinge: its axis, HardySpicer: its two axes, Free: the rotation part),
  so the same pattern drives any joint layout. Locked DOFs (``dof_locked``) keep their lock
  value.
- Free roots are placed by the scenario: on a path (walk), at a fixed or random place and
  heading (neutral, rom, kicks, boot), with the pelvis bobbing, listing and turning. A model
  whose root is not Free cannot be moved: it moves in place.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vststream.geometry.rotations import helical_to_matrix, matrix_to_helical
from vststream.kinematics.forward import forward
from vststream.kinematics.tree import JointType, Skeleton

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

DEG = math.pi / 180.0

#: Samples per cycle when a periodic pattern is turned into a Fourier series.
CYCLE_SAMPLES = 4096
#: Most harmonics kept per periodic pattern (a bound on the per-frame cost).
MAX_HARMONICS = 256
#: Relative energy left out when a Fourier series is truncated.
FOURIER_TOLERANCE = 1e-9
#: Height of the lowest marker above the floor at the neutral pose (marker centre, mm).
FLOOR_CLEARANCE_MM = 20.0
#: Extra root channels after the D joint entries: rotation (F, L, U) rad, offset (F, L, U) mm.
ROOT_CHANNELS = 6

# --------------------------------------------------------------------------------------------
# Fourier series and sums of sines: the two closed forms every trajectory is made of.


@dataclass(frozen=True, slots=True)
class FourierSeries:
    """A periodic function of time with C channels: ``f(t) = c0 + Σ_k a_k cos(kωt) + b_k sin(kωt)``.

    cos_coef, sin_coef: (K + 1, C); row 0 of cos_coef is the mean, row 0 of sin_coef is zero.
    """

    period_s: float
    cos_coef: FloatArray
    sin_coef: FloatArray

    @classmethod
    def from_samples(cls, samples: npt.ArrayLike, period_s: float) -> FourierSeries:
        """Fit to samples (N, C) taken at t = n·period/N, n = 0..N-1, keeping as few harmonics as
        leave out less than ``FOURIER_TOLERANCE`` of the variance (at most ``MAX_HARMONICS``)."""
        x = np.asarray(samples, dtype=np.float64)
        n = x.shape[0]
        spec = np.fft.rfft(x, axis=0) / n
        power = np.abs(spec[1:]) ** 2  # (N/2, C)
        total = power.sum(axis=0)
        k_max = min(MAX_HARMONICS, spec.shape[0] - 1)
        # per channel (channels have different units): the fewest harmonics that leave out less
        # than FOURIER_TOLERANCE of its variance
        tail = total[None, :] - np.cumsum(power, axis=0)
        need = 1
        for c in np.flatnonzero(total > 0.0):
            ok = np.flatnonzero(tail[:, c] <= FOURIER_TOLERANCE * total[c])
            need = max(need, int(ok[0]) + 1 if ok.size else k_max)
        k_max = min(k_max, need)
        spec = spec[: k_max + 1]
        cos_coef = 2.0 * spec.real
        sin_coef = -2.0 * spec.imag
        cos_coef[0] = spec[0].real
        sin_coef[0] = 0.0
        if n % 2 == 0 and k_max == n // 2:  # the Nyquist term is not doubled
            cos_coef[-1] /= 2.0
            sin_coef[-1] = 0.0
        return cls(period_s=float(period_s), cos_coef=cos_coef, sin_coef=sin_coef)

    @property
    def harmonics(self) -> int:
        return int(self.cos_coef.shape[0]) - 1

    def __call__(self, t: FloatArray) -> FloatArray:
        """(B,) seconds -> (B, C)."""
        k = np.arange(self.cos_coef.shape[0], dtype=np.float64)
        # the phase is reduced modulo one period first, so far-away times keep their precision
        ph = np.mod(t, self.period_s) * (2.0 * math.pi / self.period_s)
        arg = ph[:, None] * k[None, :]
        out: FloatArray = np.cos(arg) @ self.cos_coef + np.sin(arg) @ self.sin_coef
        return out


@dataclass(frozen=True, slots=True)
class MultiSine:
    """Aperiodic sway: ``f_c(t) = Σ_j amp[j, c] sin(2π freq[j, c] t + phase[j, c])``, arrays (J, C)."""

    freq_hz: FloatArray
    amp: FloatArray
    phase: FloatArray

    @classmethod
    def random(
        cls, rng: np.random.Generator, amplitude: FloatArray, *, components: int = 3, band_hz: tuple[float, float] = (0.08, 0.45)
    ) -> MultiSine:
        """Sway with an RMS of ``amplitude`` (C,) per channel, ``components`` sines in ``band_hz``."""
        c = amplitude.shape[0]
        freq = rng.uniform(band_hz[0], band_hz[1], size=(components, c))
        phase = rng.uniform(0.0, 2.0 * math.pi, size=(components, c))
        # RMS of J unit sines is sqrt(J / 2)
        amp = np.broadcast_to(amplitude / math.sqrt(components / 2.0), (components, c)).copy()
        return cls(freq_hz=freq, amp=amp, phase=phase)

    def __call__(self, t: FloatArray) -> FloatArray:
        arg = (2.0 * math.pi) * t[:, None, None] * self.freq_hz[None] + self.phase[None]
        out: FloatArray = np.einsum("bjc,jc->bc", np.sin(arg), self.amp)
        return out


# --------------------------------------------------------------------------------------------
# Reading a body out of an arbitrary skeleton.

_SIDE_PREFIX = re.compile(r"^(?:((?i:left|right))[_\- ]?|([LR])(?=[A-Z_\-])|([lr])_)")

_ROLE_PATTERNS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("toe", ("toe", "phalan")),
    ("ankle", ("foot", "ankle", "calcn", "talus", "heel")),
    ("hip", ("femur", "thigh", "upperleg", "upleg", "upper_leg")),
    ("knee", ("tibia", "shank", "shin", "calf", "lowerleg", "lower_leg", "knee", "crus", "leg")),
    ("wrist", ("hand", "wrist", "carp", "finger", "palm")),
    ("elbow", ("radius", "forearm", "ulna", "lowerarm", "lower_arm", "elbow")),
    ("shoulder", ("humerus", "upperarm", "upper_arm", "uparm", "arm")),
    ("clavicle", ("clavicle", "clav", "scapula", "shoulder", "collar")),
    ("head", ("head", "skull")),
    ("neck", ("neck", "cervical")),
    ("spine", ("thorax", "spine", "chest", "torso", "abdomen", "trunk", "lumbar", "back", "sternum", "upperbody")),
    ("pelvis", ("pelvis", "hips", "hip", "root", "sacrum")),
)


def name_side(name: str) -> int:
    """+1 for a left name (``LFemur``, ``Left_Knee``, ``l_foot``), -1 for right, 0 when the name says neither."""
    m = _SIDE_PREFIX.match(name)
    if m is None:
        low = name.lower()
        if low.endswith(("_l", ".l", " left", "left")):
            return 1
        if low.endswith(("_r", ".r", " right", "right")):
            return -1
        return 0
    word = (m.group(1) or m.group(2) or m.group(3) or "").lower()
    return 1 if word.startswith("l") else -1


def name_role(name: str) -> str:
    """The body role a segment name suggests, or ``""`` for a name we do not recognise."""
    m = _SIDE_PREFIX.match(name)
    low = (name[m.end() :] if m else name).lower()
    for role, words in _ROLE_PATTERNS:
        if any(w in low for w in words):
            return role
    return ""


@dataclass(frozen=True, slots=True, kw_only=True)
class BodyFrame:
    """What the simulator knows about one model's body at its neutral pose (``zero_state``).

    axes: (3, 3) columns F (forward), L (left), U (up) in the model's own world at the neutral
        pose (what ``forward(skel, q0)`` gives). Free roots are placed in the capture volume by
        turning these axes onto +X, +Y, +Z (so a Y-up model stands up too), then by the heading.
    q0: (D,) the neutral joint state (prior mean, or all-zero when that stands more upright).
    root: index of the main root segment (the one carrying most markers).
    pivot: (3,) model-world position of the main root segment at the neutral pose.
    stand_height_mm: height of the pivot above the floor when standing (lowest leg marker at
        ``FLOOR_CLEARANCE_MM``).
    joint2world_R: (S, 3, 3), joint_centre: (S, 3): joint frames and centres at the neutral pose.
    seg2world_R0, seg2world_t0: (S, 3, 3), (S, 3) segment poses at the neutral pose.
    role, side: per segment, from ``name_role`` / ``name_side`` or the joint centre's side.
    free_roots: indices of root segments with a Free joint (the ones the scenario places).
    leg_length_mm: hip height (or 0.53 × body height) at the neutral pose.
    rot_dof: (D,) True where a joint-state entry is an angle (False for Free translations).
    seen_dof: (D,) True where the entry moves some marker (its segment or a descendant carries
        markers); the others are held at the neutral pose: no camera could see them move.
    """

    axes: FloatArray
    q0: FloatArray
    root: int
    pivot: FloatArray
    stand_height_mm: float
    joint2world_R: FloatArray
    joint_centre: FloatArray
    seg2world_R0: FloatArray
    seg2world_t0: FloatArray
    role: tuple[str, ...]
    side: tuple[int, ...]
    free_roots: tuple[int, ...]
    leg_length_mm: float
    rot_dof: npt.NDArray[np.bool_]
    seen_dof: npt.NDArray[np.bool_]

    @property
    def forward(self) -> FloatArray:
        return self.axes[:, 0]

    @property
    def left(self) -> FloatArray:
        return self.axes[:, 1]

    @property
    def up(self) -> FloatArray:
        return self.axes[:, 2]


def _unit(v: FloatArray, fallback: FloatArray) -> FloatArray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-9 else fallback


_UPPER_ROLES = {"head", "neck", "spine", "clavicle", "shoulder"}
_LOWER_ROLES = {"toe", "ankle", "knee"}


def _up_axis(skel: Skeleton, pts: FloatArray, seg_t: FloatArray, roles: list[str]) -> FloatArray:
    """The model's up direction at a pose: +Z (Vicon) unless the body clearly lies along another
    world axis (a Y-up model); the sign puts head and trunk above the legs when names tell."""
    ext = np.ptp(pts, axis=0) if pts.shape[0] > 1 else np.array([0.0, 0.0, 1.0])
    k = 2 if ext[2] >= 0.6 * float(ext.max()) else int(np.argmax(ext))
    up = np.zeros(3)
    up[k] = 1.0
    hi = [seg_t[s, k] for s, r in enumerate(roles) if r in _UPPER_ROLES]
    lo = [seg_t[s, k] for s, r in enumerate(roles) if r in _LOWER_ROLES]
    if hi and lo and float(np.mean(hi)) < float(np.mean(lo)):
        up[k] = -1.0
    return up


def _uprightness(skel: Skeleton, q: FloatArray, roles: list[str]) -> float:
    """Extent along the up axis over the largest extent across it, of the markers at state q."""
    p = forward(skel, q)
    pts = p.markers[0] if skel.n_markers else p.seg2world_t[0]
    if pts.shape[0] < 2:
        return 0.0
    up = _up_axis(skel, pts, p.seg2world_t[0], roles)
    h = pts @ up
    flat = pts - h[:, None] * up[None, :]
    return float(np.ptp(h) / (float(np.ptp(flat, axis=0).max()) + 1.0))


def neutral_state(skel: Skeleton) -> FloatArray:
    """The standing pose: the prior mean (``zero_state``) unless all-zero joints (locked entries
    at their values) stand more upright; some templates carry a MEAN that is no standing pose."""
    q_mean = skel.zero_state()
    q_zero = np.where(skel.dof_locked, skel.dof_lock_value, 0.0)
    if skel.n_dof == 0 or np.allclose(q_mean, q_zero):
        return q_mean
    roles = [name_role(nm) for nm in skel.segment_names]
    return q_zero if _uprightness(skel, q_zero, roles) > 1.25 * _uprightness(skel, q_mean, roles) else q_mean


def _side_points(names: tuple[str, ...], pts: FloatArray) -> tuple[list[FloatArray], list[FloatArray]]:
    left: list[FloatArray] = []
    right: list[FloatArray] = []
    for i, name in enumerate(names):
        sd = name_side(name)
        if sd > 0:
            left.append(pts[i])
        elif sd < 0:
            right.append(pts[i])
    return left, right


def analyse_body(skel: Skeleton) -> BodyFrame:
    """Axes, roles, sides and the neutral pose of a model (see the module docstring)."""
    q0 = neutral_state(skel)
    n = skel.n_segments
    poses = forward(skel, q0)
    seg_t = poses.seg2world_t[0]
    mk = poses.markers[0]
    pts = mk if mk.shape[0] else seg_t
    roles = [name_role(nm) for nm in skel.segment_names]
    up = _up_axis(skel, pts, seg_t, roles)
    roots = [s for s in range(n) if skel.parent[s] < 0]
    subtree = skel.subtree_mask()
    counts = [int(np.isin(skel.marker_segment, np.flatnonzero(subtree[r])).sum()) + int(subtree[r].sum()) for r in roots]
    root = roots[int(np.argmax(counts))] if roots else 0
    # lateral axis from side-named markers, else side-named segments
    left_pts, right_pts = _side_points(skel.marker_names, mk)
    if not left_pts or not right_pts:
        left_pts, right_pts = _side_points(skel.segment_names, seg_t)
    fallback = np.array([0.0, 1.0, 0.0]) if abs(up[1]) < 0.5 else np.array([0.0, 0.0, 1.0])
    lat = np.mean(left_pts, axis=0) - np.mean(right_pts, axis=0) if left_pts and right_pts else fallback
    lat = lat - up * float(lat @ up)
    left = _unit(lat, fallback)
    fwd = np.cross(left, up)
    axes = np.stack([fwd, left, up], axis=1)
    pivot = seg_t[root].copy() if n else np.zeros(3)
    free_roots = tuple(s for s in roots if int(skel.joint_type[s]) == JointType.FREE)
    # standing height of the pivot: the lowest leg marker just above the floor; a model without
    # leg markers stands with its root at a standing height
    height = float(pivot @ up)
    if free_roots:
        h = (pts - pivot) @ up
        low = int(np.argmin(h)) if h.shape[0] else 0
        low_seg = (int(skel.marker_segment[low]) if mk.shape[0] else low) if h.shape[0] else -1
        if low_seg >= 0 and roles[low_seg] in _LOWER_ROLES:
            height = FLOOR_CLEARANCE_MM - float(h[low])
        elif not 300.0 <= height <= 2000.0:
            height = 1000.0
    jc = poses.joint2world_t[0]
    sides = []
    for s, nm in enumerate(skel.segment_names):
        sd = name_side(nm)
        if sd == 0:
            off = float((jc[s] - pivot) @ left)
            sd = 1 if off > 25.0 else -1 if off < -25.0 else 0
        sides.append(sd)
    hips = [s for s in range(n) if roles[s] == "hip"]
    if hips:
        leg = height + float(np.mean([(jc[s] - pivot) @ up for s in hips]))
    else:
        leg = 0.53 * float(np.ptp(pts @ up)) if pts.shape[0] else 900.0
    leg = leg if leg > 200.0 else 900.0
    rot_dof = np.ones(skel.n_dof, dtype=bool)
    for s in range(n):
        if int(skel.joint_type[s]) == JointType.FREE:
            d0 = int(skel.dof_start[s])
            rot_dof[d0 + 3 : d0 + 6] = False
    carries = np.zeros(n, dtype=bool)
    carries[np.unique(skel.marker_segment)] = True
    seen_seg = (skel.subtree_mask() & carries[None, :]).any(axis=1) if n else carries
    seen_dof = np.repeat(seen_seg, skel.dof_count) if n else np.zeros(0, dtype=bool)
    return BodyFrame(
        axes=axes,
        q0=q0,
        root=root,
        pivot=pivot,
        stand_height_mm=height,
        joint2world_R=poses.joint2world_R[0].copy(),
        joint_centre=jc.copy(),
        seg2world_R0=poses.seg2world_R[0].copy(),
        seg2world_t0=seg_t.copy(),
        role=tuple(roles),
        side=tuple(sides),
        free_roots=free_roots,
        leg_length_mm=leg,
        rot_dof=rot_dof,
        seen_dof=seen_dof,
    )


def rotation_to_dofs(skel: Skeleton, body: BodyFrame, s: int, omega_body: FloatArray) -> FloatArray:
    """A rotation pattern (N, 3) about the body axes (F, L, U components, rad) -> (N, dof) entries
    of segment s's joint: the world rotation carried into the joint frame at the neutral pose and
    projected onto the joint's DOFs."""
    omega_w = omega_body @ body.axes.T
    omega_j: FloatArray = omega_w @ body.joint2world_R[s]
    jt = int(skel.joint_type[s])
    if jt == JointType.HINGE:
        out: FloatArray = (omega_j @ skel.axes[s, 0])[:, None]
        return out
    if jt == JointType.HARDYSPICER:
        return np.stack([omega_j @ skel.axes[s, 0], omega_j @ skel.axes[s, 1]], axis=1)
    if jt == JointType.BALL:
        return omega_j
    if jt == JointType.FREE:
        return np.concatenate([omega_j, np.zeros_like(omega_j)], axis=1)
    return np.zeros((omega_body.shape[0], 0))


def hinge_alignment(skel: Skeleton, body: BodyFrame, s: int) -> float:
    """Cosine between a hinge's axis and the body's lateral axis at the neutral pose (0 if not a hinge)."""
    if int(skel.joint_type[s]) != JointType.HINGE:
        return 0.0
    axis_w = body.joint2world_R[s] @ skel.axes[s, 0]
    return float(axis_w @ body.left)


# --------------------------------------------------------------------------------------------
# Root placement: paths and fixed places.


@dataclass(frozen=True, slots=True)
class EllipsePath:
    """Walking at constant speed around an ellipse (semi-axes a along X, b along Y, mm).

    Arc length is turned into the ellipse angle by a Fourier series fitted once, so the speed is
    constant to better than 1e-6 and the path is smooth. ``direction`` +1 walks anticlockwise
    (seen from above), -1 clockwise; ``lane_mm`` shifts the walker to the left of the path.
    """

    center: FloatArray
    a_mm: float
    b_mm: float
    speed_mm_s: float
    s0_mm: float
    direction: int
    lane_mm: float
    perimeter_mm: float
    inverse: FourierSeries  # s' in [0, 2π) -> φ - s'

    @classmethod
    def create(
        cls, center: FloatArray, a_mm: float, b_mm: float, speed_mm_s: float, *, s0_mm: float = 0.0, direction: int = 1, lane_mm: float = 0.0
    ) -> EllipsePath:
        m = 8192
        phi = np.linspace(0.0, 2.0 * math.pi, m + 1)
        ds = np.hypot(a_mm * np.sin(phi), b_mm * np.cos(phi))
        s = np.concatenate([[0.0], np.cumsum(0.5 * (ds[1:] + ds[:-1]) * (phi[1] - phi[0]))])
        perim = float(s[-1])
        u = np.linspace(0.0, 2.0 * math.pi, CYCLE_SAMPLES, endpoint=False)
        phi_u = np.interp(u * perim / (2.0 * math.pi), s, phi)
        inv = FourierSeries.from_samples((phi_u - u)[:, None], 2.0 * math.pi)
        return cls(
            center=np.asarray(center, dtype=np.float64),
            a_mm=float(a_mm),
            b_mm=float(b_mm),
            speed_mm_s=float(speed_mm_s),
            s0_mm=float(s0_mm),
            direction=1 if direction >= 0 else -1,
            lane_mm=float(lane_mm),
            perimeter_mm=perim,
            inverse=inv,
        )

    def at(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(B,) s -> position (B, 2) mm and heading (B,) rad of the walker."""
        s = np.mod(self.s0_mm + self.speed_mm_s * t, self.perimeter_mm)
        u = s * (2.0 * math.pi / self.perimeter_mm)
        phi = (u + self.inverse(u)[:, 0]) * self.direction
        x = self.a_mm * np.cos(phi)
        y = self.b_mm * np.sin(phi)
        tx = -self.a_mm * np.sin(phi) * self.direction
        ty = self.b_mm * np.cos(phi) * self.direction
        tn = np.hypot(tx, ty)
        nx, ny = -ty / tn, tx / tn  # left of the direction of travel
        pos = np.stack([x + self.lane_mm * nx, y + self.lane_mm * ny], axis=1) + self.center[None, :2]
        return pos, np.arctan2(ty, tx)


@dataclass(frozen=True, slots=True)
class Placement:
    """Standing at one place (x, y mm) facing ``heading`` (rad, from +X towards +Y)."""

    xy_mm: FloatArray
    heading: float

    def at(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        return np.broadcast_to(self.xy_mm, (t.shape[0], 2)).copy(), np.full(t.shape[0], self.heading)


RootPath = EllipsePath | Placement


# --------------------------------------------------------------------------------------------
# A plan: neutral + periodic pattern + sway, root from a path.


@dataclass(frozen=True, slots=True, kw_only=True)
class MotionPlan:
    """The motion of one subject. Channels: D joint entries (added to ``body.q0``) then
    ``ROOT_CHANNELS`` root channels (rotation about F, L, U in rad; offset along F, L, U in mm,
    applied to the whole body about ``body.pivot``)."""

    skel: Skeleton
    body: BodyFrame
    scenario: str
    path: RootPath
    periodic: FourierSeries | None
    sway: MultiSine | None
    time_offset_s: float = 0.0

    def channels(self, t: FloatArray) -> FloatArray:
        """(B,) s -> (B, D + 6) joint deltas and root channels."""
        c = self.skel.n_dof + ROOT_CHANNELS
        out = np.zeros((t.shape[0], c))
        tt = t + self.time_offset_s
        if self.periodic is not None:
            out += self.periodic(tt)
        if self.sway is not None:
            out += self.sway(tt)
        return out

    def joint_states(self, t: npt.ArrayLike) -> FloatArray:
        """(B,) seconds -> (B, D) joint states."""
        ta = np.atleast_1d(np.asarray(t, dtype=np.float64))
        xy, heading = self.path.at(ta)
        return states_from_channels(self.skel, self.body, self.channels(ta), xy, heading)


def states_from_channels(skel: Skeleton, body: BodyFrame, ch: FloatArray, xy: FloatArray, heading: FloatArray) -> FloatArray:
    """Joint states (B, D) from channels (B, D + 6), root positions (B, 2) mm and headings (B,) rad."""
    d = skel.n_dof
    q = body.q0[None, :] + ch[:, :d]
    if body.free_roots:
        _place_roots(skel, body, q, ch[:, d:], xy, heading)
    locked = skel.dof_locked
    if locked.any():
        q[:, locked] = skel.dof_lock_value[locked]
    return q


def _place_roots(skel: Skeleton, body: BodyFrame, q: FloatArray, root_ch: FloatArray, xy: FloatArray, heading: FloatArray) -> None:
    """Write the Free roots' entries of q: the neutral body stood up (its F, L, U on +X, +Y, +Z),
    turned about the pivot by the root channels' rotation and then to ``heading``, with the pivot
    at ``xy`` and standing height plus the root channels' offset."""
    b = q.shape[0]
    cz, sz = np.cos(heading), np.sin(heading)
    rz = np.zeros((b, 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = cz, -sz, sz, cz, 1.0
    r_h = rz @ helical_to_matrix(root_ch[:, 0:3]) @ body.axes.T[None]
    off_w = np.einsum("bij,bj->bi", rz, root_ch[:, 3:6])
    dest = np.concatenate([xy, np.full((b, 1), body.stand_height_mm)], axis=1) + off_w
    for r in body.free_roots:
        r_seg = r_h @ body.seg2world_R0[r]
        t_seg = np.einsum("bij,j->bi", r_h, body.seg2world_t0[r] - body.pivot) + dest
        pre_r, pre_t, post_r, post_t = skel.pre_R[r], skel.pre_t[r], skel.post_R[r], skel.post_t[r]
        r_j = pre_r.T[None] @ r_seg @ post_r.T[None]
        t_j = (t_seg - pre_t[None]) @ pre_r - np.einsum("bij,j->bi", r_j, post_t)
        d0 = int(skel.dof_start[r])
        q[:, d0 : d0 + 3] = matrix_to_helical(r_j)
        q[:, d0 + 3 : d0 + 6] = t_j


#: Softness of the lowest-foot-marker envelope used to keep the feet on the floor (mm).
GROUND_SOFTNESS_MM = 4.0
#: The pelvis height correction is low-passed (Gaussian, this sd in seconds): no jerks.
GROUND_SMOOTHING_S = 0.04
#: Every GROUND_STEP-th cycle sample is posed to find the floor (then interpolated spectrally).
GROUND_STEP = 4


def ground_contact(skel: Skeleton, body: BodyFrame, samples: FloatArray, period_s: float) -> FloatArray:
    """Adjust the root's vertical offset channel of a sampled cycle (N, D + 6) so the lowest leg
    marker (a soft minimum) stays near the floor clearance: the stance leg carries the pelvis,
    and feet neither sink into the floor nor float (to within a few mm: the correction is
    low-passed so the pelvis never jerks). Models without leg markers or a Free root are
    returned unchanged."""
    legs = np.flatnonzero(np.isin(np.asarray(body.role, dtype=object)[skel.marker_segment], ["toe", "ankle", "knee"]))
    if legs.size == 0 or not body.free_roots:
        return samples
    n = samples.shape[0]
    sub = samples[::GROUND_STEP]  # the correction is smooth: a quarter of the samples do
    m = sub.shape[0]
    q = states_from_channels(skel, body, sub, np.zeros((m, 2)), np.zeros(m))
    z = forward(skel, q).markers[:, legs, 2]
    zmin = z.min(axis=1, keepdims=True)
    soft = zmin[:, 0] - GROUND_SOFTNESS_MM * np.log(np.exp(-(z - zmin) / GROUND_SOFTNESS_MM).sum(axis=1))
    k = np.fft.rfftfreq(m, d=1.0 / m)
    gain = np.exp(-0.5 * (2.0 * math.pi * k * GROUND_SMOOTHING_S / period_s) ** 2)
    corr = np.fft.irfft(np.fft.rfft(FLOOR_CLEARANCE_MM - soft) * gain, n=n) * (n / m)
    out = samples.copy()
    out[:, skel.n_dof + 5] += corr
    return out


# --------------------------------------------------------------------------------------------
# Patterns (degrees in the tables, radians in the arrays).


def _vm(p: FloatArray, centre: float, width: float) -> FloatArray:
    """A smooth periodic bump on the unit cycle (von Mises), ~Gaussian of sd ``width`` cycles, peak 1."""
    kappa = 1.0 / (2.0 * math.pi * width) ** 2
    out: FloatArray = np.exp(kappa * (np.cos(2.0 * math.pi * (p - centre)) - 1.0))
    return out


def _cos(p: FloatArray, shift: float = 0.0, k: int = 1) -> FloatArray:
    out: FloatArray = np.cos(2.0 * math.pi * k * (p + shift))
    return out


def _sin(p: FloatArray, shift: float = 0.0, k: int = 1) -> FloatArray:
    out: FloatArray = np.sin(2.0 * math.pi * k * (p + shift))
    return out


def _fbu(f: FloatArray | float, lft: FloatArray | float, u: FloatArray | float, n: int) -> FloatArray:
    """Stack rotations about F, L, U (degrees) into (n, 3) radians."""
    return np.stack([np.broadcast_to(np.asarray(x, dtype=np.float64), (n,)) for x in (f, lft, u)], axis=1) * DEG


PatternFn = Callable[[str, int, FloatArray], FloatArray | None]


def _walk_pattern(role: str, side: int, p: FloatArray) -> FloatArray | None:
    """Rotation (N, 3) about (F, L, U) of one role during a stride; p = phase of the left leg."""
    n = p.shape[0]
    ps = p if side >= 0 else p + 0.5
    sd = 1.0 if side >= 0 else -1.0
    if role == "hip":
        flex = 8.0 + 22.0 * _cos(ps, 0.07) + 2.0 * _cos(ps, 0.1, 2)
        abd = 2.0 + 3.0 * _vm(ps, 0.7, 0.1)
        rot = 3.0 * _sin(ps)
        return _fbu(sd * abd, -flex, -sd * rot, n)
    if role == "knee":
        flex = 4.0 + 14.0 * _vm(ps, 0.14, 0.06) + 58.0 * _vm(ps, 0.72, 0.10)
        return _fbu(0.0, flex, 0.0, n)
    if role == "ankle":
        dorsi = -5.0 * _vm(ps, 0.06, 0.05) + 10.0 * _vm(ps, 0.42, 0.10) - 18.0 * _vm(ps, 0.63, 0.06)
        return _fbu(0.0, -dorsi, 0.0, n)
    if role == "toe":
        return _fbu(0.0, -25.0 * _vm(ps, 0.58, 0.07), 0.0, n)
    if role == "shoulder":
        flex = 2.0 - 14.0 * _cos(ps, 0.07)
        return _fbu(sd * 6.0, -flex, 0.0, n)
    if role == "elbow":
        return _fbu(0.0, -(22.0 - 10.0 * _cos(ps, 0.07)), 0.0, n)
    if role == "wrist":
        return _fbu(0.0, -5.0 * _sin(ps), 0.0, n)
    if role == "clavicle":
        return _fbu(0.0, 0.0, sd * 1.5 * _cos(ps), n)
    if role == "spine":
        return _fbu(2.0 * _sin(p), 3.0 + 1.0 * _cos(p, 0.0, 2), 8.0 * _cos(p), n)
    if role in {"neck", "head"}:
        return _fbu(-1.5 * _sin(p), -2.0, -3.0 * _cos(p), n)
    return None


def _walk_root(p: FloatArray) -> FloatArray:
    """Pelvis list, tilt, rotation (deg -> rad) and sway, fore-aft, bob (mm) over a stride."""
    rot = _fbu(4.0 * _sin(p), 2.0 * _cos(p, 0.0, 2), -5.0 * _cos(p), p.shape[0])
    off = np.stack([-8.0 * _cos(p, 0.0, 2), 20.0 * _sin(p), -18.0 * _cos(p, 0.0, 2)], axis=1)
    return np.concatenate([rot, off], axis=1)


def _kick_pattern(speed: float) -> tuple[PatternFn, Callable[[FloatArray], FloatArray]]:
    """Alternating fast kicks, left at u = 0.25, right at 0.75 of a 2.4 s cycle."""
    period = KICK_PERIOD_S
    w = 1.0 / (period * speed)  # seconds -> cycle units, faster kicks are narrower

    def bump(u: FloatArray, c: float, width_s: float) -> FloatArray:
        return _vm(u, c, width_s * w)

    def pattern(role: str, side: int, u: FloatArray) -> FloatArray | None:
        n = u.shape[0]
        sd = 1.0 if side >= 0 else -1.0
        c = 0.25 if side >= 0 else 0.75
        o = 1.0 - c  # the other leg's kick
        if role == "hip":
            flex = 75.0 * bump(u, c, 0.05) - 15.0 * bump(u, c - 0.15 * w, 0.08)
            return _fbu(sd * 4.0 * bump(u, c, 0.1), -flex, 0.0, n)
        if role == "knee":
            flex = 85.0 * bump(u, c - 0.07 * w, 0.045) + 35.0 * bump(u, c + 0.16 * w, 0.07) + 10.0 * bump(u, o, 0.15)
            return _fbu(0.0, flex, 0.0, n)
        if role == "ankle":
            return _fbu(0.0, 25.0 * bump(u, c, 0.08), 0.0, n)
        if role == "shoulder":
            flex = 30.0 * bump(u, o, 0.12) - 20.0 * bump(u, c, 0.12)
            return _fbu(sd * (8.0 + 15.0 * bump(u, c, 0.15)), -flex, 0.0, n)
        if role == "elbow":
            return _fbu(0.0, -(20.0 + 20.0 * bump(u, o, 0.12)), 0.0, n)
        if role == "spine":
            return _fbu(0.0, -10.0 * (bump(u, 0.25, 0.12) + bump(u, 0.75, 0.12)), 0.0, n)
        return None

    def root(u: FloatArray) -> FloatArray:
        n = u.shape[0]
        tilt = -12.0 * (bump(u, 0.25, 0.1) + bump(u, 0.75, 0.1))
        lst = 4.0 * (bump(u, 0.25, 0.15) - bump(u, 0.75, 0.15))
        rot = _fbu(lst, tilt, 0.0, n)
        off = np.stack([np.zeros(n), -30.0 * (bump(u, 0.25, 0.2) - bump(u, 0.75, 0.2)), -15.0 * (bump(u, 0.25, 0.1) + bump(u, 0.75, 0.1))], axis=1)
        return np.concatenate([rot, off], axis=1)

    return pattern, root


KICK_PERIOD_S = 2.4
ROM_WINDOW_S = 3.0


def _role_samples(skel: Skeleton, body: BodyFrame, pattern: PatternFn, p: FloatArray) -> FloatArray:
    """Joint-entry deltas (N, D) of every segment driven by a role pattern."""
    out = np.zeros((p.shape[0], skel.n_dof))
    spine_count = sum(1 for r in body.role if r == "spine") or 1
    head_count = sum(1 for r in body.role if r in {"neck", "head"}) or 1
    for s in range(skel.n_segments):
        if skel.parent[s] < 0 or int(skel.dof_count[s]) == 0:
            continue
        role = body.role[s]
        om = pattern(role, body.side[s], p)
        if om is None:
            continue
        if role == "spine":
            om = om / spine_count
        elif role in {"neck", "head"}:
            om = om / head_count
        if role == "shoulder":
            om = om + _arm_lowering(skel, body, s)[None, :]
        d0, dc = int(skel.dof_start[s]), int(skel.dof_count[s])
        out[:, d0 : d0 + dc] += rotation_to_dofs(skel, body, s, om)
    return out


def _arm_lowering(skel: Skeleton, body: BodyFrame, s: int) -> FloatArray:
    """Rotation (F, L, U) bringing an arm that is held out (T-pose) most of the way down."""
    kids = [c for c in range(skel.n_segments) if skel.parent[c] == s]
    if kids:
        tip = body.joint_centre[kids[0]]
    else:
        own = np.flatnonzero(skel.marker_segment == s)
        if own.size == 0:
            return np.zeros(3)
        tip = forward(skel, body.q0).markers[0, own].mean(axis=0)
    d = tip - body.joint_centre[s]
    nd = float(np.linalg.norm(d))
    if nd < 1e-6:
        return np.zeros(3)
    d /= nd
    down = -body.up
    ang = math.acos(max(-1.0, min(1.0, float(d @ down))))
    if ang < 30.0 * DEG:
        return np.zeros(3)
    axis = _unit(np.cross(d, down), body.forward)
    return (axis * ang * 0.85) @ body.axes  # world -> (F, L, U)


def _sway_amplitude(skel: Skeleton, body: BodyFrame, rot_deg: float, root_rot_deg: float, root_mm: float) -> FloatArray:
    """Per-channel sway RMS: joint angles ``rot_deg`` (at most a tenth of the prior sd), root
    rotation ``root_rot_deg``, root offset ``root_mm``; nothing on locked entries or Free translations."""
    d = skel.n_dof
    sd = np.sqrt(np.clip(np.diag(skel.covariance), 0.0, None)) if d else np.zeros(0)
    amp = np.minimum(rot_deg * DEG, 0.25 * sd)
    amp[~body.rot_dof] = 0.0
    amp[skel.dof_locked] = 0.0
    amp[~body.seen_dof] = 0.0
    for r in range(skel.n_segments):
        if skel.parent[r] < 0:
            d0, dc = int(skel.dof_start[r]), int(skel.dof_count[r])
            amp[d0 : d0 + dc] = 0.0 if r in body.free_roots else amp[d0 : d0 + dc]
    root = np.array([root_rot_deg * DEG] * 3 + [root_mm, root_mm, root_mm * 0.3])
    return np.concatenate([amp, root])


def _rom_samples(skel: Skeleton, body: BodyFrame, rng: np.random.Generator) -> tuple[FloatArray, float]:
    """Range-of-motion sweeps: the root first, then each segment with free DOFs in turn, each in
    its own window, every free entry swept by up to its prior sd (angles capped at 70°,
    translations at 80 mm); knees and elbows bend one way only, by up to twice the sd (110° at
    most)."""
    d = skel.n_dof
    segs = [s for s in range(skel.n_segments) if skel.parent[s] >= 0 and int(skel.dof_count[s]) > 0]
    n_win = len(segs) + 1
    period = max(2.0, n_win) * ROM_WINDOW_S
    u = np.arange(CYCLE_SAMPLES) / CYCLE_SAMPLES
    out = np.zeros((CYCLE_SAMPLES, d + ROOT_CHANNELS))
    sd_all = np.sqrt(np.clip(np.diag(skel.covariance), 0.0, None)) if d else np.zeros(0)
    freqs = np.array([0.45, 0.6, 0.75, 0.35, 0.5, 0.65])

    def window(k: int) -> tuple[FloatArray, FloatArray]:
        c = (k + 0.5) / n_win
        dt = (np.mod(u - c + 0.5, 1.0) - 0.5) * period  # signed seconds from the window centre
        return _vm(u, c, 0.3 * ROM_WINDOW_S / period), dt

    win, dt = window(0)
    root_amp = np.array([10.0 * DEG, 15.0 * DEG, 35.0 * DEG, 40.0, 40.0, 20.0])
    for j in range(ROOT_CHANNELS):
        out[:, d + j] = root_amp[j] * win * np.sin(math.pi * freqs[j] * dt)  # the pelvis turns slower
    for k, s in enumerate(segs, start=1):
        win, dt = window(k)
        d0, dc = int(skel.dof_start[s]), int(skel.dof_count[s])
        role = body.role[s]
        align = hinge_alignment(skel, body, s)
        phase = rng.uniform(0.0, 2.0 * math.pi, size=dc)
        for j in range(dc):
            e = d0 + j
            if skel.dof_locked[e]:
                continue
            cap = 70.0 * DEG if body.rot_dof[e] else 80.0
            a = min(float(sd_all[e]), cap)
            carrier = np.sin(2.0 * math.pi * freqs[j] * dt + phase[j])
            if role in {"knee", "elbow"} and abs(align) > 0.8:
                bend = 1.0 if role == "knee" else -1.0  # knee flexion is +L, elbow flexion -L
                a = min(2.0 * float(sd_all[e]), 110.0 * DEG)  # one way only, so up to twice the sd
                out[:, e] = math.copysign(1.0, align) * bend * a * win * 0.5 * (1.0 - np.cos(2.0 * math.pi * freqs[j] * dt))
            else:
                out[:, e] = a * win * carrier
    return out, period


def build_plan(
    skel: Skeleton,
    scenario: str,
    path: RootPath,
    rng: np.random.Generator,
    *,
    body: BodyFrame | None = None,
    kick_speed: float = 1.0,
    stride_hz: float | None = None,
    cache: dict[tuple[int, str, float], FourierSeries] | None = None,
) -> MotionPlan:
    """The motion of one subject in a named scenario (``neutral``, ``walk``, ``rom``, ``kicks``,
    ``boot``; ``two`` is ``walk`` with two subjects). ``path`` places the root; ``rng`` draws the
    sway and the start phase. ``cache`` shares the (deterministic) gait and kick cycles between
    subjects of the same model."""
    bd = analyse_body(skel) if body is None else body
    memo: dict[tuple[int, str, float], FourierSeries] = {} if cache is None else cache
    d = skel.n_dof
    u = np.arange(CYCLE_SAMPLES) / CYCLE_SAMPLES
    periodic: FourierSeries | None = None
    if scenario in {"walk", "two"}:
        f = stride_hz if stride_hz is not None else 1.0
        key = (id(skel), "walk", f)
        if key not in memo:
            samples = np.concatenate([_role_samples(skel, bd, _walk_pattern, u), _walk_root(u)], axis=1)
            memo[key] = FourierSeries.from_samples(ground_contact(skel, bd, samples, 1.0 / f), 1.0 / f)
        periodic = memo[key]
        sway = MultiSine.random(rng, _sway_amplitude(skel, bd, 1.5, 0.5, 3.0))
        offset = float(rng.uniform(0.0, 1.0 / f))
    elif scenario == "kicks":
        key = (id(skel), "kicks", kick_speed)
        if key not in memo:
            pattern, root = _kick_pattern(kick_speed)
            samples = np.concatenate([_role_samples(skel, bd, pattern, u), root(u)], axis=1)
            memo[key] = FourierSeries.from_samples(ground_contact(skel, bd, samples, KICK_PERIOD_S), KICK_PERIOD_S)
        periodic = memo[key]
        sway = MultiSine.random(rng, _sway_amplitude(skel, bd, 1.0, 0.5, 5.0))
        offset = 0.0
    elif scenario == "rom":
        samples, period = _rom_samples(skel, bd, rng)
        periodic = FourierSeries.from_samples(ground_contact(skel, bd, samples, period), period)
        sway = MultiSine.random(rng, _sway_amplitude(skel, bd, 0.5, 0.3, 3.0))
        offset = 0.0
    elif scenario in {"neutral", "boot"}:
        sway = MultiSine.random(rng, _sway_amplitude(skel, bd, 1.5, 1.0, 8.0))
        offset = 0.0
    else:
        raise ValueError(f"unknown scenario {scenario!r}")
    assert periodic is None or periodic.cos_coef.shape[1] == d + ROOT_CHANNELS
    if periodic is not None and not bd.seen_dof.all():
        keep = np.concatenate([bd.seen_dof, np.ones(ROOT_CHANNELS, dtype=bool)])
        periodic = FourierSeries(periodic.period_s, periodic.cos_coef * keep, periodic.sin_coef * keep)
    return MotionPlan(skel=skel, body=bd, scenario=scenario, path=path, periodic=periodic, sway=sway, time_offset_s=offset)
