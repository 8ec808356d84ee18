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

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

#: A rotation step larger than this between two frames is not extrapolated (rad).
MAX_ROT_STEP_RAD = 0.5
#: Largest frame gap extrapolated over; longer gaps hold the last pose.
MAX_GAP_FRAMES = 8


@dataclass(frozen=True, slots=True, kw_only=True)
class Prediction:
    q: FloatArray  # (D,) warm start
    markers: FloatArray  # (M, 3) mm world


class Predictor:
    """Damped constant-velocity prediction for one subject (see the module docstring)."""

    def __init__(self, skel: Skeleton, *, alpha: float = 0.7) -> None:
        self.skel = skel
        self.alpha = float(alpha)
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
        if self.q is None or self.markers is None or gap > MAX_GAP_FRAMES:
            self.reset(q, markers)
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
        g = float(min(max(gap, 0), MAX_GAP_FRAMES)) * self.alpha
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
    base_sigma: FloatArray, miss: IntArray, *, sigma_pred_mm: float, growth_mm: float, cap_mm: float
) -> FloatArray:
    """(M,) gate sigma: marker noise (base) ⊕ prediction uncertainty growing while unseen."""
    pred = np.minimum(sigma_pred_mm + growth_mm * miss.astype(np.float64), cap_mm)
    out: FloatArray = np.sqrt(base_sigma * base_sigma + pred * pred)
    return out
