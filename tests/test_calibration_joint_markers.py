"""``CalibrationOptions.joint_markers_last``: a marker on a child joint's centre keeps that relation.

RoboSM puts CLAV at the Thorax origin, the pivot of both clavicles. One static frame cannot tell
CLAV's lateral coordinate from the clavicle lengths and angles and the other thorax markers' (a
family of thorax layouts fits ANTO_M's static trial equally well); the old file-order choice
moved the pivot 14 mm sideways of CLAV (clavicles 184 / 157 mm), the joint-marker rule keeps it on
CLAV (172 / 169 mm) at the same static residual. On the walking trial that choice decides whether
the labeler tracks the left arm (docs/calibration.md has the figures).
"""

from __future__ import annotations

import numpy as np

from tests.conftest import shared_data
from vststream.calibration import CalibrationOptions, CalibrationResult, calibrate_from_frames
from vststream.sources.c3d import read_c3d
from vststream.template import load


def _calibrate(options: CalibrationOptions) -> CalibrationResult:
    model = load(shared_data("vst/cadop-pyCGM/RoboSM.vsk"))
    trial = read_c3d(shared_data("c3d/BTKData/PiG_Calibration-FlatFoot-One.c3d"))
    keep = [int(i) for i in trial.marker_indices if not trial.is_unlabeled[i]]
    frames = [trial.points[f][keep] for f in range(trial.n_frames)]
    return calibrate_from_frames(model, frames, marker_names=[trial.labels[i] for i in keep], subject="ANTO_M",
                                 options=options, write_vsk=False)


def test_marker_on_the_clavicle_pivot_is_held_at_no_cost_on_the_static_trial() -> None:
    on = _calibrate(CalibrationOptions())
    off = _calibrate(CalibrationOptions(joint_markers_last=False))
    clav_on = next(m for m in on.report.markers if m.name == "CLAV")
    clav_off = next(m for m in off.report.markers if m.name == "CLAV")
    # the pivot stays on CLAV laterally and fore-aft; its height is what the locked clavicles need
    assert clav_on.coordinates[0] != "fitted" and clav_on.coordinates[1] != "fitted"
    assert clav_on.local[0] == 0.0 and clav_on.local[1] == 0.0
    assert clav_on.coordinates[2] == "fitted" and clav_on.local[2] < -20.0
    assert clav_off.coordinates[1] == "fitted" and abs(clav_off.local[1]) > 5.0
    # a gauge choice: the static trial fits both the same
    assert abs(on.report.after.rms_mm - off.report.after.rms_mm) < 0.1
    assert on.report.after.rms_mm < 2.5
    v_on, v_off = on.values, off.values
    asym_on = abs(v_on["LeftClavicleLength"] - v_on["RightClavicleLength"])
    asym_off = abs(v_off["LeftClavicleLength"] - v_off["RightClavicleLength"])
    assert asym_on < 10.0 < asym_off
    assert np.isfinite(on.marker_local).all()
