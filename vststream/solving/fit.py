"""``FitResult``: one subject's kinematic fit of one frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, slots=True, kw_only=True)
class FitResult:
    """The fitted pose of one subject (S segments, D joint-state entries, M markers).

    q: (D,) joint state after the fit (radians, mm; layouts in ``vststream.kinematics.tree``).
    seg2world_R: (S, 3, 3); seg2world_t: (S, 3) mm world.
    seg2parent_R: (S, 3, 3); seg2parent_t: (S, 3) mm in the parent frame (roots: the world).
    model_markers: (M, 3) mm world, the model's markers at ``q``.
    residuals: (M,) mm, |observed − model|, NaN where the marker was not used (not seen, weight 0,
        or coordinates beyond ``MAX_ABS_COORD_MM``).
    occluded: (S,) bool: the seen markers do not determine the segment (its pose comes from the
        chain, the prior and the warm start; it is never zero).
    quality: in [0, 1]: fraction of free DOFs the markers determine / (1 + (rms / scale)²); 0 when
        no marker was used.
    rms_mm: RMS residual over the used markers (NaN if none).
    iterations: linear solves done; converged: the last step was below the tolerance.
    used: (M,) bool, markers that entered the fit. dof_determined: (D,) bool (locked: True).
    n_used: number of used markers. cost: final objective (weighted squares + prior).
    """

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
    used: BoolArray
    dof_determined: BoolArray
    n_used: int
    cost: float
