"""Static subject calibration: a template model and labeled static frames become a subject.

``calibrate_from_frames(model, frames)`` fits, together, the pose of every frame and the
subject's geometry: the model's free parameters (those without an EXPRESSION; segment lengths,
joint offsets and marker placements reach the skeleton through them) and the marker coordinates
that the template writes as plain numbers (``POSITION="0 HEADy 0"``: the two zeros). The
derived parameters keep their expressions and follow.

What a static pose cannot determine is held at its template value and named in the report. The
test is made on the Jacobian of the marker residuals at the template geometry (after a pose-only
fit), column by column in a fixed priority order (pose, then parameters in file order, then
marker coordinates in file order), by projecting each candidate column on the span of the pose
columns and of the candidates already taken:

- ``no-effect``: the column is zero (the parameter moves no observed marker: body mass, a length
  below the last marker, the markers of a missing optional marker);
- ``not-separable``: what remains after the projection is below ``rel_tol`` of the column (the
  parameter does what the pose or earlier candidates already do: the offset of a free joint, a
  marker coordinate already fixed by the segment's other markers);
- ``undetermined``: what remains would give a standard error above ``max_se_mm`` /
  ``max_se_rad`` for the nominal marker noise ``noise_mm``.

The fit is Levenberg-Marquardt over all frames at once (one pose per frame, one geometry), with
the per-frame pose blocks eliminated by a Schur complement; Jacobians by forward differences
(pose, parameters) and analytically (marker coordinates). A weak prior on the pose towards the
joint MEAN (from the joint COVARIANCE) only settles directions no marker sees. Standard errors of
the fitted quantities come from the Schur complement at the solution and the residual variance.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vststream.errors import CalibrationError
from vststream.geometry.rotations import matrix_to_helical
from vststream.kinematics.forward import forward
from vststream.kinematics.jacobian import forward_markers
from vststream.kinematics.tree import JointType, Skeleton
from vststream.template.expressions import evaluate, is_constant
from vststream.template.model import TemplateModel

FloatArray = npt.NDArray[np.float64]

#: Most frames one calibration uses; a longer selection is subsampled evenly (bounds memory:
#: the Jacobian is frames x 3 markers x unknowns).
MAX_CALIBRATION_FRAMES = 50
#: Forward-difference steps: mm for lengths and translations, rad for angles.
FD_STEP_LENGTH = 1e-4
FD_STEP_ANGLE = 1e-6
#: Iterations of the pose-only fit at the template geometry (a start and the "before" figure).
POSE_ONLY_ITERATIONS = 20
#: A marker this close (mm, template geometry) to a child joint's centre marks that joint (``joint_markers_last``).
JOINT_MARKER_MM = 1.0

Compile = Callable[[TemplateModel, Mapping[str, float] | None], Skeleton]


@dataclass(frozen=True, slots=True, kw_only=True)
class CalibrationOptions:
    """Knobs of the static calibration (defaults suit a Plug-in-Gait-like model in mm)."""

    noise_mm: float = 1.0  # nominal marker noise used to judge whether a quantity is determined
    max_se_mm: float = 2.0  # hold a length whose standard error would exceed this
    max_se_rad: float = 0.1  # hold an angle whose standard error would exceed this
    rel_tol: float = 0.2  # relative size of a column's independent part below which it is held
    prior_sd_mm: float = 50.0  # weak prior of a fitted length on its template value
    prior_sd_rad: float = 0.5  # weak prior of a fitted angle on its template value
    fit_marker_coordinates: bool = True  # also fit the marker coordinates written as numbers
    hold_zero_coordinates: bool = False  # a marker coordinate written as 0 defines the segment frame: held
    fit_static_parameters: bool = False  # StaticParameters are subject measurements: held unless True
    max_iterations: int = 60
    update_mean: bool = True  # non-root joint MEAN := the fitted static pose (the subject's neutral)
    pose_prior_weight: float = 1.0  # scales the pose prior rows (q - MEAN) / SD
    static_pose_sd_rad: float | None = None  # prior SD of non-root joint rotations around MEAN (the neutral pose)
    joint_markers_last: bool = True  # coordinates of a marker on a child joint's centre are held first


@dataclass(frozen=True, slots=True, kw_only=True)
class ParameterEstimate:
    """One free parameter: its template value, the calibrated value and how it was treated.

    status: ``fitted`` | ``no-effect`` | ``not-separable`` | ``undetermined``.
    se: standard error of a fitted value (mm or rad), NaN for held ones.
    """

    name: str
    quantity: str
    template_value: float
    value: float
    se: float
    status: str


@dataclass(frozen=True, slots=True, kw_only=True)
class MarkerEstimate:
    """One marker: where it sits in its segment before and after (mm, segment frame).

    status: ``seen`` (observed in at least one frame) or ``missing`` (optional, left in place).
    coordinates: per axis, ``fitted`` | ``parametric`` (moved through parameters or fixed by
    the expression) | a held status as for parameters.
    """

    name: str
    segment: str
    template_local: tuple[float, float, float]
    local: tuple[float, float, float]
    status: str
    coordinates: tuple[str, str, str]
    se: tuple[float, float, float]


@dataclass(frozen=True, slots=True, kw_only=True)
class Residual:
    """Marker residual over the frames used: RMS and the worst marker (mm)."""

    rms_mm: float
    worst_marker: str
    worst_rms_mm: float
    per_marker_rms_mm: tuple[tuple[str, float], ...]


@dataclass(frozen=True, slots=True, kw_only=True)
class CalibrationReport:
    subject: str
    template: str
    frames_used: int
    markers_seen: int
    missing_optional: tuple[str, ...]
    before: Residual
    after: Residual
    sigma_mm: float  # residual standard deviation at the solution (per coordinate)
    iterations: int
    parameters: tuple[ParameterEstimate, ...]
    markers: tuple[MarkerEstimate, ...]

    @property
    def held(self) -> tuple[ParameterEstimate, ...]:
        return tuple(p for p in self.parameters if p.status != "fitted")

    @property
    def fitted(self) -> tuple[ParameterEstimate, ...]:
        return tuple(p for p in self.parameters if p.status == "fitted")

    def format(self) -> str:
        """A human-readable summary (what the ``calibrate`` command prints)."""
        lines = [
            f"calibration of {self.subject!r} from template {self.template!r}: "
            f"{self.frames_used} frame(s), {self.markers_seen} markers seen, {self.iterations} iterations",
            f"residual before (template geometry, pose fitted): RMS {self.before.rms_mm:.2f} mm, "
            f"worst {self.before.worst_marker} {self.before.worst_rms_mm:.2f} mm",
            f"residual after  (calibrated):                     RMS {self.after.rms_mm:.2f} mm, "
            f"worst {self.after.worst_marker} {self.after.worst_rms_mm:.2f} mm",
        ]
        if self.missing_optional:
            lines.append(
                "optional markers missing (left at template positions): " + ", ".join(self.missing_optional)
            )
        fitted = self.fitted
        lines.append(f"fitted parameters ({len(fitted)}):")
        for p in fitted:
            unit = "rad" if p.quantity == "angle" else "mm"
            lines.append(
                f"  {p.name:<28} {p.template_value:12.4f} -> {p.value:12.4f} {unit}  (SE {p.se:.3g})"
            )
        groups: dict[str, list[str]] = {}
        for p in self.held:
            groups.setdefault(p.status, []).append(p.name)
        why = {
            "static": "StaticParameter, a subject measurement: give it with --set NAME=VALUE",
            "no-effect": "move no observed marker",
            "not-separable": "do what the pose or other parameters already do",
            "undetermined": "would be poorly determined by a static pose",
        }
        for status in ("static", "no-effect", "not-separable", "undetermined"):
            names = groups.get(status)
            if names:
                lines.append(f"held at template values ({status}: {why[status]}): {', '.join(names)}")
        moved = [m for m in self.markers if "fitted" in m.coordinates]
        if moved:
            lines.append(f"marker coordinates fitted ({sum(c == 'fitted' for m in moved for c in m.coordinates)}):")
            for m in moved:
                d = np.subtract(m.local, m.template_local)
                lines.append(
                    f"  {m.name:<8} {m.segment:<20} moved by ({d[0]:+.2f}, {d[1]:+.2f}, {d[2]:+.2f}) mm"
                )
        return "\n".join(lines)


@dataclass(frozen=True, slots=True, kw_only=True)
class CalibrationResult:
    """What a calibration produces.

    values: every parameter's calibrated number (free and derived).
    overrides: the free parameters' calibrated numbers (``compile(model, overrides)`` input).
    marker_local: (M, 3) mm, calibrated marker positions in their segments (model marker order).
    skeleton: the calibrated skeleton (what the live pipeline switches to).
    poses: (F, D) the fitted joint state of every frame used.
    vsk_bytes: the subject file (Nexus 2 layout), ``b""`` when no writer was asked for.
    """

    model: TemplateModel
    subject: str
    values: dict[str, float]
    overrides: dict[str, float]
    marker_local: FloatArray
    skeleton: Skeleton
    poses: FloatArray
    report: CalibrationReport
    vsk_bytes: bytes


# ---------------------------------------------------------------------------- helpers


def _default_compile(model: TemplateModel, overrides: Mapping[str, float] | None) -> Skeleton:
    from vststream.kinematics import compile as kcompile  # the template helper's compiler

    return kcompile(model, overrides)


def _kabsch(local: FloatArray, world: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Rotation R and translation t with world ~ R @ local + t (least squares, k >= 3)."""
    cl = local.mean(axis=0)
    cw = world.mean(axis=0)
    h = (local - cl).T @ (world - cw)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cw - r @ cl


def _residual_stats(names: Sequence[str], r: FloatArray, seen: npt.NDArray[np.bool_]) -> Residual:
    """r: (F, M, 3) model - observed (zero where unseen); seen: (F, M)."""
    d2 = np.sum(r * r, axis=2)
    n = seen.sum()
    rms = float(np.sqrt(d2[seen].sum() / max(int(n), 1)))
    per = []
    for m, name in enumerate(names):
        k = int(seen[:, m].sum())
        if k:
            per.append((name, float(np.sqrt(d2[seen[:, m], m].sum() / k))))
    worst = max(per, key=lambda x: x[1]) if per else ("-", 0.0)
    return Residual(rms_mm=rms, worst_marker=worst[0], worst_rms_mm=worst[1], per_marker_rms_mm=tuple(per))


class _Problem:
    """The least-squares problem: observations, geometry unknowns and the model evaluation."""

    def __init__(
        self,
        model: TemplateModel,
        obs: FloatArray,
        seen: npt.NDArray[np.bool_],
        compile_fn: Compile,
        options: CalibrationOptions,
    ) -> None:
        self.model = model
        self.obs = np.where(seen[..., None], obs, 0.0)
        self.seen = seen
        self.rowmask = np.repeat(seen, 3, axis=1).astype(np.float64)  # (F, 3M)
        self.compile = compile_fn
        self.opt = options
        self.base_values = model.parameter_values()
        self.free_params = [p for p in model.parameters if p.expression is None]
        self.template_skel = compile_fn(model, None)
        sk = self.template_skel
        if tuple(sk.marker_names) != tuple(m.name for m in model.markers):
            raise CalibrationError("the compiled skeleton's markers are not in the model's order")
        self.free_dof = np.flatnonzero(~sk.dof_locked)
        sd = np.sqrt(np.clip(np.diag(sk.covariance), 1e-12, None))
        # the static pose is taken as the neutral pose: rotations of non-root joints get a prior
        # of static_pose_sd_rad on MEAN; roots and translations keep their (weak) COVARIANCE
        kind = self._dof_kind
        for s_ in range(sk.n_segments):
            if int(sk.parent[s_]) < 0:
                continue
            d0, n = int(sk.dof_start[s_]), int(sk.dof_count[s_])
            for d in range(d0, d0 + n):
                if kind[d] == 0 and options.static_pose_sd_rad is not None:
                    sd[d] = min(sd[d], options.static_pose_sd_rad)
        self.prior_w = options.pose_prior_weight / sd[self.free_dof]
        self.prior_mean = sk.mean[self.free_dof]
        # candidate geometry unknowns: ("param", index into free_params) or ("coord", m, axis)
        self.candidates: list[tuple[str, int, int]] = [
            ("param", i, 0)
            for i, p in enumerate(self.free_params)
            if options.fit_static_parameters or not p.static
        ]
        if options.fit_marker_coordinates:
            coords: list[tuple[str, int, int]] = []
            for m, mk in enumerate(model.markers):
                for a in range(3):
                    e = mk.position[a]
                    if not is_constant(e):
                        continue
                    if options.hold_zero_coordinates and evaluate(e, {}) == 0.0:
                        continue  # a definition (the marker lies on a segment axis or plane)
                    coords.append(("coord", m, a))
            if options.joint_markers_last:
                # a marker the template puts on a child joint's centre (RoboSM: CLAV at the pivot
                # of both clavicles) says where that joint is; where the static trial cannot tell
                # its coordinates from the other markers' (the segment frame and the joint centre
                # trade against the markers), its coordinates are the ones held, so the joint
                # stays where the template puts it relative to that marker
                on_joint = [
                    any(
                        float(np.linalg.norm(sk.marker_local[m] - sk.pre_t[c])) <= JOINT_MARKER_MM
                        for c in np.flatnonzero(sk.parent == sk.marker_segment[m])
                    )
                    for _, m, _ in coords
                ]
                coords = [c for c, j in zip(coords, on_joint, strict=True) if not j] + [
                    c for c, j in zip(coords, on_joint, strict=True) if j
                ]
            self.candidates.extend(coords)
        self.active: list[int] = []  # indices into candidates

    # -- geometry
    def skeleton(self, theta: Mapping[str, float], delta: FloatArray) -> Skeleton:
        sk = self.compile(self.model, dict(theta))
        if not np.any(delta):
            return sk
        return dataclasses.replace(sk, marker_local=sk.marker_local + delta)

    def template_theta(self) -> dict[str, float]:
        return {p.name: self.base_values[p.name] for p in self.free_params}

    def unpack(self, g: FloatArray) -> tuple[dict[str, float], FloatArray]:
        theta = self.template_theta()
        delta = np.zeros((len(self.model.markers), 3))
        for k, ci in enumerate(self.active):
            kind, i, a = self.candidates[ci]
            if kind == "param":
                theta[self.free_params[i].name] += g[k]
            else:
                delta[i, a] += g[k]
        return theta, delta

    # -- residuals
    def residual(self, sk: Skeleton, q: FloatArray) -> FloatArray:
        """(F, 3M) model - observed, zero where unseen."""
        x = forward_markers(sk, q)
        f = x.shape[0]
        return (x - self.obs).reshape(f, -1) * self.rowmask

    def prior_residual(self, q: FloatArray) -> FloatArray:
        return (q[:, self.free_dof] - self.prior_mean) * self.prior_w

    def cost(self, sk: Skeleton, q: FloatArray) -> float:
        r = self.residual(sk, q)
        p = self.prior_residual(q)
        return float(np.sum(r * r) + np.sum(p * p))

    # -- Jacobians
    def pose_jacobian(self, sk: Skeleton, q: FloatArray, r0: FloatArray) -> FloatArray:
        """(F, 3M, Dfree) by forward differences, all frames at once per DOF."""
        f = q.shape[0]
        jac = np.empty((f, r0.shape[1], len(self.free_dof)))
        for k, d in enumerate(self.free_dof):
            h = FD_STEP_ANGLE * 100 if int(self._dof_kind[d]) == 0 else FD_STEP_LENGTH
            qq = q.copy()
            qq[:, d] += h
            jac[:, :, k] = (self.residual(sk, qq) - r0) / h
        return jac

    @property
    def _dof_kind(self) -> npt.NDArray[np.int64]:
        """(D,) 0 for rotation entries, 1 for translation entries (Free joints' last three)."""
        sk = self.template_skel
        kind = np.zeros(sk.n_dof, dtype=np.int64)
        for s in range(sk.n_segments):
            if int(sk.joint_type[s]) == JointType.FREE:
                d0 = int(sk.dof_start[s])
                kind[d0 + 3 : d0 + 6] = 1
        return kind

    def geometry_jacobian(
        self, cands: Sequence[int], theta: Mapping[str, float], delta: FloatArray, q: FloatArray, r0: FloatArray
    ) -> FloatArray:
        """(F, 3M, len(cands)) columns of the given candidates."""
        f = q.shape[0]
        m_count = len(self.model.markers)
        jac = np.zeros((f, r0.shape[1], len(cands)))
        sk0 = self.skeleton(theta, delta)
        poses = forward(sk0, q)
        for k, ci in enumerate(cands):
            kind, i, a = self.candidates[ci]
            if kind == "param":
                p = self.free_params[i]
                h = FD_STEP_ANGLE if p.quantity == "angle" else FD_STEP_LENGTH
                th = dict(theta)
                th[p.name] += h
                jac[:, :, k] = (self.residual(self.skeleton(th, delta), q) - r0) / h
            else:
                seg = int(sk0.marker_segment[i])
                col = np.zeros((f, m_count, 3))
                col[:, i, :] = poses.seg2world_R[:, seg, :, a]
                jac[:, :, k] = col.reshape(f, -1) * self.rowmask
        return jac

    def geometry_prior_w(self, cands: Sequence[int]) -> FloatArray:
        """(len(cands),) weights 1/SD of the geometry prior rows (g - c) / SD."""
        return np.array([1.0 / self._prior(ci)[1] for ci in cands])

    def geometry_prior_c(self, cands: Sequence[int]) -> FloatArray:
        """(len(cands),) prior means of the geometry unknowns (as changes from the template)."""
        return np.array([self._prior(ci)[0] for ci in cands])

    def _prior(self, ci: int) -> tuple[float, float]:
        """(mean as a change from the template value, SD) of candidate ci.

        A parameter with PRIOR and SD > 0 uses them; anything else is pulled weakly to its
        template value (``prior_sd_mm`` / ``prior_sd_rad``)."""
        kind, i, _ = self.candidates[ci]
        if kind == "param":
            p = self.free_params[i]
            if p.prior is not None and p.sd is not None and p.sd > 0:
                return p.prior - self.base_values[p.name], p.sd
            if p.quantity == "angle":
                return 0.0, self.opt.prior_sd_rad
        return 0.0, self.opt.prior_sd_mm

    def max_se(self, ci: int) -> float:
        kind, i, _ = self.candidates[ci]
        if kind == "param" and self.free_params[i].quantity == "angle":
            return self.opt.max_se_rad
        return self.opt.max_se_mm


def _solve_pose_block(h: FloatArray, b: FloatArray) -> FloatArray:
    """Solve the (possibly near-singular) per-frame pose system h x = b."""
    try:
        return np.asarray(np.linalg.solve(h, b), dtype=np.float64)
    except np.linalg.LinAlgError:
        return np.asarray(np.linalg.lstsq(h, b, rcond=None)[0], dtype=np.float64)


def _lm(
    prob: _Problem,
    q: FloatArray,
    g: FloatArray,
    *,
    fit_geometry: bool,
    max_iterations: int,
) -> tuple[FloatArray, FloatArray, int]:
    """Levenberg-Marquardt over (q of every frame, g); Schur complement on the pose blocks."""
    lam = 1e-3
    theta, delta = prob.unpack(g)
    sk = prob.skeleton(theta, delta)
    wg = prob.geometry_prior_w(prob.active) if fit_geometry else np.zeros(0)
    cg = prob.geometry_prior_c(prob.active) if fit_geometry else np.zeros(0)

    def total(sk_: Skeleton, q_: FloatArray, g_: FloatArray) -> float:
        return prob.cost(sk_, q_) + float(np.sum(((g_ - cg) * wg) ** 2)) if g_.size else prob.cost(sk_, q_)

    cost = total(sk, q, g)
    it = 0
    nf = q.shape[0]
    fd = prob.free_dof
    for it in range(1, max_iterations + 1):
        r0 = prob.residual(sk, q)
        jq = prob.pose_jacobian(sk, q, r0)  # (F, R, Dq)
        rp = prob.prior_residual(q)  # (F, Dq)
        hqq = np.einsum("fri,frj->fij", jq, jq)
        hqq[:, np.arange(len(fd)), np.arange(len(fd))] += prob.prior_w**2
        bq = -(np.einsum("fri,fr->fi", jq, r0) + prob.prior_w * rp)
        if fit_geometry and prob.active:
            jg = prob.geometry_jacobian(prob.active, theta, delta, q, r0)
            hqg = np.einsum("fri,frj->fij", jq, jg)
            hgg = np.einsum("fri,frj->ij", jg, jg) + np.diag(wg**2)
            bg = -np.einsum("fri,fr->i", jg, r0) - wg**2 * (g - cg)
        improved = False
        for _ in range(12):
            dq_diag = hqq[:, np.arange(len(fd)), np.arange(len(fd))]
            hqq_d = hqq.copy()
            hqq_d[:, np.arange(len(fd)), np.arange(len(fd))] += lam * (dq_diag + 1e-9)
            dg = np.zeros_like(g)
            if fit_geometry and prob.active:
                hinv_hqg = np.stack([_solve_pose_block(hqq_d[f], hqg[f]) for f in range(nf)])
                hinv_bq = np.stack([_solve_pose_block(hqq_d[f], bq[f]) for f in range(nf)])
                s = hgg - np.einsum("fij,fik->jk", hqg, hinv_hqg)
                s[np.diag_indices_from(s)] += lam * (np.diag(hgg) + 1e-9)
                rhs = bg - np.einsum("fij,fi->j", hqg, hinv_bq)
                dg = _solve_pose_block(s, rhs)
                dqf = hinv_bq - np.einsum("fij,j->fi", hinv_hqg, dg)
            else:
                dqf = np.stack([_solve_pose_block(hqq_d[f], bq[f]) for f in range(nf)])
            q_new = q.copy()
            q_new[:, fd] += dqf
            g_new = g + dg
            th_new, de_new = prob.unpack(g_new)
            sk_new = prob.skeleton(th_new, de_new)
            c_new = total(sk_new, q_new, g_new)
            if np.isfinite(c_new) and c_new < cost:
                step = max(float(np.max(np.abs(dqf))) if dqf.size else 0.0, float(np.max(np.abs(dg))) if dg.size else 0.0)
                rel = (cost - c_new) / max(cost, 1e-12)
                q, g, sk, cost, theta, delta = q_new, g_new, sk_new, c_new, th_new, de_new
                lam = max(lam / 3.0, 1e-9)
                improved = True
                if rel < 1e-6 or step < 1e-5:
                    return q, g, it
                break
            lam *= 4.0
        if not improved:
            break
    return q, g, it


def _initial_pose(prob: _Problem, sk: Skeleton) -> FloatArray:
    """Start every frame at the joint MEAN, with Free joints placed by a rigid fit of their markers."""
    nf = prob.obs.shape[0]
    q = np.tile(sk.zero_state(), (nf, 1))
    for s in range(sk.n_segments):
        if int(sk.joint_type[s]) != JointType.FREE:
            continue
        mk = np.flatnonzero(sk.marker_segment == s)
        d0 = int(sk.dof_start[s])
        for f in range(nf):
            vis = mk[prob.seen[f, mk]]
            if vis.size < 3:
                continue
            poses = forward(sk, q[f])
            w_r, w_t = _kabsch(sk.marker_local[vis], prob.obs[f, vis])
            jr = poses.joint2world_R[0, s]
            jt = poses.joint2world_t[0, s]
            m_r = jr.T @ w_r @ sk.post_R[s].T
            m_t = jr.T @ (w_t - jt) - m_r @ sk.post_t[s]
            q[f, d0 : d0 + 3] = matrix_to_helical(m_r)
            q[f, d0 + 3 : d0 + 6] = m_t
    return q


def _select(prob: _Problem, q: FloatArray) -> dict[int, str]:
    """Decide which candidates are fitted; returns a held status for each held candidate."""
    theta = prob.template_theta()
    delta = np.zeros((len(prob.model.markers), 3))
    sk = prob.skeleton(theta, delta)
    r0 = prob.residual(sk, q)
    jq = prob.pose_jacobian(sk, q, r0)
    cands = list(range(len(prob.candidates)))
    jg = prob.geometry_jacobian(cands, theta, delta, q, r0)
    nf = q.shape[0]
    norms = np.sqrt(np.einsum("frk,frk->k", jg, jg))
    # eliminate the pose of each frame, its prior included: project the augmented columns
    # [c; 0] off the span of [J_q; diag(prior_w)] (the Schur complement in Gram-Schmidt form)
    nq = len(prob.free_dof)
    proj = np.empty((nf, jg.shape[1] + nq, len(cands)))
    for f in range(nf):
        a = np.vstack([jq[f], np.diag(prob.prior_w)])
        u, sv, _ = np.linalg.svd(a, full_matrices=False)
        keep = sv > 1e-12 * max(float(sv[0]) if sv.size else 0.0, 1e-300)
        uk = u[:, keep]
        c = np.vstack([jg[f], np.zeros((nq, len(cands)))])
        proj[f] = c - uk @ (uk.T @ c)
    flat = proj.reshape(-1, len(cands))
    pruned: set[int] = set()
    for _round in range(len(cands) + 1):
        held: dict[int, str] = {k: "undetermined" for k in pruned}
        basis: list[FloatArray] = []
        chosen: list[int] = []
        for k in cands:
            if k in pruned:
                continue
            if norms[k] <= 1e-9:
                held[k] = "no-effect"
                continue
            v = flat[:, k].copy()
            for _ in range(2):
                for b in basis:
                    v -= b * float(b @ v)
            nv = float(np.linalg.norm(v))
            if nv <= prob.opt.rel_tol * norms[k]:
                held[k] = "not-separable"
                continue
            if prob.opt.noise_mm / nv > prob.max_se(k):
                held[k] = "undetermined"
                continue
            basis.append(v / nv)
            chosen.append(k)
        # the greedy test is optimistic for early columns: drop the lowest-priority column whose
        # standard error (with every chosen column) is out of bounds, then choose again (a column
        # held because of the dropped one may now be the better choice)
        if not chosen:
            break
        a = flat[:, chosen]
        cov = np.linalg.pinv(a.T @ a)
        se = prob.opt.noise_mm * np.sqrt(np.clip(np.diag(cov), 0.0, None))
        bad = np.flatnonzero(se > np.array([prob.max_se(k) for k in chosen]))
        if bad.size == 0:
            break
        pruned.add(chosen[int(bad[-1])])
    prob.active = chosen
    return held


def _canonical_state(jt: int, v: FloatArray) -> FloatArray:
    """The same joint rotation with the smallest angles: hinge / HardySpicer angles in (-pi, pi],
    a helical vector (Ball, Free rotation part) shortened below pi."""
    out = v.copy()
    if jt in (JointType.HINGE, JointType.HARDYSPICER):
        out = (out + math.pi) % (2.0 * math.pi) - math.pi
    elif jt in (JointType.BALL, JointType.FREE):
        h = out[:3]
        n = float(np.linalg.norm(h))
        if n > math.pi:
            k = math.floor((n + math.pi) / (2.0 * math.pi))
            out[:3] = h * (1.0 - 2.0 * math.pi * k / n)
    return out


def _static_means(sk: Skeleton, q: FloatArray) -> dict[str, FloatArray]:
    """Segment name -> the mean fitted static state of its joint, for every non-root joint with
    DOFs (locked entries keep their lock values). Roots keep theirs: where the subject stood in the
    room is not a property of the subject."""
    out: dict[str, FloatArray] = {}
    for s in range(sk.n_segments):
        n = int(sk.dof_count[s])
        if int(sk.parent[s]) < 0 or n == 0:
            continue
        d0 = int(sk.dof_start[s])
        states = np.stack([_canonical_state(int(sk.joint_type[s]), q[f, d0 : d0 + n]) for f in range(q.shape[0])])
        mv = states.mean(axis=0)
        lk = sk.dof_locked[d0 : d0 + n]
        mv[lk] = sk.dof_lock_value[d0 : d0 + n][lk]
        out[sk.segment_names[s]] = mv
    return out


def calibrate_from_frames(
    model: TemplateModel,
    frames: Sequence[npt.ArrayLike],
    *,
    marker_names: Sequence[str] | None = None,
    subject: str | None = None,
    options: CalibrationOptions | None = None,
    compile_fn: Compile | None = None,
    write_vsk: bool = True,
    require_markers: bool = True,
) -> CalibrationResult:
    """Calibrate ``model`` from labeled static frames.

    frames: each an (M, 3) array in mm, world, NaN where a marker is unseen; in the model's
        marker order, or in the order of ``marker_names`` (names the model lacks are ignored).
    subject: the subject's name (default: the model's name).
    require_markers: False treats required markers that are never seen like missing optional
        ones (for intermediate passes, e.g. labeling and calibrating in turn).
    Raises CalibrationError when no frame is usable or required markers are never seen.
    """
    opt = options or CalibrationOptions()
    cfn: Compile = compile_fn or _default_compile
    names = [m.name for m in model.markers]
    if not frames:
        raise CalibrationError("no frames to calibrate from")
    arrs = [np.asarray(f, dtype=np.float64) for f in frames]
    if marker_names is not None:
        idx = {n: i for i, n in enumerate(marker_names)}
        obs = np.full((len(arrs), len(names), 3), np.nan)
        for f, a in enumerate(arrs):
            if a.shape != (len(marker_names), 3):
                raise CalibrationError(f"frame {f} has shape {a.shape}, expected ({len(marker_names)}, 3)")
            for m, n in enumerate(names):
                if n in idx:
                    obs[f, m] = a[idx[n]]
    else:
        for f, a in enumerate(arrs):
            if a.shape != (len(names), 3):
                raise CalibrationError(f"frame {f} has shape {a.shape}, expected ({len(names)}, 3) (model marker order)")
        obs = np.stack(arrs)
    seen = np.all(np.isfinite(obs), axis=2)
    usable = seen.any(axis=1)
    obs, seen = obs[usable], seen[usable]
    if obs.shape[0] == 0:
        raise CalibrationError("no frame has any of the model's markers")
    if obs.shape[0] > MAX_CALIBRATION_FRAMES:
        pick = np.unique(np.linspace(0, obs.shape[0] - 1, MAX_CALIBRATION_FRAMES).round().astype(np.int64))
        obs, seen = obs[pick], seen[pick]
    ever = seen.any(axis=0)
    missing = [names[m] for m in range(len(names)) if not ever[m]]
    status = {m.name: m.status for m in model.markers}
    required_missing = [n for n in missing if status[n] in ("required", "")]
    if required_missing and require_markers:
        raise CalibrationError(
            f"the static trial lacks required marker(s) of {model.name!r}: {', '.join(required_missing)}"
        )
    missing_optional = tuple(missing)

    prob = _Problem(model, obs, seen, cfn, opt)
    sk0 = prob.template_skel
    q = _initial_pose(prob, sk0)
    g0 = np.zeros(0)
    q, _, it0 = _lm(prob, q, g0, fit_geometry=False, max_iterations=POSE_ONLY_ITERATIONS)
    before = _residual_stats(names, prob.residual(sk0, q).reshape(obs.shape), seen)

    held = _select(prob, q)
    g = np.zeros(len(prob.active))
    q, g, it1 = _lm(prob, q, g, fit_geometry=True, max_iterations=opt.max_iterations)
    theta, delta = prob.unpack(g)
    sk = prob.skeleton(theta, delta)
    r = prob.residual(sk, q)
    after = _residual_stats(names, r.reshape(obs.shape), seen)

    # standard errors at the solution
    n_obs = int(seen.sum()) * 3
    n_unk = q.shape[0] * len(prob.free_dof) + len(prob.active)
    ssr = float(np.sum(r * r))
    sigma = math.sqrt(ssr / (n_obs - n_unk)) if n_obs > n_unk else float("nan")
    se_g = np.full(len(prob.active), np.nan)
    if prob.active:
        jq = prob.pose_jacobian(sk, q, r)
        jg = prob.geometry_jacobian(prob.active, theta, delta, q, r)
        hqq = np.einsum("fri,frj->fij", jq, jq)
        d = np.arange(len(prob.free_dof))
        hqq[:, d, d] += prob.prior_w**2
        hqg = np.einsum("fri,frj->fij", jq, jg)
        s = np.einsum("fri,frj->ij", jg, jg) + np.diag(prob.geometry_prior_w(prob.active) ** 2) - np.einsum(
            "fij,fik->jk", hqg, np.stack([_solve_pose_block(hqq[f], hqg[f]) for f in range(q.shape[0])])
        )
        sig = sigma if math.isfinite(sigma) and sigma > 0 else opt.noise_mm
        cov_g = sig**2 * np.linalg.pinv(s)
        se_g = np.sqrt(np.clip(np.diag(cov_g), 0.0, None))
        # propagate to every marker coordinate: d marker_local / d g, then J cov J^T
        jl = np.zeros((len(model.markers), 3, len(prob.active)))
        for k, ci in enumerate(prob.active):
            kind, i, ax = prob.candidates[ci]
            if kind == "coord":
                jl[i, ax, k] = 1.0
            else:
                p = prob.free_params[i]
                h = FD_STEP_ANGLE if p.quantity == "angle" else FD_STEP_LENGTH
                th = dict(theta)
                th[p.name] += h
                jl[:, :, k] = (prob.skeleton(th, delta).marker_local - sk.marker_local) / h
        var_l = np.einsum("mak,kl,mal->ma", jl, cov_g, jl)
        se_local = np.where(var_l > 1e-12, np.sqrt(np.clip(var_l, 0.0, None)), np.nan)
    else:
        se_local = np.full((len(model.markers), 3), np.nan)

    pos_of = {ci: k for k, ci in enumerate(prob.active)}
    params: list[ParameterEstimate] = []
    cand_of = {i: ci for ci, (kind, i, _) in enumerate(prob.candidates) if kind == "param"}
    for i, p in enumerate(prob.free_params):
        ci = cand_of.get(i, -1)
        params.append(
            ParameterEstimate(
                name=p.name,
                quantity=p.quantity,
                template_value=prob.base_values[p.name],
                value=theta[p.name],
                se=float(se_g[pos_of[ci]]) if ci in pos_of else float("nan"),
                status="fitted" if ci in pos_of else held.get(ci, "static"),
            )
        )
    coord_status: dict[tuple[int, int], tuple[str, float]] = {}
    for ci, (kind, i, ax) in enumerate(prob.candidates):
        if kind == "coord":
            coord_status[(i, ax)] = ("fitted", float(se_g[pos_of[ci]])) if ci in pos_of else (held[ci], float("nan"))
    markers: list[MarkerEstimate] = []
    for m, mk in enumerate(model.markers):
        sts = [
            (coord_status.get((m, a), ("parametric", 0.0))[0], float(se_local[m, a])) for a in range(3)
        ]
        tl = sk0.marker_local[m]
        cl = sk.marker_local[m]
        markers.append(
            MarkerEstimate(
                name=mk.name,
                segment=mk.segment,
                template_local=(float(tl[0]), float(tl[1]), float(tl[2])),
                local=(float(cl[0]), float(cl[1]), float(cl[2])),
                status="missing" if mk.name in missing_optional else "seen",
                coordinates=(sts[0][0], sts[1][0], sts[2][0]),
                se=(sts[0][1], sts[1][1], sts[2][1]),
            )
        )
    subj = subject or model.name
    report = CalibrationReport(
        subject=subj,
        template=model.path,
        frames_used=int(obs.shape[0]),
        markers_seen=int(ever.sum()),
        missing_optional=missing_optional,
        before=before,
        after=after,
        sigma_mm=sigma,
        iterations=it0 + it1,
        parameters=tuple(params),
        markers=tuple(markers),
    )
    values = model.parameter_values(theta)
    means = _static_means(sk, q) if opt.update_mean else {}
    if means:
        mean = sk.mean.copy()
        for s_name, mv in means.items():
            si = sk.segment_index(s_name)
            d0 = int(sk.dof_start[si])
            mean[d0 : d0 + len(mv)] = mv
        sk = dataclasses.replace(sk, mean=mean)
    vsk = b""
    if write_vsk:
        from vststream.calibration import vsk_writer

        vsk = vsk_writer.write_vsk(model, values, sk.marker_local, subject=subj, joint_means=means)
    return CalibrationResult(
        model=model,
        subject=subj,
        values=values,
        overrides=dict(theta),
        marker_local=sk.marker_local.copy(),
        skeleton=dataclasses.replace(sk, name=subj),
        poses=q,
        report=report,
        vsk_bytes=vsk,
    )
