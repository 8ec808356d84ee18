"""A small pure-numpy Gauss–Newton fit, used only when ``vststream.solving`` is not importable.

The project's solver (``vststream.solving.Solver``) is the one the labeler is built for; this
module keeps the labeler usable (and testable) without it. Same call shape and result fields:
``fit(observed (M, 3) NaN rows unseen, q0) -> result`` with ``q``, ``seg2world_R/t``,
``seg2parent_R/t``, ``model_markers``, ``residuals``, ``occluded``, ``quality``, ``rms_mm``.

Method: analytic Jacobian (rotation DOF: ``axis_world × (marker − joint centre)``; translation
DOF: the axis), multiplicative (exp-map) updates for Ball and Free rotations, Levenberg damping,
a weak prior toward the joint MEAN, locked DOFs held. Cost is a few hundred µs per iteration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vststream.geometry.rotations import helical_to_matrix, matrix_to_helical
from vststream.kinematics.forward import Poses, forward
from vststream.kinematics.tree import JointType, Skeleton

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

#: Bound on Gauss–Newton iterations per call.
MAX_ITERATIONS = 20
#: Coordinates beyond this magnitude (mm) are treated as unseen.
MAX_ABS_MM = 1.0e6


@dataclass(frozen=True, slots=True, kw_only=True)
class FallbackFitResult:
    q: FloatArray
    seg2world_R: FloatArray
    seg2world_t: FloatArray
    seg2parent_R: FloatArray
    seg2parent_t: FloatArray
    model_markers: FloatArray
    residuals: FloatArray
    occluded: BoolArray
    quality: float
    rms_mm: float
    iterations: int
    converged: bool


def seg2parent(skel: Skeleton, seg_R: FloatArray, seg_t: FloatArray) -> tuple[FloatArray, FloatArray]:
    """World segment poses (S,3,3), (S,3) -> poses relative to the parent (roots: world)."""
    rel_R = seg_R.copy()
    rel_t = seg_t.copy()
    for s in range(skel.n_segments):
        p = int(skel.parent[s])
        if p >= 0:
            rel_R[s] = seg_R[p].T @ seg_R[s]
            rel_t[s] = seg_R[p].T @ (seg_t[s] - seg_t[p])
    return rel_R, rel_t


class FallbackSolver:
    """Numpy Gauss–Newton on the joint state of one skeleton (see the module docstring)."""

    def __init__(self, skel: Skeleton, *, max_iterations: int = 3, prior_scale: float = 1.0) -> None:
        self.skel = skel
        self.max_iterations = int(min(max(max_iterations, 1), MAX_ITERATIONS))
        self.prior_scale = float(prior_scale)
        n_s = skel.n_segments
        sub = skel.subtree_mask()
        # (M, S): marker m moves with the joint of segment s
        self._moves = sub[:, skel.marker_segment].T.copy()
        cov = skel.covariance
        info = np.zeros_like(cov)
        for s in range(n_s):
            a, c = int(skel.dof_start[s]), int(skel.dof_count[s])
            if c:
                blk = cov[a : a + c, a : a + c]
                try:
                    info[a : a + c, a : a + c] = np.linalg.inv(blk + 1e-9 * np.eye(c))
                except np.linalg.LinAlgError:
                    info[a : a + c, a : a + c] = 0.0
        # A weak prior: it keeps unobserved DOFs plausible without biasing observed ones.
        self._prior_info = info * 1e-2 * self.prior_scale
        self._free = ~skel.dof_locked
        seg_has = np.zeros(n_s, dtype=bool)
        seg_has[skel.marker_segment] = True
        self._seg_has_markers = seg_has

    def _jacobian(self, q: FloatArray, poses: Poses) -> FloatArray:
        skel = self.skel
        m = skel.n_markers
        jac = np.zeros((m, 3, skel.n_dof))
        x = poses.markers[0]
        for s in range(skel.n_segments):
            cnt = int(skel.dof_count[s])
            if cnt == 0:
                continue
            d0 = int(skel.dof_start[s])
            jr = poses.joint2world_R[0, s]
            jc = poses.joint2world_t[0, s]
            jt = int(skel.joint_type[s])
            axes: list[FloatArray]
            centre = jc
            trans_axes: list[FloatArray] = []
            if jt == JointType.HINGE:
                axes = [jr @ skel.axes[s, 0]]
            elif jt == JointType.HARDYSPICER:
                r0 = helical_to_matrix(skel.axes[s, 0] * q[d0])
                axes = [jr @ skel.axes[s, 0], jr @ r0 @ skel.axes[s, 1]]
            elif jt == JointType.BALL:
                rm = jr @ helical_to_matrix(q[d0 : d0 + 3])
                axes = [rm[:, 0], rm[:, 1], rm[:, 2]]
            else:  # FREE
                rm = jr @ helical_to_matrix(q[d0 : d0 + 3])
                axes = [rm[:, 0], rm[:, 1], rm[:, 2]]
                centre = jc + jr @ q[d0 + 3 : d0 + 6]
                trans_axes = [jr[:, 0], jr[:, 1], jr[:, 2]]
            sel = self._moves[:, s]
            lever = x[sel] - centre
            for k, ax in enumerate(axes):
                jac[sel, :, d0 + k] = np.cross(ax, lever)
            for k, ax in enumerate(trans_axes):
                jac[sel, :, d0 + 3 + k] = ax
        return jac

    def _update(self, q: FloatArray, dq: FloatArray) -> FloatArray:
        skel = self.skel
        out = q + dq
        for s in range(skel.n_segments):
            jt = int(skel.joint_type[s])
            if jt in (JointType.BALL, JointType.FREE):
                d0 = int(skel.dof_start[s])
                r = helical_to_matrix(q[d0 : d0 + 3]) @ helical_to_matrix(dq[d0 : d0 + 3])
                out[d0 : d0 + 3] = matrix_to_helical(r)
        out[skel.dof_locked] = skel.dof_lock_value[skel.dof_locked]
        return out

    def fit(
        self,
        observed: npt.ArrayLike,
        q0: npt.ArrayLike | None = None,
        *,
        weights: npt.ArrayLike | None = None,
        iterations: int | None = None,
    ) -> FallbackFitResult:
        skel = self.skel
        obs = np.asarray(observed, dtype=np.float64).reshape(skel.n_markers, 3)
        seen = np.isfinite(obs).all(axis=1) & (np.abs(obs) < MAX_ABS_MM).all(axis=1)
        w = skel.marker_weight.astype(np.float64).copy()
        if weights is not None:
            w = w * np.asarray(weights, dtype=np.float64).reshape(-1)
        seen &= w > 0
        q = skel.zero_state() if q0 is None else np.asarray(q0, dtype=np.float64).copy()
        if not np.isfinite(q).all():
            q = skel.zero_state()
        n_it = self.max_iterations if iterations is None else int(min(max(iterations, 1), MAX_ITERATIONS))
        free = self._free
        lam = 1e-3
        poses = forward(skel, q)
        n_done = 0
        converged = False
        ws = w[seen]
        if seen.any():
            for _ in range(n_it):
                n_done += 1
                r = (obs[seen] - poses.markers[0, seen]).reshape(-1)
                jac = self._jacobian(q, poses)[seen][:, :, free].reshape(-1, int(free.sum()))
                wr = np.repeat(ws, 3)
                h = jac.T @ (jac * wr[:, None])
                pi = self._prior_info[np.ix_(free, free)]
                dev = (q - skel.mean)[free]
                g = jac.T @ (r * wr) - pi @ dev
                h = h + pi + np.diag(lam * np.diag(h) + 1e-6)
                try:
                    step = np.linalg.solve(h, g)
                except np.linalg.LinAlgError:
                    break
                if not np.isfinite(step).all():
                    break
                dq = np.zeros(skel.n_dof)
                dq[free] = step
                q = self._update(q, dq)
                poses = forward(skel, q)
                if float(np.abs(step).max()) < 1e-5:
                    converged = True
                    break
        model = poses.markers[0]
        res = np.full(skel.n_markers, np.nan)
        res[seen] = np.linalg.norm(obs[seen] - model[seen], axis=1)
        rms = float(np.sqrt(np.mean(res[seen] ** 2))) if seen.any() else float("nan")
        seg_seen = np.zeros(skel.n_segments, dtype=bool)
        seg_seen[skel.marker_segment[seen]] = True
        sub = skel.subtree_mask()
        occluded = np.where(self._seg_has_markers, ~seg_seen, ~(sub & seg_seen[None, :]).any(axis=1))
        frac = float(seen.mean()) if skel.n_markers else 0.0
        quality = 0.0 if not seen.any() else float(frac * np.exp(-rms / 20.0))
        seg_R = poses.seg2world_R[0]
        seg_t = poses.seg2world_t[0]
        rel_R, rel_t = seg2parent(skel, seg_R, seg_t)
        return FallbackFitResult(
            q=q,
            seg2world_R=seg_R,
            seg2world_t=seg_t,
            seg2parent_R=rel_R,
            seg2parent_t=rel_t,
            model_markers=model,
            residuals=res,
            occluded=occluded,
            quality=quality,
            rms_mm=rms,
            iterations=n_done,
            converged=converged,
        )
