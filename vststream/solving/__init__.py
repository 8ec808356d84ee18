"""Kinematic fit: per-frame joint states from labeled markers (``Solver``, ``FitResult``)."""

from __future__ import annotations

from vststream.solving.fit import FitResult
from vststream.solving.solver import MAX_ABS_COORD_MM, Solver

__all__ = ["MAX_ABS_COORD_MM", "FitResult", "Solver"]
