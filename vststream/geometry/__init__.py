"""Rotations and rigid transforms as array kernels (pure numpy, batch-friendly)."""

from __future__ import annotations

from vststream.geometry.rotations import (
    helical_to_matrix,
    helical_to_quat,
    matrix_to_helical,
    matrix_to_quat,
    quat_to_helical,
    quat_to_matrix,
)

__all__ = [
    "helical_to_matrix",
    "helical_to_quat",
    "matrix_to_helical",
    "matrix_to_quat",
    "quat_to_helical",
    "quat_to_matrix",
]
