"""The bundled demo model: parses cleanly, compiles, stands upright on the floor at the zero state."""

from __future__ import annotations

import numpy as np

from vststream.kinematics import JointType, compile, forward
from vststream.template import Layout, load_demo


def test_demo_parses_without_warnings() -> None:
    m = load_demo()
    assert m.name == "Demo"
    assert m.layout is Layout.NEXUS2
    assert m.warnings == ()
    assert 15 <= len(m.segments) <= 20
    assert 36 <= len(m.markers) <= 44
    assert m.segments[0].joint.type is JointType.FREE
    assert {m.segment(f"{s}Tibia").joint.type for s in ("Left", "Right")} == {JointType.HINGE}
    assert {m.segment(f"{s}Radius").joint.type for s in ("Left", "Right")} == {JointType.HINGE}
    assert {mk.status for mk in m.markers} == {"required", "optional"}


def test_demo_stands_on_the_floor_at_zero_state() -> None:
    m = load_demo()
    skel = compile(m)
    values = m.parameter_values()
    q = np.zeros(skel.n_dof)
    q[5] = values["PelvisHeight"]
    np.testing.assert_allclose(skel.zero_state(), q)
    world = forward(skel, q).markers[0]
    z = {n: world[i, 2] for i, n in enumerate(skel.marker_names)}
    assert 0.0 < z["LTOE"] < 40.0 and 0.0 < z["RHEE"] < 40.0  # feet on the floor
    assert 1550.0 < z["LFHD"] < 1750.0  # an adult's head
    assert z["C7"] > z["T10"] > z["LASI"] > z["LKNE"] > z["LANK"]  # upright, in order


def test_demo_segments_are_determinable() -> None:
    """Every segment with DOF has >= 3 markers, or few enough DOF for its markers plus the joint."""
    skel = compile(load_demo())
    counts = np.bincount(skel.marker_segment, minlength=skel.n_segments)
    for s in range(skel.n_segments):
        dof = int(skel.dof_count[s])
        if dof == 6:
            assert counts[s] >= 3, skel.segment_names[s]
        elif dof == 3:
            assert counts[s] >= 2, skel.segment_names[s]
        elif dof in (1, 2):
            subtree = skel.subtree_mask()[s]
            assert counts[subtree].sum() >= 1, skel.segment_names[s]
    # the markers of each 6- or 3-DOF segment are not collinear
    local = skel.marker_local
    for s in range(skel.n_segments):
        pts = local[skel.marker_segment == s]
        if int(skel.dof_count[s]) >= 3 and len(pts) >= 3:
            sv = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
            assert sv[1] > 20.0, skel.segment_names[s]
