"""Compiled (numba) kernels of the labeler's per-frame hot path, each with the same contract as
the numpy code it replaces (the numpy code stays as the reference; the tests compare them).

- ``nb_predict``: ``Predictor.predict`` (damped constant velocity, rotation-wrap guard, locks).
- ``nb_update``: ``Predictor.update`` (gap rescaling, frozen entries).
- ``nb_prediction_sigma``: ``predict.prediction_sigma``.

All take and return float64 / int64 / bool arrays; outputs are written into arrays the caller
owns, so nothing is allocated per frame except what the caller keeps.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

_F = TypeVar("_F", bound=Callable[..., Any])


def njit(f: _F) -> _F:
    """``numba.njit(cache=True)`` keeping the function's type for mypy."""
    return cast(_F, numba.njit(cache=True, nogil=True)(f))


@njit
def nb_predict(
    q: FloatArray, q_prev: FloatArray, markers: FloatArray, markers_prev: FloatArray, rot_start: IntArray,
    locked: BoolArray, lock_value: FloatArray, g: float, max_rot_step: float, q_out: FloatArray,
    markers_out: FloatArray,
) -> None:  # pragma: no cover - compiled
    """q_out = q + g·dq (dq zeroed on rotation triples stepping more than max_rot_step; locked
    entries at their values), markers_out = markers + g·(markers − markers_prev)."""
    d = q.shape[0]
    for i in range(d):
        q_out[i] = q[i] - q_prev[i]  # dq for now
    for j in range(rot_start.shape[0]):
        s = rot_start[j]
        big = 0.0
        for k in range(3):
            v = abs(q_out[s + k])
            if v > big:
                big = v
        if big > max_rot_step:
            for k in range(3):
                q_out[s + k] = 0.0
    for i in range(d):
        q_out[i] = q[i] + g * q_out[i]
        if locked[i]:
            q_out[i] = lock_value[i]
    for m in range(markers.shape[0]):
        for k in range(3):
            markers_out[m, k] = markers[m, k] + g * (markers[m, k] - markers_prev[m, k])


@njit
def nb_update(
    q: FloatArray, markers: FloatArray, q_last: FloatArray, markers_last: FloatArray, gap: int,
    frozen_dofs: BoolArray, frozen_markers: BoolArray, q_prev_out: FloatArray, markers_prev_out: FloatArray,
) -> None:  # pragma: no cover - compiled
    """The previous state one frame before ``q`` / ``markers``: the last state (gap 1) or the last
    step rescaled to one frame (gap > 1); frozen entries get zero velocity (= the new state)."""
    g = float(gap)
    for i in range(q.shape[0]):
        if frozen_dofs[i]:
            q_prev_out[i] = q[i]
        elif gap <= 1:
            q_prev_out[i] = q_last[i]
        else:
            q_prev_out[i] = q[i] - (q[i] - q_last[i]) / g
    for m in range(markers.shape[0]):
        for k in range(3):
            if frozen_markers[m]:
                markers_prev_out[m, k] = markers[m, k]
            elif gap <= 1:
                markers_prev_out[m, k] = markers_last[m, k]
            else:
                markers_prev_out[m, k] = markers[m, k] - (markers[m, k] - markers_last[m, k]) / g


@njit
def nb_prediction_sigma(
    base_sigma: FloatArray, miss: IntArray, sigma_pred_mm: float, growth_mm: float, cap_mm: float
) -> FloatArray:  # pragma: no cover - compiled
    """(M,) sqrt(base² + min(sigma_pred + growth·miss, cap)²)."""
    out = np.empty(base_sigma.shape[0])
    for i in range(base_sigma.shape[0]):
        p = min(sigma_pred_mm + growth_mm * float(miss[i]), cap_mm)
        out[i] = np.sqrt(base_sigma[i] * base_sigma[i] + p * p)
    return out
