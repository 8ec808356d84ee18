"""The simulator: seeded motion of any model, marker clouds with faults, and ground truth.

::

    from vststream.sim import Simulator, preset
    sim = Simulator(skeleton, preset("target", seed=3))
    f = sim.frame(0)            # SimFrame: points (N, 3), truth per point and per subject
    mf = f.to_marker_frame()    # what a source would deliver

Modules: ``motion`` (body analysis, gait/kick/ROM patterns, paths), ``markers`` (soft tissue,
occlusion bursts, ghosts), ``scenarios`` (``SimConfig``, ``SCENARIOS``, ``PRESETS``),
``simulator`` (``Simulator``, ``SimFrame``, ``truth_record``), ``models`` (``load_model``: a
.vst/.vsk path or the demo -> (name, Skeleton) pairs).
"""

from __future__ import annotations

from vststream.sim.models import load_model
from vststream.sim.scenarios import PRESETS, SCENARIOS, SimConfig, preset
from vststream.sim.simulator import BLOCK_FRAMES, SimFrame, Simulator, SubjectTruth, truth_json, truth_record

__all__ = [
    "BLOCK_FRAMES",
    "PRESETS",
    "SCENARIOS",
    "SimConfig",
    "SimFrame",
    "Simulator",
    "SubjectTruth",
    "load_model",
    "preset",
    "truth_json",
    "truth_record",
]
