"""The limb-chain search (``vststream.labeling.chains``) and the swap audit of symmetric marker pairs.

A whole arm unseen since the boot, posed far from where the fit holds it, is found from its
anchor outward; a labeling that another set of points explains as well is refused; a wrist pair
placed symmetric about its forearm is recognised as exchangeable.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from tests.conftest import shared_data
from vststream.kinematics import compile as compile_model
from vststream.kinematics import forward
from vststream.kinematics.tree import Skeleton
from vststream.labeling.chains import ChainConfig, group_parents, search_chain
from vststream.labeling.labeler import _swap_pairs
from vststream.labeling.reacquire import rigid_groups
from vststream.solving import Solver
from vststream.template import load, load_demo


@pytest.fixture(scope="module")
def demo() -> Skeleton:
    return compile_model(load_demo())


def _group_of(skel: Skeleton, groups: list[tuple[int, np.ndarray]], segment: str) -> int:
    s = skel.segment_names.index(segment)
    return next(g for g, (gs, _) in enumerate(groups) if gs == s)


def test_group_parents_follow_the_limbs(demo: Skeleton) -> None:
    groups = rigid_groups(demo)
    par = group_parents(demo, groups)
    g = {name: _group_of(demo, groups, name) for name in ("Thorax", "LeftClavicle", "LeftHumerus", "LeftRadius",
                                                           "LeftHand", "LeftFemur", "LeftTibia")}
    assert par[g["Thorax"]] == -1  # hangs on the Free pelvis
    assert par[g["LeftFemur"]] == -1
    assert par[g["LeftClavicle"]] == g["Thorax"]
    assert par[g["LeftHumerus"]] == g["LeftClavicle"]
    assert par[g["LeftRadius"]] == g["LeftHumerus"]
    assert par[g["LeftHand"]] == g["LeftRadius"]
    assert par[g["LeftTibia"]] == g["LeftFemur"]


def _arm_case(demo: Skeleton, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int], object, Solver]:
    """A cloud of the demo subject with its left arm raised and bent (forward kinematics, 0.5 mm
    noise, three ghosts, shuffled); the arm's labels removed and the fit holding the arm at the
    reference pose, far from its markers."""
    rng = np.random.default_rng(seed)
    groups = rigid_groups(demo)
    chain = [_group_of(demo, groups, n) for n in ("LeftHumerus", "LeftRadius", "LeftHand")]
    arm_segs = [groups[g][0] for g in chain]
    arm_dofs = np.concatenate([np.arange(int(demo.dof_start[s]), int(demo.dof_start[s] + demo.dof_count[s]))
                               for s in arm_segs])
    q_true = np.asarray(demo.zero_state(), dtype=np.float64).copy()
    q_true[arm_dofs] += rng.uniform(0.6, 1.2, arm_dofs.size) * rng.choice([-1.0, 1.0], arm_dofs.size)
    markers = forward(demo, q_true).markers[0] + rng.normal(0.0, 0.5, (demo.n_markers, 3))
    ghosts = markers.mean(axis=0) + rng.uniform(-600.0, 600.0, (3, 3))
    cloud = np.vstack([markers, ghosts])
    order = rng.permutation(cloud.shape[0])
    points = cloud[order]
    where = np.empty(cloud.shape[0], dtype=np.int64)
    where[order] = np.arange(cloud.shape[0])
    truth = where[: demo.n_markers].astype(np.int64)
    arm = np.concatenate([groups[g][1] for g in chain])
    lab = truth.copy()
    lab[arm] = -1
    solver = Solver(demo)
    obs = np.full((demo.n_markers, 3), np.nan)
    obs[lab >= 0] = points[lab[lab >= 0]]
    q = np.asarray(solver.fit(obs, q_true, iterations=30).q, dtype=np.float64)
    q[arm_dofs] = np.asarray(demo.zero_state(), dtype=np.float64)[arm_dofs]
    base = solver.fit(obs, q, iterations=0)
    return points, truth, lab, chain, base, solver


@pytest.mark.parametrize("seed", [3, 7])
def test_search_chain_finds_an_arm_far_from_its_prediction(demo: Skeleton, seed: int) -> None:
    points, truth, lab, chain, base, solver = _arm_case(demo, seed)
    groups = rigid_groups(demo)
    arm = np.concatenate([groups[g][1] for g in chain])
    far = np.linalg.norm(np.asarray(base.model_markers)[arm] - points[truth[arm]], axis=1)
    assert float(far.max()) > 60.0  # the held arm is nowhere near its markers (the case being tested)
    avail = np.ones(points.shape[0], dtype=bool)
    avail[lab[lab >= 0]] = False
    fit_fn = _fitter(demo, solver, points)
    found = search_chain(demo, groups, chain, lab, points, avail, fit_fn, base, ChainConfig(miss_mm=20.0))
    assert found is not None
    new_lab, fit, score = found
    np.testing.assert_array_equal(new_lab[arm], truth[arm])
    np.testing.assert_array_equal(np.delete(new_lab, arm), np.delete(lab, arm))  # nothing else touched
    assert float(np.nanmax(np.asarray(fit.residuals)[arm])) < 5.0
    assert np.isfinite(score)


def test_search_chain_refuses_two_equally_good_hands(demo: Skeleton) -> None:
    """A second point at the hand marker's place (a twin 1 mm away): which one is the hand is
    ambiguous, and the search takes neither labeling rather than guess."""
    points, truth, lab, chain, base, solver = _arm_case(demo, 3)
    groups = rigid_groups(demo)
    hand = groups[chain[-1]][1]
    twin = points[truth[hand[0]]] + np.array([0.0, 0.0, 1.0])
    pts = np.vstack([points, twin[None, :]])
    avail = np.ones(pts.shape[0], dtype=bool)
    avail[lab[lab >= 0]] = False
    fit_fn = _fitter(demo, solver, pts)
    assert search_chain(demo, groups, [chain[-1]], truth_without(truth, hand), pts, avail, fit_fn,
                        fit_fn(truth_without(truth, hand), np.asarray(base.q)), ChainConfig(miss_mm=20.0)) is None


def _fitter(skel: Skeleton, solver: Solver, points: np.ndarray) -> Callable[[np.ndarray, np.ndarray], object]:
    """The search's ``fit_fn``: fit the subject to ``points`` under a labeling (15 iterations)."""

    def fit_fn(lab: np.ndarray, q0: np.ndarray) -> object:
        obs = np.full((skel.n_markers, 3), np.nan)
        obs[lab >= 0] = points[lab[lab >= 0]]
        return solver.fit(obs, q0, iterations=15)

    return fit_fn


def truth_without(truth: np.ndarray, markers: np.ndarray) -> np.ndarray:
    out = truth.copy()
    out[markers] = -1
    return out


def test_swap_pairs_are_the_symmetric_wrist_markers() -> None:
    skel = compile_model(load(shared_data("vst/cadop-pyCGM/RoboSM.vsk")))
    groups = rigid_groups(skel)
    ref = forward(skel, skel.zero_state()).markers[0]
    pairs = {(skel.marker_names[a], skel.marker_names[b]) for a, b, _ in _swap_pairs(skel, groups, ref, 12.0)}
    assert pairs == {("LWRA", "LWRB"), ("RWRA", "RWRB")}  # heel/toe, thigh/knee: not exchangeable


def test_swing_breaks_a_tie_between_equivalent_angles_by_the_prior() -> None:
    """A marker on a Hardy-Spicer segment's long axis points the same way at (a, b) and at
    (a + π, π − b): the warm start is the one nearer the joint's mean, not the one the last bits
    of the error sums happen to favour (the grid lists (−120°, −150°) before (60°, −30°))."""
    from vststream.kinematics import JointType, SkeletonBuilder, forward
    from vststream.labeling.chains import _swing

    b = SkeletonBuilder("Arm")
    b.add_segment("Root", None, JointType.FREE)
    b.add_segment("Arm", "Root", JointType.HARDYSPICER, pre_position=[0, 0, 0], axis_pair=[0, 1, 0, 1, 0, 0])
    b.add_marker("R1", "Root", (0, 50, 0))
    b.add_marker("R2", "Root", (50, 0, 0))
    b.add_marker("TIP", "Arm", (0, 0, -200))  # on the axis (x) of neither DOF: the long axis z
    skel = b.build()
    s = skel.segment_names.index("Arm")
    k = int(skel.dof_start[s])
    q = skel.zero_state()
    fk = forward(skel, q)
    target = q.copy()
    target[k:k + 2] = [np.pi / 3, -np.pi / 6]
    pts = forward(skel, target).markers[0][[2]]
    centre = fk.seg2world_t[0][0] + fk.seg2world_R[0][0] @ skel.pre_t[s]
    out = _swing(skel, s, q, fk.seg2world_R[0], centre, fk.markers[0][[2]], pts)
    np.testing.assert_allclose(out[k:k + 2], [np.pi / 3, -np.pi / 6], atol=1e-12)
    # both are exact: the partner turns the marker onto the same point
    partner = q.copy()
    partner[k:k + 2] = [np.pi / 3 - np.pi, -5 * np.pi / 6]  # (a + π, π − b), wrapped
    np.testing.assert_allclose(forward(skel, partner).markers[0][2], pts[0], atol=1e-9)
