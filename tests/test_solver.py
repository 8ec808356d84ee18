"""The kinematic fit: recovery, noise floor, locks, prior, occlusion flags, bad input, backends."""

from __future__ import annotations

import numpy as np
import pytest

from tests.skeletons import chain, full_body
from vststream.geometry.rotations import helical_to_matrix, matrix_to_helical
from vststream.kinematics import JointType, Skeleton, SkeletonBuilder, compile, forward
from vststream.solving import FitResult, Solver
from vststream.template import load_demo

BODY = full_body()


@pytest.fixture(scope="module")
def solver() -> Solver:
    return Solver(BODY, max_iterations=30)


def _random_pose(skel: Skeleton, rng: np.random.Generator, sd: float = 0.3) -> np.ndarray:
    q = skel.zero_state() + rng.normal(0.0, sd, skel.n_dof)
    q[3:6] = [rng.uniform(-2000, 2000), rng.uniform(-2000, 2000), 950.0 + rng.normal(0, 20)]
    q[0:3] = [rng.normal(0, 0.1), rng.normal(0, 0.1), rng.uniform(-np.pi, np.pi)]
    return q


def _orientation_error_deg(res: FitResult, truth_r: np.ndarray) -> np.ndarray:
    d = np.einsum("sji,sjk->sik", res.seg2world_R, truth_r)
    return np.degrees(np.linalg.norm(matrix_to_helical(d), axis=1))


def _noise_floor_mm(n_free: int, n_seen: int, sigma: float) -> float:
    """Expected RMS (3-D) error of least-squares model markers vs truth: √3 σ √(D / 3M)."""
    return float(np.sqrt(3.0) * sigma * np.sqrt(n_free / (3.0 * n_seen)))


def _walk(skel: Skeleton, n: int, rate_hz: float, rng: np.random.Generator) -> np.ndarray:
    """Smooth joint trajectories: forward walk at 1.2 m/s, sinusoids on every angle. (n, D)."""
    t = np.arange(n) / rate_hz
    base = skel.zero_state()
    q = np.repeat(base[None, :], n, axis=0)
    amp = rng.uniform(0.1, 0.4, skel.n_dof)
    freq = rng.uniform(0.3, 1.5, skel.n_dof)
    phase = rng.uniform(0, 2 * np.pi, skel.n_dof)
    q += amp * np.sin(2 * np.pi * freq * t[:, None] + phase)
    q[:, 0:2] = 0.05 * np.sin(2 * np.pi * 0.9 * t[:, None] + phase[0:2])
    q[:, 2] = 0.3 * np.sin(2 * np.pi * 0.1 * t)
    q[:, 3] = 1200.0 * t
    q[:, 4] = 30.0 * np.sin(2 * np.pi * 0.9 * t)
    q[:, 5] = 950.0 + 20.0 * np.sin(2 * np.pi * 1.8 * t)
    return q


# ---------------------------------------------------------------------------------------------
# recovery


def test_noiseless_poses_are_recovered_exactly_without_prior() -> None:
    s = Solver(BODY, max_iterations=50, prior_scale=0.0, tolerance=1e-10)
    rng = np.random.default_rng(1)
    for _ in range(10):
        q = _random_pose(BODY, rng)
        truth = forward(BODY, q)
        res = s.fit(truth.markers[0], q + rng.normal(0, 0.2, BODY.n_dof))
        assert res.converged
        assert res.rms_mm < 1e-6
        np.testing.assert_allclose(res.model_markers, truth.markers[0], atol=1e-6)
        # a hand has one marker for its two DOFs: its rotation has a mirror solution
        several = np.bincount(BODY.marker_segment, minlength=BODY.n_segments) >= 2
        np.testing.assert_allclose(res.seg2world_R[several], truth.seg2world_R[0][several], atol=1e-8)
        assert not res.occluded.any()
        assert res.quality > 0.999


def test_noiseless_with_default_prior_has_tiny_residual(solver: Solver) -> None:
    rng = np.random.default_rng(2)
    for _ in range(10):
        q = _random_pose(BODY, rng)
        truth = forward(BODY, q)
        res = solver.fit(truth.markers[0], q + rng.normal(0, 0.2, BODY.n_dof))
        assert res.rms_mm < 0.1  # the wide MEAN/COVARIANCE prior biases by a few µm, no more
        # ... and weakly determined rotations (a foot about its long axis) by a fraction of a degree
        assert np.max(_orientation_error_deg(res, truth.seg2world_R[0])) < 0.5


def test_one_mm_noise_reaches_the_noise_floor(solver: Solver) -> None:
    rng = np.random.default_rng(3)
    sq, ori = [], []
    for _ in range(40):
        q = _random_pose(BODY, rng)
        truth = forward(BODY, q)
        obs = truth.markers[0] + rng.normal(0, 1.0, (BODY.n_markers, 3))
        res = solver.fit(obs, q + rng.normal(0, 0.1, BODY.n_dof))
        sq.append(np.mean(np.sum((res.model_markers - truth.markers[0]) ** 2, axis=1)))
        ori.append(_orientation_error_deg(res, truth.seg2world_R[0]))
    rms = float(np.sqrt(np.mean(sq)))
    floor = _noise_floor_mm(BODY.n_dof, BODY.n_markers, 1.0)
    assert rms <= 1.3 * floor, (rms, floor)
    assert float(np.mean(ori)) < 1.0


def test_warm_started_walk_one_iteration_per_frame() -> None:
    s = Solver(BODY, max_iterations=1)
    rng = np.random.default_rng(4)
    qs = _walk(BODY, 480, 240.0, rng)
    truth = forward(BODY, qs)
    q = s.fit_root_rigid(truth.markers[0] + rng.normal(0, 1.0, (BODY.n_markers, 3)))
    q = s.fit(truth.markers[0], q, iterations=30).q  # initialisation, off the hot path
    sq, ori = [], []
    occl = 0
    for f in range(qs.shape[0]):
        obs = truth.markers[f] + rng.normal(0, 1.0, (BODY.n_markers, 3))
        hidden = rng.random(BODY.n_markers) < 0.1
        obs[hidden] = np.nan
        res = s.fit(obs, q)
        q = res.q
        occl += int(res.occluded.sum())
        if f >= 10:
            sq.append(np.mean(np.sum((res.model_markers - truth.markers[f]) ** 2, axis=1)))
            ori.append(_orientation_error_deg(res, truth.seg2world_R[f]))
    rms = float(np.sqrt(np.mean(sq)))
    floor = _noise_floor_mm(BODY.n_dof, round(0.9 * BODY.n_markers), 1.0)
    assert rms <= 1.3 * floor, (rms, floor)
    assert float(np.mean(ori)) < 1.0
    assert occl > 0  # the hand / foot with one of few markers hidden is flagged some of the time


@pytest.mark.parametrize("joint", [JointType.HINGE, JointType.HARDYSPICER, JointType.BALL, JointType.FREE])
def test_chain_recovers_every_joint_type(joint: JointType) -> None:
    # three markers per segment so every joint type is determined
    b = SkeletonBuilder("Chain3")
    b.add_segment("Root", None, JointType.FREE)
    b.add_segment("A", "Root", joint, pre_position=[100, 0, 0], axis=[0, 0, 1], axis_pair=[0, 0, 1, 0, 1, 0])
    b.add_segment("B", "A", joint, pre_position=[100, 0, 0], axis=[0, 0, 1], axis_pair=[0, 0, 1, 0, 1, 0])
    for seg in ("Root", "A", "B"):
        for k, p in enumerate(((50, 10, 0), (30, -20, 15), (60, 0, -25))):
            b.add_marker(f"{seg}{k}", seg, p)
    skel = b.build()
    s = Solver(skel, max_iterations=40, prior_scale=0.0, tolerance=1e-10)
    rng = np.random.default_rng(5)
    for _ in range(5):
        q = skel.zero_state() + rng.normal(0, 0.5, skel.n_dof)
        q[3:6] = rng.normal(0, 300, 3)
        truth = forward(skel, q).markers[0]
        res = s.fit(truth, q + rng.normal(0, 0.15, skel.n_dof))
        assert res.rms_mm < 1e-6
        assert not res.occluded.any()


# ---------------------------------------------------------------------------------------------
# locks, prior, occlusion


def _locked_body() -> Skeleton:
    b = SkeletonBuilder("Locked")
    b.add_segment("Root", None, JointType.FREE, t=[None, None, None, None, None, 900.0])
    b.add_segment("A", "Root", JointType.BALL, pre_position=[100, 0, 0], t=[0.2, None, None])
    b.add_segment("B", "A", JointType.HINGE, pre_position=[120, 0, 0], axis=[0, 0, 1], t=[0.5])
    b.add_segment("C", "B", JointType.HARDYSPICER, pre_position=[80, 0, 0], axis_pair=[0, 0, 1, 0, 1, 0])
    for seg in ("Root", "A", "B", "C"):
        for k, p in enumerate(((40, 10, 0), (20, -20, 15), (45, 0, -25))):
            b.add_marker(f"{seg}{k}", seg, p)
    return b.build()


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_locked_dofs_stay_at_their_values(backend: str) -> None:
    skel = _locked_body()
    s = Solver(skel, max_iterations=20, backend=backend)  # type: ignore[arg-type]
    rng = np.random.default_rng(6)
    q_other = skel.zero_state() + rng.normal(0, 0.4, skel.n_dof)  # a pose that breaks the locks
    obs = forward(skel, q_other).markers[0]
    q0 = rng.normal(0, 0.3, skel.n_dof)  # a warm start that ignores them, too
    res = s.fit(obs, q0)
    locked = skel.dof_locked
    assert locked.sum() == 3
    np.testing.assert_array_equal(res.q[locked], skel.dof_lock_value[locked])
    assert np.all(np.isfinite(res.q))
    # the free entries still moved towards the data
    assert res.rms_mm < s.fit(obs, q0, iterations=0).rms_mm


def test_hidden_hand_is_occluded_and_held(solver: Solver) -> None:
    rng = np.random.default_rng(7)
    q = _random_pose(BODY, rng)
    obs = forward(BODY, q).markers[0]
    obs[BODY.marker_index("LFIN")] = np.nan
    hand = BODY.segment_index("LHand")
    d0 = int(BODY.dof_start[hand])
    res = solver.fit(obs, q)
    assert res.occluded[hand]
    assert res.occluded.sum() == 1
    assert not res.dof_determined[d0 : d0 + 2].any() and res.dof_determined[:d0].all()
    # the hold keeps the unseen hand at the warm start (pulled a little towards its MEAN)
    assert np.abs(res.q[d0 : d0 + 2] - q[d0 : d0 + 2]).max() < 0.01
    np.testing.assert_allclose(res.seg2world_R[hand] @ res.seg2world_R[hand].T, np.eye(3), atol=1e-12)
    assert np.isnan(res.residuals[BODY.marker_index("LFIN")])
    assert not res.used[BODY.marker_index("LFIN")]
    # without the hold the markers say nothing about the hand: the MAP answer is the joint MEAN
    bare = Solver(BODY, max_iterations=30, hold_sd_rad=None).fit(obs, q)
    np.testing.assert_allclose(bare.q[d0 : d0 + 2], BODY.mean[d0 : d0 + 2], atol=1e-6)
    assert bare.occluded[hand]
    # the seen segments do not feel the hold: same answer either way (converged fully)
    tight_held = Solver(BODY, max_iterations=50, tolerance=1e-10).fit(obs, q)
    tight_bare = Solver(BODY, max_iterations=50, tolerance=1e-10, hold_sd_rad=None).fit(obs, q)
    np.testing.assert_allclose(tight_bare.q[:d0], tight_held.q[:d0], atol=1e-8)


def test_hidden_arm_flags_the_arm_only(solver: Solver) -> None:
    rng = np.random.default_rng(8)
    q = _random_pose(BODY, rng)
    obs = forward(BODY, q).markers[0]
    for name in ("LSHO", "LUPA", "LELB", "LFRA", "LWRA", "LWRB", "LFIN"):
        obs[BODY.marker_index(name)] = np.nan
    res = solver.fit(obs, q)
    flagged = {BODY.segment_names[i] for i in np.flatnonzero(res.occluded)}
    assert flagged == {"LHumerus", "LRadius", "LHand"}
    assert np.all(np.isfinite(res.seg2world_t)) and res.quality < 1.0


def test_segment_determined_through_its_children() -> None:
    rng = np.random.default_rng(9)
    q = _random_pose(BODY, rng)
    obs = forward(BODY, q).markers[0]
    for name in ("LSHO", "LUPA", "LELB"):  # the humerus's own markers; forearm and hand seen
        obs[BODY.marker_index(name)] = np.nan
    hum = BODY.segment_index("LHumerus")
    assert not Solver(BODY, max_iterations=10).fit(obs, q).occluded[hum]
    # ... unless the caller asks for own markers on every segment
    assert Solver(BODY, max_iterations=10, min_markers_per_segment=1).fit(obs, q).occluded[hum]


def test_marker_on_the_axis_cannot_determine_a_hinge() -> None:
    b = SkeletonBuilder("Axis")
    b.add_segment("Root", None, JointType.FREE)
    b.add_segment("A", "Root", JointType.HINGE, pre_position=[100, 0, 0], axis=[0, 0, 1], mean=[0.3])
    for k, p in enumerate(((0, 10, 0), (10, 0, 5), (0, 0, 30))):
        b.add_marker(f"R{k}", "Root", p)
    b.add_marker("A_on_axis", "A", (0, 0, 40))
    skel = b.build()
    q = skel.zero_state()
    q[6] = -0.4
    obs = forward(skel, q).markers[0]
    res = Solver(skel, max_iterations=10).fit(obs, q)
    assert list(res.occluded) == [False, True]
    assert not res.dof_determined[6]
    assert res.q[6] == pytest.approx(-0.4, abs=0.01)  # held at the warm start ...
    assert 0.0 < res.quality < 1.0
    bare = Solver(skel, max_iterations=10, hold_sd_rad=None).fit(obs, q)
    assert bare.q[6] == pytest.approx(0.3, abs=1e-6)  # ... or, without the hold, at the prior mean


def test_weights_zero_ignores_a_marker(solver: Solver) -> None:
    rng = np.random.default_rng(10)
    q = _random_pose(BODY, rng)
    obs = forward(BODY, q).markers[0]
    bad = BODY.marker_index("C7")
    obs[bad] += 80.0  # a wrong label
    w = np.ones(BODY.n_markers)
    w[bad] = 0.0
    res = solver.fit(obs, q, weights=w)
    assert not res.used[bad]
    assert res.rms_mm < 0.1
    assert solver.fit(obs, q).rms_mm > 5.0


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_robust_loss_limits_a_wrong_label(backend: str) -> None:
    rng = np.random.default_rng(19)
    q = _random_pose(BODY, rng)
    truth = forward(BODY, q).markers[0]
    obs = truth + rng.normal(0, 1.0, truth.shape)
    wrong = BODY.marker_index("LKNE")
    obs[wrong] += [0.0, 120.0, 40.0]  # a swapped / ghost label
    others = np.arange(BODY.n_markers) != wrong
    plain = Solver(BODY, max_iterations=30, backend=backend).fit(obs, q)  # type: ignore[arg-type]
    robust = Solver(BODY, max_iterations=30, robust_mm=5.0, backend=backend).fit(obs, q)  # type: ignore[arg-type]
    err_plain = np.sqrt(np.mean(np.sum((plain.model_markers - truth)[others] ** 2, axis=1)))
    err_robust = np.sqrt(np.mean(np.sum((robust.model_markers - truth)[others] ** 2, axis=1)))
    assert err_robust < 0.5 * err_plain
    assert robust.residuals[wrong] > 100.0  # the wrong label stands out instead of being fitted


# ---------------------------------------------------------------------------------------------
# bad input: never an exception, finite output, low quality


def _finite(res: FitResult) -> bool:
    arrays = (res.q, res.seg2world_R, res.seg2world_t, res.seg2parent_R, res.seg2parent_t, res.model_markers)
    return all(bool(np.all(np.isfinite(a))) for a in arrays) and 0.0 <= res.quality <= 1.0


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_no_markers_holds_the_warm_start(backend: str) -> None:
    s = Solver(BODY, max_iterations=5, backend=backend)  # type: ignore[arg-type]
    rng = np.random.default_rng(11)
    q = _random_pose(BODY, rng)
    res = s.fit(np.full((BODY.n_markers, 3), np.nan), q)
    assert _finite(res)
    assert res.quality == 0.0 and res.n_used == 0 and np.isnan(res.rms_mm)
    assert res.occluded.all()
    np.testing.assert_allclose(res.q[:6], q[:6], atol=1e-9)  # the root has no prior: it stays put
    assert np.abs(res.q[6:] - q[6:]).max() < 0.01  # joints are held, relaxing towards their MEAN
    bare = Solver(BODY, max_iterations=5, backend=backend, hold_sd_rad=None)  # type: ignore[arg-type]
    np.testing.assert_allclose(bare.fit(np.full((BODY.n_markers, 3), np.nan), q).q[6:], BODY.mean[6:], atol=1e-6)


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_a_held_root_turns_across_half_a_turn(backend: str) -> None:
    """The demo model facing backwards (heading π + 0.06), its pelvis, one thigh, one shank and one
    foot hidden: the root's rotation is undetermined, so the hold pulls it to the warm start
    (heading π − 0.06). The step across π used to wrap q by almost 2π, the hold saw a half turn,
    and every step was rejected: 19.5 mm RMS after 2 iterations, q unmoved (a hidden pelvis of a
    subject walking backwards fell behind its legs)."""
    skel = compile(load_demo())
    truth = np.where(np.isfinite(skel.zero_state()), skel.zero_state(), 0.0)
    truth[0:3] = [0.0, 0.0, -(np.pi - 0.06)]  # the Free root: rotation first
    q0 = truth.copy()
    q0[0:3] = [0.0, 0.0, np.pi - 0.06]
    obs = forward(skel, truth).markers[0].copy()
    hidden = [skel.marker_index(n) for n in ("LASI", "RASI", "LPSI", "RPSI", "LTHI", "LKNE", "RTIB", "RHEE", "RTOE")]
    obs[hidden] = np.nan
    res = Solver(skel, backend=backend).fit(obs, q0, iterations=2)  # type: ignore[arg-type]
    assert not res.dof_determined[0:3].all()  # the hold is on
    assert res.rms_mm < 1.0
    assert np.linalg.norm(res.q[0:3]) <= np.pi  # given canonical
    # it turned across π (most of the 0.12 rad; the held DOFs leave the joints some of it)
    turned = helical_to_matrix(q0[0:3]).T @ helical_to_matrix(res.q[0:3])
    assert 0.06 < np.arccos(np.clip((np.trace(turned) - 1) / 2, -1, 1)) < 0.13 and turned[1, 0] > 0


@pytest.mark.parametrize("value", [1e12, np.inf, -np.inf, np.nan])
def test_absurd_coordinates_are_ignored(solver: Solver, value: float) -> None:
    rng = np.random.default_rng(12)
    q = _random_pose(BODY, rng)
    clean = forward(BODY, q).markers[0]
    obs = clean.copy()
    bad = [BODY.marker_index(n) for n in ("LASI", "T10", "RKNE")]
    obs[bad, 1] = value
    res = solver.fit(obs, q)
    assert _finite(res)
    assert not res.used[bad].any() and np.isnan(res.residuals[bad]).all()
    assert res.rms_mm < 0.1
    everything = solver.fit(np.full_like(obs, value), q)
    assert _finite(everything) and everything.quality == 0.0


def test_far_but_finite_points_never_raise_the_objective(solver: Solver) -> None:
    rng = np.random.default_rng(13)
    q = _random_pose(BODY, rng)
    obs = forward(BODY, q).markers[0]
    obs[::3] = rng.uniform(-9e5, 9e5, obs[::3].shape)  # garbage inside the bound
    start = solver.fit(obs, q, iterations=0)
    res = solver.fit(obs, q, iterations=10)
    assert _finite(res)
    assert res.cost <= start.cost
    assert res.quality < 0.1


def test_duplicate_points(solver: Solver) -> None:
    rng = np.random.default_rng(14)
    q = _random_pose(BODY, rng)
    obs = np.tile(forward(BODY, q).markers[0][0], (BODY.n_markers, 1))
    res = solver.fit(obs, q)
    assert _finite(res)
    assert res.quality < 0.2
    # two markers reported at one point: still a sane fit of the rest
    clean = solver.fit(forward(BODY, q).markers[0], q)
    obs = forward(BODY, q).markers[0]
    obs[BODY.marker_index("RASI")] = obs[BODY.marker_index("LASI")]
    res = solver.fit(obs, q)
    assert _finite(res) and res.quality < clean.quality


def test_bad_warm_start_and_weights(solver: Solver) -> None:
    rng = np.random.default_rng(15)
    q = _random_pose(BODY, rng)
    obs = forward(BODY, q).markers[0]
    q0 = q.copy()
    q0[[2, 7, 20]] = [np.nan, np.inf, -np.inf]
    w = np.ones(BODY.n_markers)
    w[:3] = [np.nan, -1.0, np.inf]
    res = solver.fit(obs, q0, weights=w)
    assert _finite(res)
    assert not res.used[:3].any()


def test_wrong_shapes_are_errors(solver: Solver) -> None:
    with pytest.raises(ValueError, match="observed markers must have shape"):
        solver.fit(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="q0 must have shape"):
        solver.fit(np.zeros((BODY.n_markers, 3)), np.zeros(2))
    with pytest.raises(ValueError, match="weights must have shape"):
        solver.fit(np.zeros((BODY.n_markers, 3)), weights=np.ones(2))
    with pytest.raises(ValueError, match="backend"):
        Solver(BODY, backend="fortran")  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------
# outputs, backends, initialisation


def test_local_poses_compose_to_world_poses(solver: Solver) -> None:
    rng = np.random.default_rng(16)
    q = _random_pose(BODY, rng)
    res = solver.fit(forward(BODY, q).markers[0], q)
    for s, p in enumerate(BODY.parent):
        if p < 0:
            np.testing.assert_allclose(res.seg2parent_R[s], res.seg2world_R[s])
            continue
        np.testing.assert_allclose(res.seg2world_R[p] @ res.seg2parent_R[s], res.seg2world_R[s], atol=1e-12)
        np.testing.assert_allclose(res.seg2world_t[p] + res.seg2world_R[p] @ res.seg2parent_t[s], res.seg2world_t[s],
                                   atol=1e-9)
    np.testing.assert_allclose(forward(BODY, res.q).markers[0], res.model_markers, atol=1e-9)


@pytest.mark.parametrize("skel_name", ["body", "locked", "dummy_chain"])
def test_numba_equals_numpy(skel_name: str) -> None:
    skel = {"body": BODY, "locked": _locked_body(), "dummy_chain": chain(JointType.DUMMY)}[skel_name]
    kw = {"max_iterations": 4, "hold_sd_rad": 0.3, "robust_mm": 3.0}
    fast = Solver(skel, **kw)  # type: ignore[arg-type]
    ref = Solver(skel, backend="numpy", **kw)  # type: ignore[arg-type]
    rng = np.random.default_rng(17)
    for _ in range(6):
        q = skel.zero_state() + rng.normal(0, 0.3, skel.n_dof)
        obs = forward(skel, q).markers[0] + rng.normal(0, 1.0, (skel.n_markers, 3))
        obs[rng.random(skel.n_markers) < 0.2] = np.nan
        w = rng.uniform(0.5, 2.0, skel.n_markers)
        q0 = q + rng.normal(0, 0.1, skel.n_dof)
        a, b = fast.fit(obs, q0, weights=w), ref.fit(obs, q0, weights=w)
        np.testing.assert_allclose(a.q, b.q, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.seg2world_t, b.seg2world_t, rtol=0, atol=1e-8)
        np.testing.assert_allclose(a.seg2parent_R, b.seg2parent_R, rtol=0, atol=1e-10)
        np.testing.assert_allclose(a.residuals, b.residuals, rtol=0, atol=1e-8)
        np.testing.assert_array_equal(a.occluded, b.occluded)
        np.testing.assert_array_equal(a.dof_determined, b.dof_determined)
        np.testing.assert_array_equal(a.used, b.used)
        assert (a.iterations, a.converged) == (b.iterations, b.converged)
        assert a.quality == pytest.approx(b.quality, abs=1e-9)
        assert a.cost == pytest.approx(b.cost, rel=1e-9)


@pytest.mark.parametrize("heading", [0.0, 1.0, np.pi, -2.5])
def test_fit_root_rigid_recovers_the_root(solver: Solver, heading: float) -> None:
    q = BODY.zero_state()
    q[0:3] = helical_to_matrix_to_vec(heading)
    q[3:6] = [1500.0, -700.0, 980.0]
    obs = forward(BODY, q).markers[0]
    got = solver.fit_root_rigid(obs)
    np.testing.assert_allclose(helical_to_matrix(got[0:3]), helical_to_matrix(q[0:3]), atol=1e-9)
    np.testing.assert_allclose(got[3:6], q[3:6], atol=1e-6)
    # with two pelvis markers left it uses the whole (neutral) body
    obs[[BODY.marker_index("LASI"), BODY.marker_index("RPSI")]] = np.nan
    got = solver.fit_root_rigid(obs)
    np.testing.assert_allclose(got[3:6], q[3:6], atol=1e-6)
    # nothing seen: the warm start back
    np.testing.assert_array_equal(solver.fit_root_rigid(np.full_like(obs, np.nan)), BODY.zero_state())


def helical_to_matrix_to_vec(heading: float) -> np.ndarray:
    """A root tilted a little and turned by heading about z, as a helical vector."""
    r = helical_to_matrix(np.array([0.0, 0.0, heading])) @ helical_to_matrix(np.array([0.05, -0.03, 0.0]))
    out: np.ndarray = matrix_to_helical(r)
    return out


def test_cold_start_from_the_rigid_root_fit(solver: Solver) -> None:
    rng = np.random.default_rng(18)
    ok = 0
    for _ in range(10):
        q = _random_pose(BODY, rng, sd=0.25)
        obs = forward(BODY, q).markers[0]
        res = solver.fit(obs, solver.fit_root_rigid(obs), iterations=30)
        ok += res.rms_mm < 0.5
    assert ok >= 8  # cold starts can end in a local minimum; the labeler re-initialises those


def _stack(a: Skeleton, b: Skeleton) -> Skeleton:
    """Two subjects as one skeleton with two roots."""
    from dataclasses import replace

    cov = np.zeros((a.n_dof + b.n_dof,) * 2)
    cov[: a.n_dof, : a.n_dof] = a.covariance
    cov[a.n_dof :, a.n_dof :] = b.covariance
    cat = np.concatenate
    return replace(
        a, name="Two",
        segment_names=tuple(f"a:{n}" for n in a.segment_names) + tuple(f"b:{n}" for n in b.segment_names),
        parent=cat([a.parent, np.where(b.parent >= 0, b.parent + a.n_segments, -1)]),
        joint_type=cat([a.joint_type, b.joint_type]), joint_names=a.joint_names + b.joint_names,
        dof_start=cat([a.dof_start, b.dof_start + a.n_dof]), dof_count=cat([a.dof_count, b.dof_count]),
        pre_R=cat([a.pre_R, b.pre_R]), pre_t=cat([a.pre_t, b.pre_t]), post_R=cat([a.post_R, b.post_R]),
        post_t=cat([a.post_t, b.post_t]), axes=cat([a.axes, b.axes]), dof_locked=cat([a.dof_locked, b.dof_locked]),
        dof_lock_value=cat([a.dof_lock_value, b.dof_lock_value]), mean=cat([a.mean, b.mean]), covariance=cov,
        marker_names=tuple(f"a:{n}" for n in a.marker_names) + tuple(f"b:{n}" for n in b.marker_names),
        marker_segment=cat([a.marker_segment, b.marker_segment + a.n_segments]),
        marker_local=cat([a.marker_local, b.marker_local]),
        marker_covariance=cat([a.marker_covariance, b.marker_covariance]),
        marker_weight=cat([a.marker_weight, b.marker_weight]), marker_status=a.marker_status + b.marker_status,
        sticks=cat([a.sticks, b.sticks + a.n_markers]),
    )


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_two_roots_solve_like_two_subjects(backend: str) -> None:
    a, b = BODY, _locked_body()
    two = _stack(a, b)
    kw = {"max_iterations": 5, "tolerance": 1e-12, "backend": backend}
    sa, sb, st = Solver(a, **kw), Solver(b, **kw), Solver(two, **kw)  # type: ignore[arg-type]
    rng = np.random.default_rng(20)
    qa, qb = _random_pose(a, rng), b.zero_state() + rng.normal(0, 0.3, b.n_dof)
    oa = forward(a, qa).markers[0] + rng.normal(0, 1.0, (a.n_markers, 3))
    ob = forward(b, qb).markers[0] + rng.normal(0, 1.0, (b.n_markers, 3))
    oa[a.marker_index("LFIN")] = np.nan  # one occluded segment in the first subject
    q0a, q0b = qa + rng.normal(0, 0.05, a.n_dof), qb + rng.normal(0, 0.05, b.n_dof)
    ra, rb = sa.fit(oa, q0a), sb.fit(ob, q0b)
    rt = st.fit(np.concatenate([oa, ob]), np.concatenate([q0a, q0b]))
    # LM damping is shared, so the paths can differ in the last digits only
    np.testing.assert_allclose(rt.q, np.concatenate([ra.q, rb.q]), atol=1e-6)
    np.testing.assert_array_equal(rt.occluded, np.concatenate([ra.occluded, rb.occluded]))
    np.testing.assert_array_equal(rt.dof_determined, np.concatenate([ra.dof_determined, rb.dof_determined]))


def test_iterations_zero_returns_the_sanitised_warm_start(solver: Solver) -> None:
    rng = np.random.default_rng(21)
    q = _random_pose(BODY, rng)
    obs = forward(BODY, q).markers[0]
    res = solver.fit(obs, q, iterations=0)
    assert res.iterations == 0 and not res.converged
    np.testing.assert_array_equal(res.q, q)
    assert res.rms_mm < 1e-9


@pytest.mark.parametrize("skel_name", ["body", "locked", "two_roots", "free", "ball", "hardyspicer", "hinge", "dummy"])
def test_normal_equations_equal_the_reference(skel_name: str) -> None:
    """The kernel sums H, g and H_geo from subtree moments; the reference sums Jᵀ W J per marker."""
    from vststream.kinematics.jacobian import KIND_TRANS, nb_dof_axes, nb_forward
    from vststream.solving import reference
    from vststream.solving.kernels import nb_build

    joints = {"free": JointType.FREE, "ball": JointType.BALL, "hardyspicer": JointType.HARDYSPICER,
              "hinge": JointType.HINGE, "dummy": JointType.DUMMY}
    skel = chain(joints[skel_name]) if skel_name in joints else {
        "body": BODY, "locked": _locked_body(), "two_roots": _stack(BODY, _locked_body())}[skel_name]
    s = Solver(skel, hold_sd_rad=0.3)
    k, lay = s.constants, s.layout
    d, n, m = skel.n_dof, skel.n_segments, skel.n_markers
    trans = np.flatnonzero(lay.dof_kind == KIND_TRANS)
    rng = np.random.default_rng(31)
    for trial in range(6):
        q = skel.zero_state() + rng.normal(0, 0.4, d)
        if trans.size:  # far from the world origin too (the kernel takes moments about a marker)
            q[trans] += rng.normal(0, 3000.0, trans.size)
        qs = q + rng.normal(0, 0.05, d)
        obs = forward(skel, q).markers[0] + rng.normal(0, 3.0, (m, 3))
        used = rng.random(m) > 0.25
        user_w = rng.uniform(0.5, 2.0, m)
        hold = np.where(rng.random(d) < 0.3, 4.0, 0.0)
        robust = 0.0 if trial % 2 else 4.0
        h_ref, g_ref, geo_ref = reference._build(skel, lay, forward(skel, q), q, qs, k, obs, used, user_w, hold, robust)
        seg_r, seg_t = np.empty((n, 3, 3)), np.empty((n, 3))
        jnt_r, jnt_t, mk = np.empty((n, 3, 3)), np.empty((n, 3)), np.empty((m, 3))
        nb_forward(skel.parent, skel.joint_type, skel.dof_start, skel.pre_R, skel.pre_t, skel.post_R, skel.post_t,
                   skel.axes, skel.marker_segment, skel.marker_local, q, seg_r, seg_t, jnt_r, jnt_t, mk)
        axis, pivot = np.zeros((d, 3)), np.zeros((d, 3))
        nb_dof_axes(skel.joint_type, skel.dof_start, skel.axes, lay.rot_mode, q, jnt_r, jnt_t, axis, pivot)
        h, g, geo = np.empty((d, d)), np.empty(d), np.empty((d, d))
        nb_build(skel.parent, skel.joint_type, skel.dof_start, skel.dof_count, lay.rot_mode, lay.dof_kind, lay.chain,
                 lay.chain_len, skel.marker_segment, seg_r, mk, axis, pivot, obs, used, user_w, k.w_local, q, qs,
                 k.free, k.prior_info, k.prior_mean, hold, h, g, geo, True, robust)
        # moments about one point cancel in the last digits: ~1e-11 of the largest entry at 3 m
        for got, ref in ((h, h_ref), (g, g_ref), (geo, geo_ref)):
            np.testing.assert_allclose(got, ref, rtol=0, atol=1e-10 * max(float(np.abs(ref).max()), 1.0))
