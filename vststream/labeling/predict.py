"""Prediction of the next frame from the skeleton: damped constant velocity.

The state is the fitted joint state ``q`` and the model marker positions it gives (forward
kinematics of the fit, so *every* marker has a prediction, including occluded ones). The
next frame is predicted as ``x + alpha · gap · (x − x_prev)`` for the marker positions and the
same for ``q`` (the warm start of the fit); ``gap`` is the number of capture frames since the
last update. Velocities of Ball/Free rotation triples whose step exceeds ``MAX_ROT_STEP_RAD``
(a helical wrap near π, or a re-initialisation) are zeroed rather than extrapolated.

The prediction uncertainty per marker is ``sigma_pred`` plus a growth per frame the marker has
been unseen (its own segment's pose is then held by the prior, not measured), capped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vststream.kinematics.tree import JointType, Skeleton
from vststream.labeling.kernels import nb_predict, nb_prediction_sigma, nb_update

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

#: A rotation step larger than this between two frames is not extrapolated (rad).
MAX_ROT_STEP_RAD = 0.5
#: Largest frame gap extrapolated over by default (0.1 s at 240 Hz; the labeler sets it from its
#: ``max_gap_s`` and rate); longer gaps hold the last pose.
MAX_GAP_FRAMES = 24


@dataclass(frozen=True, slots=True, kw_only=True)
class Prediction:
    q: FloatArray  # (D,) warm start
    markers: FloatArray  # (M, 3) mm world


class Predictor:
    """Damped constant-velocity prediction for one subject (see the module docstring)."""

    def __init__(self, skel: Skeleton, *, alpha: float = 0.7, max_gap: int = MAX_GAP_FRAMES,
                 backend: str = "numba") -> None:
        if backend not in ("numba", "numpy"):
            raise ValueError(f"Predictor backend must be 'numba' or 'numpy', not {backend!r}")
        if max_gap < 1:
            raise ValueError(f"Predictor max_gap must be at least 1 frame, not {max_gap}")
        self.skel = skel
        self.alpha = float(alpha)
        self.max_gap = int(max_gap)
        self.backend = backend
        self._locked = np.ascontiguousarray(skel.dof_locked, dtype=np.bool_)
        self._lock_value = np.ascontiguousarray(skel.dof_lock_value, dtype=np.float64)
        self._no_dofs = np.zeros(skel.n_dof, dtype=np.bool_)
        self._no_markers = np.zeros(skel.n_markers, dtype=np.bool_)
        rot_idx: list[int] = []
        for s in range(skel.n_segments):
            if int(skel.joint_type[s]) in (JointType.BALL, JointType.FREE):
                rot_idx.append(int(skel.dof_start[s]))
        self._rot_start = np.asarray(rot_idx, dtype=np.int64)
        self._rot_idx = (self._rot_start[:, None] + np.arange(3)[None, :]).astype(np.int64)  # (J, 3)
        self.q: FloatArray | None = None
        self.q_prev: FloatArray | None = None
        self.markers: FloatArray | None = None
        self.markers_prev: FloatArray | None = None

    def reset(self, q: FloatArray, markers: FloatArray) -> None:
        """Start from a pose with zero velocity (after a boot)."""
        self.q = q.copy()
        self.q_prev = q.copy()
        self.markers = markers.copy()
        self.markers_prev = markers.copy()

    def update(
        self, q: FloatArray, markers: FloatArray, *, gap: int = 1, frozen_dofs: BoolArray | None = None,
        frozen_markers: BoolArray | None = None,
    ) -> None:
        """Record the fit of this frame. A gap > 1 rescales the stored velocity to one frame.

        frozen_dofs / frozen_markers: entries not measured this frame (segments without labeled
        markers): their velocity is set to zero, never extrapolated from what the prior did."""
        if self.q is None or self.markers is None or gap > self.max_gap:
            self.reset(q, markers)
            return
        if self.backend == "numba":
            qc = np.array(q, dtype=np.float64)  # copies: the state owns its arrays
            xc = np.array(markers, dtype=np.float64)
            q_prev = np.empty_like(qc)
            x_prev = np.empty_like(xc)
            nb_update(
                qc, xc, self.q, self.markers, int(gap),
                self._no_dofs if frozen_dofs is None else np.ascontiguousarray(frozen_dofs, dtype=np.bool_),
                self._no_markers if frozen_markers is None else np.ascontiguousarray(frozen_markers, dtype=np.bool_),
                q_prev, x_prev,
            )
            self.q, self.markers, self.q_prev, self.markers_prev = qc, xc, q_prev, x_prev
            return
        if gap <= 1:
            self.q_prev = self.q
            self.markers_prev = self.markers
        else:
            g = float(gap)
            self.q_prev = q - (q - self.q) / g
            self.markers_prev = markers - (markers - self.markers) / g
        self.q = q.copy()
        self.markers = markers.copy()
        if frozen_dofs is not None and frozen_dofs.any():
            self.q_prev = self.q_prev.copy()
            self.q_prev[frozen_dofs] = self.q[frozen_dofs]
        if frozen_markers is not None and frozen_markers.any():
            self.markers_prev = self.markers_prev.copy()
            self.markers_prev[frozen_markers] = self.markers[frozen_markers]

    def predict(self, gap: int = 1) -> Prediction:
        if self.q is None or self.q_prev is None or self.markers is None or self.markers_prev is None:
            raise RuntimeError("predict() before the first update")
        g = float(min(max(gap, 0), self.max_gap)) * self.alpha
        if self.backend == "numba":
            q_out = np.empty_like(self.q)
            x_out = np.empty_like(self.markers)
            nb_predict(self.q, self.q_prev, self.markers, self.markers_prev, self._rot_start, self._locked,
                       self._lock_value, g, MAX_ROT_STEP_RAD, q_out, x_out)
            return Prediction(q=q_out, markers=x_out)
        dq = self.q - self.q_prev
        if self._rot_idx.size:
            trip = np.abs(dq[self._rot_idx]).max(axis=1) > MAX_ROT_STEP_RAD
            if trip.any():
                dq[self._rot_idx[trip].reshape(-1)] = 0.0
        q = self.q + g * dq
        q[self.skel.dof_locked] = self.skel.dof_lock_value[self.skel.dof_locked]
        markers = self.markers + g * (self.markers - self.markers_prev)
        return Prediction(q=q, markers=markers)


def prediction_sigma(
    base_sigma: FloatArray, miss: IntArray, *, sigma_pred_mm: float, growth_mm: float, cap_mm: float,
    backend: str = "numba",
) -> FloatArray:
    """(M,) gate sigma: marker noise (base) ⊕ prediction uncertainty growing while unseen."""
    if backend == "numba" and base_sigma.ndim == 1 and base_sigma.shape == miss.shape:
        res: FloatArray = nb_prediction_sigma(
            np.ascontiguousarray(base_sigma, dtype=np.float64), np.ascontiguousarray(miss, dtype=np.int64),
            float(sigma_pred_mm), float(growth_mm), float(cap_mm),
        )
        return res
    pred = np.minimum(sigma_pred_mm + growth_mm * miss.astype(np.float64), cap_mm)
    out: FloatArray = np.sqrt(base_sigma * base_sigma + pred * pred)
    return out
