"""The search for a foot under a hidden shank (``vststream.labeling.limbs``): its geometry, which
models have such feet, and that it takes a candidate only when it is clearly the best."""

from __future__ import annotations

import numpy as np
import pytest

from vststream.kinematics.forward import Poses
from vststream.kinematics.tree import Skeleton
from vststream.labeling.limbs import HangingFoot, ankle_centres, find_foot, hanging_feet


def _foot(shank_len: float = 400.0, heel: float = 60.0, toe: float = 150.0, pair: float = 180.0,
          angles: tuple[float, float] = (150.0, 100.0)) -> HangingFoot:
    return HangingFoot(foot=2, markers=np.array([0, 1], dtype=np.int64), shank=1, anchor=0,
                       between=np.array([2], dtype=np.int64), shank_len=shank_len,
                       ankle_to=np.array([heel, toe]), pair_mm=pair, ankle_deg=np.array(angles))


def _deg(u: np.ndarray, v: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(u @ v / np.linalg.norm(u) / np.linalg.norm(v), -1.0, 1.0))))


def _place(rng: np.random.Generator, hf: HangingFoot) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A knee, an ankle at the shank's length below it and the two foot markers at their distances
    from the ankle and from each other."""
    knee = rng.uniform(-500, 500, 3) + np.array([0.0, 0.0, 500.0])
    d = rng.normal(size=3)
    d[2] = -abs(d[2]) - 1.0
    ankle = knee + hf.shank_len * d / np.linalg.norm(d)
    while True:
        heel = ankle + hf.ankle_to[0] * _unit(rng)
        # toe: on the sphere about the ankle, at the pair distance from the heel
        for _ in range(200):
            toe = ankle + hf.ankle_to[1] * _unit(rng)
            if abs(np.linalg.norm(toe - heel) - hf.pair_mm) < 2.0:
                return knee, ankle, heel, toe


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return np.asarray(v / np.linalg.norm(v))


def test_ankle_centres_meet_all_three_distances_and_include_the_true_one() -> None:
    rng = np.random.default_rng(0)
    hf = _foot()
    for _ in range(20):
        knee, ankle, heel, toe = _place(rng, hf)
        dh, dt = float(np.linalg.norm(heel - ankle)), float(np.linalg.norm(toe - ankle))
        cands = ankle_centres(knee, hf.shank_len, heel, toe, dh, dt, tol_mm=5.0)
        assert 1 <= len(cands) <= 2
        for a in cands:
            assert np.linalg.norm(a - heel) == pytest.approx(dh, abs=1e-6)
            assert np.linalg.norm(a - toe) == pytest.approx(dt, abs=1e-6)
            assert np.linalg.norm(a - knee) == pytest.approx(hf.shank_len, abs=5.0)
        assert min(float(np.linalg.norm(a - ankle)) for a in cands) < 1e-6


def test_a_pair_out_of_the_shanks_reach_admits_no_ankle() -> None:
    hf = _foot()
    knee = np.zeros(3)
    heel = np.array([0.0, 0.0, -900.0])
    toe = heel + np.array([180.0, 0.0, 0.0])
    assert ankle_centres(knee, hf.shank_len, heel, toe, 60.0, 150.0, tol_mm=15.0) == []


def test_find_foot_takes_the_one_pair_that_fits_and_none_of_two() -> None:
    rng = np.random.default_rng(1)
    hf = _foot()
    knee, ankle, heel, toe = _place(rng, hf)
    hf = _foot(heel=float(np.linalg.norm(heel - ankle)), toe=float(np.linalg.norm(toe - ankle)),
               pair=float(np.linalg.norm(heel - toe)),
               angles=(_deg(knee - ankle, heel - ankle), _deg(knee - ankle, toe - ankle)))
    ghosts = knee + rng.uniform(-1500, 1500, (6, 3))
    points = np.vstack([ghosts[:3], heel, ghosts[3:], toe])
    avail = np.ones(len(points), dtype=bool)
    got = find_foot(hf, knee, ankle, points, avail, pair_tol_mm=15.0, reach_tol_mm=15.0)
    assert got is not None
    assert got[0].tolist() == [3, 7]
    assert np.linalg.norm(got[1] - ankle) < 1e-6
    avail[7] = False  # the toe claimed by somebody else: nothing left to take
    assert find_foot(hf, knee, ankle, points, avail, pair_tol_mm=15.0, reach_tol_mm=15.0) is None
    # the same foot twice (another foot's points a few mm off): two candidates, taken neither
    shift = np.array([0.0, 3.0, 0.0])
    twice = np.vstack([points, heel + shift, toe + shift])
    got2 = find_foot(hf, knee, ankle, twice, np.ones(len(twice), dtype=bool), pair_tol_mm=15.0, reach_tol_mm=15.0)
    assert got2 is None


def _bent(skel: Skeleton, seg: int, angle: float) -> tuple[np.ndarray, np.ndarray, Poses, Poses]:
    """The reference state, the same with ``seg``'s Hinge turned by ``angle`` (rad), and their poses."""
    from vststream.kinematics import forward

    q0 = skel.zero_state()
    q1 = q0.copy()
    q1[int(skel.dof_start[seg])] += angle
    return q0, q1, forward(skel, q0), forward(skel, q1)


def test_the_same_two_points_heel_for_toe_within_the_margin_are_taken_with_their_order_in_doubt() -> None:
    """Heel and toe at the same distance from the ankle and at nearly the same angle from the
    shank: the exchanged order meets every distance at the same ankle and its angles are within
    the margin. The points are right, so they are taken, the order flagged for the swap audit; a
    second pair of points as close is still refused."""
    rng = np.random.default_rng(5)
    hf0 = _foot(heel=100.0, toe=100.0, pair=120.0)
    while True:
        knee, ankle, heel, toe = _place(rng, hf0)
        a_heel, a_toe = _deg(knee - ankle, heel - ankle), _deg(knee - ankle, toe - ankle)
        if 2.0 < abs(a_heel - a_toe) < 8.0:
            break
    hf = _foot(heel=100.0, toe=100.0, pair=float(np.linalg.norm(heel - toe)), angles=(a_heel, a_toe))
    points = np.vstack([heel, toe, knee + rng.uniform(-1500, 1500, (4, 3))])
    got = find_foot(hf, knee, ankle, points, np.ones(len(points), dtype=bool), pair_tol_mm=15.0, reach_tol_mm=15.0)
    assert got is not None
    assert got[0].tolist() == [0, 1] and got[2]  # the right order (its angles fit best), in doubt
    shift = np.array([0.0, 3.0, 0.0])
    twice = np.vstack([points, heel + shift, toe + shift])
    assert find_foot(hf, knee, ankle, twice, np.ones(len(twice), dtype=bool), pair_tol_mm=15.0,
                     reach_tol_mm=15.0) is None


def test_pig_models_and_the_demo_have_two_hanging_feet() -> None:
    """PiG's feet hang under a Ball knee, the demo's under a Hinge (its ankle then keeps its offset
    along the knee's axis: ``axial_mm``)."""
    from tests.conftest import shared_data
    from vststream.kinematics import compile as compile_model
    from vststream.sim.models import load_model
    from vststream.template import load_demo

    demo = compile_model(load_demo())
    feet = hanging_feet(demo)
    assert sorted(tuple(demo.marker_names[m] for m in hf.markers) for hf in feet) == [("LHEE", "LTOE"), ("RHEE", "RTOE")]
    for hf in feet:
        assert sorted(demo.marker_names[m][1:] for m in hf.between) == ["ANK", "TIB"]
        assert hf.axial_mm is not None
    skel = load_model(str(shared_data("vst/cadop-pyCGM/RoboSM.vsk")))[0][1]
    feet = hanging_feet(skel)
    names = skel.marker_names
    assert sorted(tuple(names[m] for m in hf.markers) for hf in feet) == [("LHEE", "LTOE"), ("RHEE", "RTOE")]
    for hf in feet:
        assert sorted(names[m][1:] for m in hf.between) == ["ANK", "TIB"]
        assert skel.segment_names[hf.anchor].endswith("Femur")
        assert 300.0 < hf.shank_len < 500.0
        assert hf.axial_mm is None


def test_a_foot_under_a_hinge_knee_is_found_on_the_hinge_and_its_shank_swung_there() -> None:
    """The demo's left leg, its knee bent 0.7 rad from the reference state: the foot's two points
    are found, and the shank swung from the reference to the found ankle lands it there. The same
    points turned 20 degrees about the knee across the hinge (every distance from the knee kept)
    admit no ankle on the hinge's circle: refused with the axis, taken without it."""
    from vststream.geometry.rotations import helical_to_matrix
    from vststream.kinematics import compile as compile_model
    from vststream.kinematics import forward
    from vststream.labeling.limbs import hinge_axis, joint_centre, swing_shank
    from vststream.template import load_demo

    skel = compile_model(load_demo())
    hf = next(h for h in hanging_feet(skel) if skel.marker_names[int(h.markers[0])] == "LHEE")
    q0, q1, ref, bent = _bent(skel, hf.shank, 0.7)
    R0, t0 = ref.seg2world_R[0], ref.seg2world_t[0]
    knee = joint_centre(skel, hf.shank, R0, t0)
    ankle_now = joint_centre(skel, hf.foot, R0, t0)
    ankle_bent = joint_centre(skel, hf.foot, bent.seg2world_R[0], bent.seg2world_t[0])
    assert np.linalg.norm(ankle_bent - ankle_now) > 200.0
    axis = hinge_axis(skel, hf.shank, R0[hf.anchor])
    rng = np.random.default_rng(3)
    points = np.vstack([bent.markers[0][hf.markers], knee + rng.uniform(-1500, 1500, (5, 3))])
    avail = np.ones(len(points), dtype=bool)
    got = find_foot(hf, knee, ankle_now, points, avail, pair_tol_mm=15.0, reach_tol_mm=15.0, axis=axis)
    assert got is not None and got[0].tolist() == [0, 1]
    assert np.linalg.norm(got[1] - ankle_bent) < 1e-6
    q = swing_shank(skel, q0, hf, ankle_now, got[1], knee, R0[hf.anchor])
    assert q == pytest.approx(q1, abs=1e-9)
    swung = forward(skel, q)
    assert np.linalg.norm(joint_centre(skel, hf.foot, swung.seg2world_R[0], swung.seg2world_t[0]) - ankle_bent) < 1e-6
    # turned across the hinge: the ankle leaves the hinge's plane by ~140 mm
    across = np.cross(axis, ankle_bent - knee)
    turn = helical_to_matrix(across / np.linalg.norm(across) * np.radians(20.0))
    off = points.copy()
    off[:2] = knee + (off[:2] - knee) @ turn.T
    assert find_foot(hf, knee, ankle_now, off, avail, pair_tol_mm=15.0, reach_tol_mm=15.0, axis=axis) is None
    got = find_foot(hf, knee, ankle_now, off, avail, pair_tol_mm=15.0, reach_tol_mm=15.0)
    assert got is not None and got[0].tolist() == [0, 1]
    # the same foot twice, a few mm apart along the axis (both on the hinge's circle, within the
    # tolerance): two candidates, taken neither
    twice = np.vstack([points, points[:2] + 3.0 * axis])
    assert find_foot(hf, knee, ankle_now, twice, np.ones(len(twice), dtype=bool), pair_tol_mm=15.0,
                     reach_tol_mm=15.0, axis=axis) is None


def test_a_cloud_of_thousands_about_the_knee_is_not_searched() -> None:
    """A frame of 4 000 points (bad input) is not turned into a 4 000 x 4 000 distance matrix: past
    ``CLUSTER_MAX_POINTS`` points within the foot's reach the search gives up."""
    from vststream.labeling.reacquire import CLUSTER_MAX_POINTS

    rng = np.random.default_rng(2)
    hf = _foot()
    knee = np.zeros(3)
    points = rng.uniform(-300.0, 300.0, (4000, 3))
    assert (np.linalg.norm(points, axis=1) <= hf.shank_len + 150.0 + 15.0).sum() > CLUSTER_MAX_POINTS
    assert find_foot(hf, knee, knee, points, np.ones(4000, dtype=bool), pair_tol_mm=15.0, reach_tol_mm=15.0) is None


def test_a_pair_another_foot_could_hang_from_its_own_knee_is_refused() -> None:
    """The labeler refuses a found pair when another foot not wholly labeled, of this subject or of
    another (``Labeler._another_foot_fits``), could be hanging from its own knee with those points:
    two feet close together in a stride, or two subjects side by side. RoboSM walking: the right
    foot's true points are tested for the left foot."""
    from tests.conftest import shared_data
    from vststream.labeling.processor import FrameProcessor
    from vststream.labeling.score import wanted_points
    from vststream.sim import Simulator, preset
    from vststream.sim.models import load_model

    name, skel = load_model(str(shared_data("vst/cadop-pyCGM/RoboSM.vsk")))[0]
    sim = Simulator(skel, preset("target", frames=400, seed=1).replace(occlusion=0.0, ghosts=0, ghosts_near=0))
    proc = FrameProcessor([(name, skel)], rate_hz=240.0)
    for i in range(400):
        f = sim.frame(i)
        proc.process(f.to_marker_frame())
    labeler = proc._labeler
    track = labeler.tracks[0]
    left, right = sorted(track.hanging_feet, key=lambda hf: skel.marker_names[int(hf.markers[0])])
    truth = wanted_points(f.point_subject, f.point_marker, 0, skel.n_markers)
    lab = proc.last_labels[0].copy()
    assert (lab[right.markers] == truth[right.markers]).all()
    pair = np.asarray(f.to_marker_frame().points, dtype=np.float64)[truth[right.markers]]
    assert not labeler._another_foot_fits(left, pair, [(track, track.fit, lab)])  # the right foot is labeled
    lab[right.markers] = -1
    assert labeler._another_foot_fits(left, pair, [(track, track.fit, lab)])
    assert not labeler._another_foot_fits(right, pair, [(track, track.fit, lab)])  # the left foot is labeled


def test_a_hinged_segment_is_found_by_one_marker_on_its_circle_and_only_when_alone() -> None:
    """The demo's left tibia, its knee bent 0.6 rad from where the fit holds it: LTIB's point is
    found on its circle about the knee's axis, at the angle the knee turned. A second point on a
    circle (LANK's, in view too) makes it ambiguous; a point off the circle by more than the
    tolerance is not taken, nor one turned further than the bound."""
    from vststream.kinematics import compile as compile_model
    from vststream.labeling.limbs import find_on_ring, hinge_axis, hinge_rings, joint_centre
    from vststream.template import load_demo

    skel = compile_model(load_demo())
    ring = next(r for r in hinge_rings(skel, 45.0) if skel.segment_names[r.seg] == "LeftTibia")
    names = [skel.marker_names[m] for m in ring.markers]
    assert names == ["LTIB", "LANK"]
    _, _, held, bent = _bent(skel, ring.seg, 0.6)
    R0, t0 = held.seg2world_R[0], held.seg2world_t[0]
    centre = joint_centre(skel, ring.seg, R0, t0)
    axis = hinge_axis(skel, ring.seg, R0[ring.parent])
    pred = held.markers[0][ring.markers]
    true = bent.markers[0][ring.markers]
    rng = np.random.default_rng(4)
    ghosts = centre + rng.uniform(-1500, 1500, (6, 3))
    points = np.vstack([ghosts[:3], true[0], ghosts[3:]])
    avail = np.ones(len(points), dtype=bool)
    got = find_on_ring(ring, centre, axis, pred, points, avail, tol_mm=10.0, max_turn_rad=np.radians(90.0))
    assert got is not None
    k, pt, ang = got
    assert (k, pt) == (0, 3) and ang == pytest.approx(0.6, abs=1e-9)
    both = np.vstack([points, true[1]])
    assert find_on_ring(ring, centre, axis, pred, both, np.ones(len(both), dtype=bool), tol_mm=10.0,
                        max_turn_rad=np.radians(90.0)) is None
    off = points.copy()
    off[3] += 15.0 * axis  # 15 mm along the axis: off the circle
    assert find_on_ring(ring, centre, axis, pred, off, avail, tol_mm=10.0, max_turn_rad=np.radians(90.0)) is None
    assert find_on_ring(ring, centre, axis, pred, points, avail, tol_mm=10.0, max_turn_rad=np.radians(30.0)) is None
