"""Subject calibration: a template model and a static trial become a calibrated subject.

``calibrate_from_frames(model, frames) -> CalibrationResult`` (``.skeleton``, ``.vsk_bytes``,
``.report``) fits pose and subject geometry together and holds what a static pose cannot
determine (see ``calibrate.py``); ``write_vsk`` writes the Nexus 2 subject file (``vsk_writer.py``).
docs/calibration.md describes both.
"""

from __future__ import annotations

from vststream.calibration.calibrate import (
    MAX_CALIBRATION_FRAMES,
    CalibrationOptions,
    CalibrationReport,
    CalibrationResult,
    MarkerEstimate,
    ParameterEstimate,
    Residual,
    calibrate_from_frames,
)
from vststream.calibration.vsk_writer import write_vsk

__all__ = [
    "MAX_CALIBRATION_FRAMES",
    "CalibrationOptions",
    "CalibrationReport",
    "CalibrationResult",
    "MarkerEstimate",
    "ParameterEstimate",
    "Residual",
    "calibrate_from_frames",
    "write_vsk",
]
