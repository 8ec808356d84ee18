"""``Solver``: per-frame kinematic fit of one subject from labeled markers.

Levenberg–Marquardt on the joint state (algorithm in ``vststream.solving.kernels``) with
analytic Jacobians in exp-map tangent coordinates (``vststream.kinematics.jacobian``):

- marker weights: ``marker_weight · (marker_covariance + marker_noise_mm² I)⁻¹`` in the segment
  frame (rotated to the world each iteration), times the per-frame ``weights``;
- MAP prior from the joints' MEAN / COVARIANCE (information ``prior_scale · C⁻¹`` on the free
  entries of each joint; Vicon's covariances are range-based and wide, so the prior decides
  only what the markers leave open; roots get no prior unless ``root_prior``: a root's MEAN is
  a place in the volume, not a statistic of the motion, so an unseen root stays at the warm
  start), plus a pull towards the warm start (``hold_sd_rad``: the expected change per frame,
  None = off) on the DOFs the seen markers do not determine: an unseen hand stays where it
  was and relaxes slowly towards the MEAN instead of jumping there, and a seen segment is
  never biased by it;
- optional robust loss (``robust_mm``): Huber on each marker's residual, so one wrong label
  pulls the fit linearly instead of quadratically (off by default: plain least squares);
- locked DOFs (numbers in ``T``) are held at their values;
- LM damping with accept/reject: the objective never rises, whatever the input; steps are
  bounded (``MAX_STEP_RAD``, ``MAX_STEP_MM``);
- per DOF, a determinacy test on the geometry of the seen markers (the DOF's marginal standard
  deviation for 1 mm of marker noise below ``determined_sd_rad``, or ``determined_sd_rad ·
  length_scale_mm`` for translations), evaluated at the warm start; a segment with an
  undetermined DOF, or an occluded parent, or fewer than ``min_markers_per_segment`` of its
  own markers in view (default 0: the geometry alone decides), is flagged occluded.

Cost per frame on this 2-core VM (demo model, 39 markers, 40 DOF): ≈ 47 µs for the fixed part
(dispatch, FK, normal equations, determinacy) plus ≈ 21 µs per iteration; see
``benchmarks/bench_solver.py``. The first ``Solver`` on a machine compiles the kernel (tens of
seconds, cached on disk afterwards: set ``NUMBA_CACHE_DIR`` where the package is read-only).

``backend="numba"`` (default) runs one compiled kernel per frame; ``backend="numpy"`` is the
reference path the tests compare against.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from vststream.geometry.rotations import matrix_to_helical
from vststream.kinematics.forward import forward
from vststream.kinematics.jacobian import KIND_TRANS, tangent_layout
from vststream.kinematics.tree import JointType, Skeleton
from vststream.solving.fit import FitResult
from vststream.solving.kernels import (
    N_STATS,
    STAT_CONVERGED,
    STAT_COST,
    STAT_FRAC_DETERMINED,
    STAT_ITERATIONS,
    STAT_N_USED,
    STAT_RMS,
    nb_fit,
)
from vststream.solving.reference import Constants, fit_reference

FloatArray = npt.NDArray[np.float64]

#: Coordinates beyond this (mm, any axis) are treated as not seen: a 1 km volume bound.
MAX_ABS_COORD_MM = 1.0e6
#: Largest rotation entry of one step (rad) and largest translation entry (mm).
MAX_STEP_RAD = 1.0
MAX_STEP_MM = 1000.0
#: Upper bound of ``iterations`` per call (a caller asking for more gets this many).
MAX_ITERATIONS = 200

Backend = Literal["numba", "numpy"]


def _spd_inverse(c: FloatArray) -> FloatArray:
    """Pseudo-inverse of a symmetric positive semi-definite matrix (non-finite -> zeros)."""
    if c.size == 0:
        return np.zeros_like(c)
    if not np.all(np.isfinite(c)):
        return np.zeros_like(c)
    s = 0.5 * (c + c.T)
    w, v = np.linalg.eigh(s)
    tol = max(float(w.max()), 0.0) * 1e-12
    inv_w = np.where(w > tol, 1.0 / np.where(w > tol, w, 1.0), 0.0)
    out: FloatArray = (v * inv_w) @ v.T
    return out


class Solver:
    """Compiled once per skeleton; ``fit`` once per frame. ``fit`` keeps no state between calls and
    the numba kernel releases the GIL, so subjects can be solved from several threads."""

    def __init__(
        self,
        skel: Skeleton,
        *,
        max_iterations: int = 3,
        tolerance: float = 1e-3,
        prior_scale: float = 1.0,
        min_markers_per_segment: int = 0,
        backend: Backend = "numba",
        marker_noise_mm: float = 1.0,
        hold_sd_rad: float | None = 0.05,
        determined_sd_rad: float = 0.1,
        length_scale_mm: float = 100.0,
        quality_scale_mm: float = 10.0,
        root_prior: bool = False,
        robust_mm: float | None = None,
    ) -> None:
        if backend not in ("numba", "numpy"):
            raise ValueError(f"Solver backend must be 'numba' or 'numpy', not {backend!r}")
        if max_iterations < 0:
            raise ValueError(f"max_iterations must be >= 0, got {max_iterations}")
        for what, v in (("tolerance", tolerance), ("prior_scale", prior_scale), ("marker_noise_mm", marker_noise_mm),
                        ("determined_sd_rad", determined_sd_rad), ("length_scale_mm", length_scale_mm),
                        ("quality_scale_mm", quality_scale_mm)):
            if not (np.isfinite(v) and v >= 0.0):
                raise ValueError(f"Solver {what} must be a finite number >= 0, got {v}")
        if robust_mm is not None and not (np.isfinite(robust_mm) and robust_mm > 0.0):
            raise ValueError(f"Solver robust_mm must be > 0 or None, got {robust_mm}")
        self.robust_mm = 0.0 if robust_mm is None else float(robust_mm)
        if hold_sd_rad is not None and not (np.isfinite(hold_sd_rad) and hold_sd_rad > 0.0):
            raise ValueError(f"Solver hold_sd_rad must be > 0 or None, got {hold_sd_rad}")
        self.skel = skel
        self.backend: Backend = backend
        self.max_iterations = int(max_iterations)
        self.tolerance = float(tolerance)
        self.quality_scale_mm = float(quality_scale_mm)
        self.layout = tangent_layout(skel)
        self.constants = self._constants(
            prior_scale=prior_scale, min_markers=min_markers_per_segment, noise=marker_noise_mm, hold_sd=hold_sd_rad,
            det_sd=determined_sd_rad, length=max(length_scale_mm, 1e-9), root_prior=root_prior,
        )
        self._sk: tuple[Any, ...] = tuple(
            np.ascontiguousarray(a)
            for a in (skel.parent, skel.joint_type, skel.dof_start, skel.dof_count, skel.pre_R, skel.pre_t,
                      skel.post_R, skel.post_t, skel.axes, skel.marker_segment, skel.marker_local)
        )
        k = self.constants
        lay = self.layout
        self._const: tuple[Any, ...] = (
            np.ascontiguousarray(lay.dof_kind), np.ascontiguousarray(lay.rot_mode), np.ascontiguousarray(lay.chain),
            np.ascontiguousarray(lay.chain_len), np.ascontiguousarray(lay.elim_order), k.w_local, k.free, k.lock_value, k.q_default, k.prior_info,
            k.prior_mean, k.hold_info, k.damp_floor, k.step_scale, k.step_limit, k.ridge, k.det_var_max, k.own_needed,
        )
        self._mdn = (skel.n_markers, skel.n_dof, skel.n_segments)
        self._ones = np.ones(skel.n_markers)
        self._quality_div = max(self.quality_scale_mm, 1e-12)
        self._args: tuple[Any, ...] = self._sk + self._const
        self._kernel: Callable[..., None] = nb_fit
        self.warmup_s = 0.0
        if backend == "numba":
            t0 = time.perf_counter()
            self.fit(np.full((skel.n_markers, 3), np.nan), iterations=1)
            self.warmup_s = time.perf_counter() - t0

    # ------------------------------------------------------------------------------------------

    def _constants(self, *, prior_scale: float, min_markers: int, noise: float, hold_sd: float | None,
                   det_sd: float, length: float, root_prior: bool) -> Constants:
        skel = self.skel
        d, m, n = skel.n_dof, skel.n_markers, skel.n_segments
        is_trans = self.layout.dof_kind == KIND_TRANS
        free = ~skel.dof_locked.astype(bool)
        w_local = np.zeros((m, 3, 3))
        for i in range(m):
            c = skel.marker_covariance[i]
            w = float(skel.marker_weight[i])
            if not (np.all(np.isfinite(c)) and np.isfinite(w) and w > 0.0):
                continue
            sym = 0.5 * (c + c.T)
            ev, vec = np.linalg.eigh(sym)
            ev = np.clip(ev, 0.0, None) + noise * noise
            if np.any(ev <= 0.0):
                continue  # zero covariance and zero noise: no finite weight; the marker is ignored
            w_local[i] = w * ((vec / ev) @ vec.T)
        prior_info = np.zeros((d, d))
        for s in range(n):
            d0, c = int(skel.dof_start[s]), int(skel.dof_count[s])
            idx = np.arange(d0, d0 + c)[free[d0 : d0 + c]]
            if idx.size and (root_prior or skel.parent[s] >= 0):
                prior_info[np.ix_(idx, idx)] = prior_scale * _spd_inverse(skel.covariance[np.ix_(idx, idx)])
        mean = np.where(np.isfinite(skel.mean), skel.mean, 0.0)
        if hold_sd is None:
            hold = np.zeros(d)
        else:
            hold = np.where(is_trans, 1.0 / (hold_sd * length) ** 2, 1.0 / hold_sd**2)
        hold = np.where(free, hold, 0.0)
        own_model = np.bincount(skel.marker_segment, minlength=n) if m else np.zeros(n, dtype=np.int64)
        q_default = skel.zero_state()
        q_default = np.where(np.isfinite(q_default), q_default, 0.0)
        return Constants(
            w_local=np.ascontiguousarray(w_local),
            free=np.ascontiguousarray(free),
            lock_value=np.ascontiguousarray(np.where(np.isfinite(skel.dof_lock_value), skel.dof_lock_value, 0.0)),
            q_default=np.ascontiguousarray(q_default),
            prior_info=np.ascontiguousarray(prior_info),
            prior_mean=np.ascontiguousarray(mean),
            hold_info=np.ascontiguousarray(hold),
            damp_floor=np.where(is_trans, 1e-2 / length**2, 1e-2),
            step_scale=np.where(is_trans, 1.0 / length, 1.0),
            step_limit=np.where(is_trans, MAX_STEP_MM, MAX_STEP_RAD),
            ridge=np.where(is_trans, 1e-6 / length**2, 1e-6),
            det_var_max=np.where(is_trans, (det_sd * length) ** 2, det_sd**2),
            own_needed=np.minimum(own_model, max(int(min_markers), 0)).astype(np.int64),
        )

    # ------------------------------------------------------------------------------------------

    def fit(
        self,
        observed: npt.ArrayLike,
        q0: npt.ArrayLike | None = None,
        *,
        weights: npt.ArrayLike | None = None,
        iterations: int | None = None,
    ) -> FitResult:
        """Fit one frame. observed: (M, 3) mm world, NaN rows = not seen; q0: (D,) warm start
        (None: the prior mean, locked entries at their values); weights: (M,) multipliers of the
        model's marker weights (0 = ignore); iterations: overrides ``max_iterations``."""
        skel = self.skel
        m, d, n = self._mdn
        obs = np.ascontiguousarray(observed, dtype=np.float64)
        if obs.shape != (m, 3):
            raise ValueError(f"subject {skel.name!r}: observed markers must have shape ({m}, 3), got {obs.shape}")
        if q0 is None:
            qs = self.constants.q_default
        else:
            qs = np.ascontiguousarray(q0, dtype=np.float64)
            if qs.shape != (d,):
                raise ValueError(f"subject {skel.name!r}: q0 must have shape ({d},), got {qs.shape}")
        if weights is None:
            uw = self._ones  # read only in the kernels
        else:
            uw = np.ascontiguousarray(weights, dtype=np.float64)
            if uw.shape != (m,):
                raise ValueError(f"subject {skel.name!r}: weights must have shape ({m},), got {uw.shape}")
        n_it = self.max_iterations if iterations is None else min(max(int(iterations), 0), MAX_ITERATIONS)
        q: npt.NDArray[Any]
        used: npt.NDArray[Any]
        determined: npt.NDArray[Any]
        occluded: npt.NDArray[Any]
        if self.backend == "numba":
            q = np.empty(d)
            seg_r = np.empty((n, 3, 3))
            seg_t = np.empty((n, 3))
            loc_r = np.empty((n, 3, 3))
            loc_t = np.empty((n, 3))
            markers = np.empty((m, 3))
            resid = np.empty(m)
            used = np.empty(m, dtype=np.bool_)
            determined = np.empty(d, dtype=np.bool_)
            occluded = np.empty(n, dtype=np.bool_)
            stats = np.empty(N_STATS)
            self._kernel(*self._args, obs, uw, qs, n_it, self.tolerance, MAX_ABS_COORD_MM, self.robust_mm,
                         q, seg_r, seg_t, loc_r, loc_t, markers, resid, used, determined, occluded, stats)
        else:
            out = fit_reference(skel, self.layout, self.constants, obs, uw, qs, n_it, self.tolerance, MAX_ABS_COORD_MM,
                                self.robust_mm)
            q, seg_r, seg_t, loc_r, loc_t = out["q"], out["seg_R"], out["seg_t"], out["loc_R"], out["loc_t"]
            markers, resid, used = out["markers"], out["resid"], out["used"]
            determined, occluded, stats = out["determined"], out["occluded"], out["stats"]
        st = stats.tolist()
        n_used = int(st[STAT_N_USED])
        rms = float(st[STAT_RMS])
        if n_used == 0 or not math.isfinite(rms):
            quality = 0.0
        else:
            quality = float(st[STAT_FRAC_DETERMINED]) / (1.0 + (rms / self._quality_div) ** 2)
        return FitResult(
            q=q, seg2world_R=seg_r, seg2world_t=seg_t, seg2parent_R=loc_r, seg2parent_t=loc_t, model_markers=markers,
            residuals=resid, occluded=occluded, quality=quality, rms_mm=rms, iterations=int(st[STAT_ITERATIONS]),
            converged=bool(st[STAT_CONVERGED]), used=used, dof_determined=determined, n_used=n_used,
            cost=float(st[STAT_COST]),
        )

    # ------------------------------------------------------------------------------------------

    def fit_root_rigid(self, observed: npt.ArrayLike, q0: npt.ArrayLike | None = None) -> FloatArray:
        """Root pose(s) from a rigid (Kabsch) fit, for initialisation: (D,).

        Per root with a Free joint: its own seen markers if at least 3 are not collinear, else every
        seen marker of its subtree taken rigidly at the state ``q0`` (default: the prior mean, the
        neutral pose). The other entries keep ``q0``; locked entries keep their values. A root with
        fewer than 3 usable markers keeps ``q0``.
        """
        skel = self.skel
        obs = np.asarray(observed, dtype=np.float64)
        if obs.shape != (skel.n_markers, 3):
            raise ValueError(f"subject {skel.name!r}: observed markers must have shape ({skel.n_markers}, 3), got {obs.shape}")
        q = self.constants.q_default.copy() if q0 is None else np.array(q0, dtype=np.float64).reshape(skel.n_dof)
        q = np.where(np.isfinite(q), q, self.constants.q_default)
        with np.errstate(invalid="ignore"):
            seen = np.all(np.isfinite(obs), axis=1) & np.all(np.abs(obs) <= MAX_ABS_COORD_MM, axis=1)
        poses = forward(skel, q)
        sub = self.layout.marker_in_subtree
        for s in np.flatnonzero(skel.parent < 0):
            if int(skel.joint_type[s]) != JointType.FREE:
                continue
            own = seen & (skel.marker_segment == s)
            sel = own if _spread(obs[own]) else seen & sub[s]
            if not _spread(obs[sel]):
                continue
            # model marker positions in the root segment frame at q
            r_s, t_s = poses.seg2world_R[0, s], poses.seg2world_t[0, s]
            local = (poses.markers[0, sel] - t_s) @ r_s
            r_fit, t_fit = _kabsch(local, obs[sel])
            # seg2world = pre · J · post  ->  J = pre⁻¹ · seg2world · post⁻¹
            pre_r, pre_t, post_r, post_t = skel.pre_R[s], skel.pre_t[s], skel.post_R[s], skel.post_t[s]
            mr = pre_r.T @ r_fit @ post_r.T
            mt_w = t_fit - (pre_r @ mr) @ post_t
            mt = pre_r.T @ (mt_w - pre_t)
            d0 = int(skel.dof_start[s])
            q[d0 : d0 + 3] = matrix_to_helical(mr)
            q[d0 + 3 : d0 + 6] = mt
        free = self.constants.free
        out: FloatArray = np.where(free, q, self.constants.lock_value)
        return out


def _spread(p: FloatArray) -> bool:
    """At least 3 points that are not (nearly) collinear."""
    if p.shape[0] < 3:
        return False
    c = p - p.mean(axis=0)
    sv = np.linalg.svd(c, compute_uv=False)
    return bool(sv[1] > 1.0)  # mm: the second principal spread


def _kabsch(a: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """R, t minimising Σ |R a_i + t − b_i|²."""
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    h = (a - ca).T @ (b - cb)
    u, _, vt = np.linalg.svd(h)
    dd = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, dd if dd != 0 else 1.0]) @ u.T
    return r, cb - r @ ca
