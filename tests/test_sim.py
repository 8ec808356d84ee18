"""The simulator: determinism, truth consistency, fault statistics, smooth motion, every model."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tests.skeletons import chain, full_body
from vststream.errors import ConfigError
from vststream.frames import NO_ID
from vststream.geometry.rotations import matrix_to_helical, quat_to_matrix
from vststream.kinematics import JointType, Skeleton, SkeletonBuilder, forward
from vststream.sim import BLOCK_FRAMES, PRESETS, SCENARIOS, SimConfig, Simulator, preset, truth_record
from vststream.sim.markers import BurstOcclusion, clipped_lognormal_mean
from vststream.sim.motion import FourierSeries, analyse_body, name_role, name_side

BODY = full_body()


def demo_skeleton() -> Skeleton:
    try:
        from vststream.kinematics import compile as compile_model
        from vststream.template import load_demo

        return compile_model(load_demo())
    except Exception as exc:  # the demo model is another helper's work
        pytest.skip(f"demo model not available: {exc}")


def hidden_runs(hidden: np.ndarray) -> np.ndarray:
    """Lengths (frames) of every run of True per column of a (T, M) bool array."""
    runs = []
    pad = np.zeros((1, hidden.shape[1]), dtype=bool)
    h = np.concatenate([pad, hidden, pad]).astype(np.int8)
    d = np.diff(h, axis=0)
    for m in range(hidden.shape[1]):
        starts = np.flatnonzero(d[:, m] == 1)
        ends = np.flatnonzero(d[:, m] == -1)
        runs.extend((ends - starts).tolist())
    return np.asarray(runs)


# ------------------------------------------------------------------------------ determinism


def test_same_seed_same_frames_and_random_access_equals_sequential() -> None:
    cfg = preset("realistic", seed=5, frames=400)
    a = Simulator(BODY, cfg)
    b = Simulator(BODY, cfg)
    jump = b.frame(333)  # random access first, then sequential
    seq = list(a.frames(0, 400))
    assert len(seq) == 400 and [f.index for f in seq] == list(range(400))
    for i in (0, 1, BLOCK_FRAMES - 1, BLOCK_FRAMES, 333, 399):
        fb = jump if i == 333 else b.frame(i)
        np.testing.assert_array_equal(seq[i].points, fb.points)
        np.testing.assert_array_equal(seq[i].point_marker, fb.point_marker)
        np.testing.assert_array_equal(seq[i].subjects[0].q, fb.subjects[0].q)
    other = Simulator(BODY, cfg.replace(seed=6)).frame(10)
    assert other.points.shape != seq[10].points.shape or not np.allclose(other.points, seq[10].points)
    with pytest.raises(IndexError):
        a.frame(400)
    with pytest.raises(IndexError):
        a.frame(-1)


def test_frame_numbers_and_capture_times() -> None:
    sim = Simulator(BODY, SimConfig(rate_hz=240.0, t0_us=1_000_000, first_frame=7, frames=3))
    fs = list(sim)
    assert [f.frame for f in fs] == [7, 8, 9]
    assert [f.t_capture_us for f in fs] == [1_000_000, 1_004_167, 1_008_333]


# ------------------------------------------------------------------------------ truth


def test_truth_is_forward_kinematics_of_q_and_points_are_truth_plus_noise() -> None:
    cfg = SimConfig(scenario="walk", noise_mm=1.0, soft_tissue_mm=2.0, ghosts=4, ghosts_near=3, seed=2, frames=600)
    sim = Simulator(BODY, cfg)
    resid = []
    for f in sim.frames(0, 600, ):
        st = f.subjects[0]
        fk = forward(BODY, st.q)
        np.testing.assert_allclose(st.markers, fk.markers[0], atol=1e-9)
        np.testing.assert_allclose(st.seg2world_R, fk.seg2world_R[0], atol=1e-12)
        np.testing.assert_allclose(st.seg2world_t, fk.seg2world_t[0], atol=1e-9)
        real = f.point_marker >= 0
        assert int(real.sum()) == int(st.visible.sum())
        assert f.n_ghosts == 7 and int((~real).sum()) == 7
        assert np.all(f.point_subject[~real] == -1)
        mk = f.point_marker[real]
        assert np.all(st.visible[mk]) and len(set(mk.tolist())) == mk.size
        resid.append(f.points[real] - st.markers[mk] - st.soft_tissue[mk])
        # near ghosts sit 10-30 mm from some marker (with its skin offset)
        ghosts = f.points[~real]
        d = np.linalg.norm(ghosts[:, None, :] - (st.markers + st.soft_tissue)[None], axis=2).min(axis=1)
        assert np.sum((d >= 10.0 - 1e-9) & (d <= 30.0 + 1e-9)) >= 3
        lo = np.array([-4000.0, -3000.0, 0.0])
        hi = np.array([4000.0, 3000.0, 2500.0])
        assert np.all((ghosts >= lo - 30.0) & (ghosts <= hi + 30.0))
    r = np.concatenate(resid)
    assert r.shape[0] > 600 * 30
    assert abs(float(r.std()) - 1.0) < 0.03  # per-axis sd of the noise
    assert abs(float(r.mean())) < 0.02
    assert float(np.abs(r).max()) < 6.5


def test_soft_tissue_is_slow_and_has_the_configured_rms() -> None:
    sim = Simulator(BODY, SimConfig(scenario="neutral", noise_mm=0.0, soft_tissue_mm=3.0, seed=4, frames=2400))
    sta = np.array([sim.frame(i).subjects[0].soft_tissue for i in range(0, 2400, 2)])
    # in each marker's segment frame it is the same process; in world its RMS is the same
    assert 2.4 < float(np.sqrt((sta**2).mean())) < 3.6
    step = np.abs(np.diff(sta, axis=0)).max()  # per 2 frames at 240 Hz
    assert step < 3.0 * 2.0 * math.pi * 1.5 * (2 / 240) * 3.0  # bounded by the 1.5 Hz top of the band
    seen = sim.frame(0)
    real = seen.point_marker >= 0
    np.testing.assert_allclose(
        seen.points[real], (seen.subjects[0].markers + seen.subjects[0].soft_tissue)[seen.point_marker[real]], atol=1e-9
    )


def test_unshuffled_order_is_model_order_then_ghosts() -> None:
    f = Simulator(BODY, SimConfig(shuffle=False, ghosts=2, occlusion=0.2, occlusion_mode="random", seed=3)).frame(5)
    real = f.point_marker >= 0
    assert np.all(real[: int(real.sum())]) and not np.any(real[int(real.sum()) :])
    assert np.all(np.diff(f.point_marker[real]) > 0)


def test_shuffle_mixes_ghosts_in() -> None:
    sim = Simulator(BODY, SimConfig(ghosts=5, seed=3))
    last_five_ghosts = sum(bool(np.all(sim.frame(i).point_marker[-5:] < 0)) for i in range(50))
    assert last_five_ghosts < 5


def test_truth_record_is_json_and_matches_the_frame() -> None:
    sim = Simulator(BODY, SimConfig(scenario="two", ghosts=2, occlusion=0.1, seed=8))
    f = sim.frame(77)
    rec = json.loads(json.dumps(truth_record(f)))
    assert rec["frame"] == f.frame and rec["n_points"] == f.points.shape[0] and rec["n_ghosts"] == 2
    assert len(rec["labels"]) == f.points.shape[0] and rec["labels"].count(None) == 2
    k = int(np.flatnonzero(f.point_marker >= 0)[0])
    s, m = int(f.point_subject[k]), int(f.point_marker[k])
    assert rec["labels"][k] == f"{sim.subject_names[s]}:{BODY.marker_names[m]}"
    assert [x["name"] for x in rec["subjects"]] == list(sim.subject_names)
    for si, subj in enumerate(rec["subjects"]):
        st = f.subjects[si]
        np.testing.assert_allclose(subj["q"], st.q)
        for name, pose in subj["segments"].items():
            seg = BODY.segment_index(name)
            np.testing.assert_allclose(pose["p"], st.seg2world_t[seg])
            np.testing.assert_allclose(quat_to_matrix(np.array(pose["q"])), st.seg2world_R[seg], atol=1e-12)
        assert set(subj["occluded"]) == {BODY.marker_names[i] for i in np.flatnonzero(~st.visible)}
    assert f.truth == truth_record(f)


def test_marker_frame_with_and_without_ids() -> None:
    sim = Simulator(BODY, SimConfig(scenario="two", ghosts=3, seed=1))
    f = sim.frame(3)
    plain = f.to_marker_frame(t_receive_us=5)
    assert plain.ids is None and plain.frame == f.frame and plain.t_receive_us == 5
    np.testing.assert_array_equal(plain.points, f.points)
    labeled = f.to_marker_frame(with_ids=True)
    assert labeled.ids is not None and labeled.labels is not None
    assert int((labeled.ids == NO_ID).sum()) == 3
    real = labeled.ids != NO_ID
    assert len(set(labeled.ids[real].tolist())) == int(real.sum())
    for i in np.flatnonzero(real):
        name = labeled.labels[int(labeled.ids[i])]
        assert name == f"{sim.subject_names[f.point_subject[i]]}:{BODY.marker_names[f.point_marker[i]]}"


# ------------------------------------------------------------------------------ occlusion


def test_random_occlusion_fraction() -> None:
    sim = Simulator(BODY, SimConfig(occlusion=0.1, occlusion_mode="random", seed=9))
    vis = np.array([sim.frame(i).subjects[0].visible for i in range(2000)])
    assert abs(1.0 - float(vis.mean()) - 0.1) < 0.01
    # independent: runs are short (geometric with p = 0.1: mean 1.11 frames)
    assert float(hidden_runs(~vis).mean()) < 1.3


@pytest.mark.parametrize("fraction", [0.1, 0.3])
def test_bursty_occlusion_fraction_and_segment_correlation(fraction: float) -> None:
    sim = Simulator(BODY, SimConfig(occlusion=fraction, occlusion_mode="bursty", seed=12))
    occ = sim.occlusion
    assert occ is not None
    t = np.arange(240 * 300) / 240.0  # five minutes
    hidden = occ.hidden(t)
    assert abs(float(hidden.mean()) - fraction) < 0.025
    per_marker = hidden.mean(axis=0)
    assert per_marker.min() > fraction / 2 and per_marker.max() < fraction * 1.6
    # markers of one segment disappear together, markers of different segments do not
    seg = BODY.marker_segment
    c = np.corrcoef(hidden.T.astype(np.float64))
    same = [c[i, j] for i in range(len(seg)) for j in range(i) if seg[i] == seg[j]]
    diff = [c[i, j] for i in range(len(seg)) for j in range(i) if seg[i] != seg[j]]
    assert np.mean(same) > 0.35 and abs(np.mean(diff)) < 0.05
    # the simulator's frames use exactly this mask
    for i in (0, 1000, 5000):
        np.testing.assert_array_equal(sim.frame(i).subjects[0].visible, ~hidden[i])


def test_burst_lengths_follow_the_configuration() -> None:
    cfg = SimConfig(occlusion=0.1, occlusion_mode="bursty", burst_ms=120.0, burst_sigma=0.6, burst_min_ms=20.0, burst_max_ms=600.0, seed=3)
    occ = Simulator(BODY, cfg).occlusion
    assert occ is not None
    b = occ.bursts_between(0.0, 1200.0)
    _, first = np.unique(b.burst, return_index=True)
    length_ms = (b.end_s - b.start_s)[first] * 1000.0
    assert length_ms.size > 3000
    assert abs(float(np.median(length_ms)) - 120.0) < 8.0
    assert length_ms.min() >= 20.0 - 1e-9 and length_ms.max() <= 600.0 + 1e-9
    log_sd = float(np.std(np.log(length_ms[(length_ms > 25) & (length_ms < 590)])))
    assert 0.5 < log_sd < 0.65
    assert abs(float(length_ms.mean()) / 1000.0 - clipped_lognormal_mean(0.12, 0.6, 0.02, 0.6)) < 0.006
    # what a labeler sees: hidden runs of tens to hundreds of ms
    runs_ms = hidden_runs(occ.hidden(np.arange(240 * 120) / 240.0)) / 240.0 * 1000.0
    assert 100.0 < float(np.median(runs_ms)) < 160.0
    assert np.percentile(runs_ms, 95) < 700.0


def test_burst_slots_do_not_depend_on_the_order_of_queries() -> None:
    kw = {"median_ms": 100.0, "sigma": 0.5, "min_ms": 20.0, "max_ms": 500.0, "share": 0.75}
    a = BurstOcclusion(4, BODY.marker_segment, 0.2, **kw)
    b = BurstOcclusion(4, BODY.marker_segment, 0.2, **kw)
    t = np.arange(0, 30, 1 / 240)
    late = b.hidden(t[5000:])
    np.testing.assert_array_equal(a.hidden(t)[5000:], late)


# ------------------------------------------------------------------------------ motion


def _angular_speed(r: np.ndarray, dt: float) -> np.ndarray:
    """(T, 3, 3) rotations -> (T-1,) angular speed rad/s."""
    rel = np.einsum("tji,tjk->tik", r[:-1], r[1:])
    out: np.ndarray = np.linalg.norm(matrix_to_helical(rel), axis=1) / dt
    return out


# scenario -> (max joint speed rad/s, max joint acceleration rad/s², max root speed mm/s,
# max root acceleration mm/s²); the outer walker of "two" speeds up in the bends
MOTION_BOUNDS = {
    "neutral": (1.0, 20.0, 100.0, 2000.0),
    "boot": (1.0, 20.0, 100.0, 2000.0),
    "walk": (8.0, 200.0, 1700.0, 6000.0),
    "two": (8.0, 200.0, 2000.0, 6000.0),
    "rom": (8.0, 150.0, 600.0, 5000.0),
    "kicks": (35.0, 1500.0, 600.0, 6000.0),
}


@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_motion_is_smooth(scenario: str) -> None:
    rate = 240.0
    dt = 1.0 / rate
    sim = Simulator(BODY, SimConfig(scenario=scenario, seed=21))
    t = np.arange(int(rate * 12)) * dt
    q = sim.joint_states(t)[0]
    body = sim.plans[0].body
    root = int(BODY.dof_start[body.root])
    joints = np.ones(BODY.n_dof, dtype=bool)
    joints[root : root + 6] = False
    vel = np.diff(q[:, joints], axis=0) / dt
    acc = np.diff(q[:, joints], n=2, axis=0) / dt**2
    vmax, amax, root_v, root_a = MOTION_BOUNDS[scenario]
    assert float(np.abs(vel).max()) < vmax
    assert float(np.abs(acc).max()) < amax
    # the root: translation and rotation continuous (no teleports), accelerations bounded
    poses = forward(BODY, q)
    pos = poses.seg2world_t[:, body.root]
    v = np.diff(pos, axis=0) / dt
    assert float(np.linalg.norm(v, axis=1).max()) < root_v
    assert float(np.linalg.norm(np.diff(v, axis=0), axis=1).max()) / dt < root_a
    w = _angular_speed(poses.seg2world_R[:, body.root], dt)
    assert float(w.max()) < 3.0
    assert float(np.abs(np.diff(w)).max()) / dt < 60.0


def test_kicks_are_fast_and_walk_is_not() -> None:
    def knee_speed(scenario: str, **kw: float) -> float:
        sim = Simulator(BODY, SimConfig(scenario=scenario, seed=2, **kw))
        q = sim.joint_states(np.arange(0, 5, 1 / 480))[0]
        k = int(BODY.dof_start[BODY.segment_index("LTibia")])
        return float(np.abs(np.diff(q[:, k])).max() * 480)

    walk, kick, fast = knee_speed("walk"), knee_speed("kicks"), knee_speed("kicks", kick_speed=1.6)
    assert 3.0 < walk < 8.0
    assert 15.0 < kick < 25.0
    assert fast > 1.4 * kick


def test_walk_moves_at_the_speed_and_stays_inside_the_volume() -> None:
    cfg = SimConfig(scenario="walk", seed=4)
    sim = Simulator(BODY, cfg)
    t = np.arange(0, 60, 1 / 30)
    poses = forward(BODY, sim.joint_states(t)[0])
    mk = poses.markers
    assert mk[..., 0].min() > -4000 and mk[..., 0].max() < 4000
    assert mk[..., 1].min() > -3000 and mk[..., 1].max() < 3000
    assert mk[..., 2].min() > -15.0 and mk[..., 2].max() < 2500
    pelvis = poses.seg2world_t[:, 0]
    speed = np.linalg.norm(np.diff(pelvis[:, :2], axis=0), axis=1) * 30
    assert abs(float(speed.mean()) - 1200.0) < 60.0
    # it covers the volume: walks round, turning through every heading
    assert np.ptp(pelvis[:, 0]) > 5000 and np.ptp(pelvis[:, 1]) > 3000
    bob = np.ptp(pelvis[:, 2])
    assert 20.0 < bob < 70.0
    # the feet reach the floor on every stride and lift off it
    toes = mk[:, [BODY.marker_index("LTOE"), BODY.marker_index("RTOE")], 2]
    assert toes.min() > -15.0 and np.percentile(toes.min(axis=1), 50) < 40.0 and toes.max() > 100.0


def test_gait_is_in_phase() -> None:
    sim = Simulator(BODY, SimConfig(scenario="walk", seed=7))
    t = np.arange(0, 4, 1 / 120)
    p = forward(BODY, sim.joint_states(t)[0])
    fwd = p.seg2world_R[:, 0, :, 0]  # pelvis x axis = body forward
    jc = p.joint2world_t

    def ahead(seg: str, ref: str) -> np.ndarray:
        out: np.ndarray = np.einsum("ti,ti->t", jc[:, BODY.segment_index(seg)] - jc[:, BODY.segment_index(ref)], fwd)
        return out

    la, ra = ahead("LFoot", "LFemur"), ahead("RFoot", "RFemur")
    lh = ahead("LHand", "LHumerus")
    assert np.ptp(la) > 450 and np.ptp(ra) > 450  # stride ~1.3 m
    assert np.corrcoef(la, ra)[0, 1] < -0.6  # legs alternate
    assert np.corrcoef(la, lh)[0, 1] < -0.5  # arms swing against the same-side leg
    # knees bend forward, never backward
    mid = 0.5 * (jc[:, BODY.segment_index("LFemur")] + jc[:, BODY.segment_index("LFoot")])
    knee = np.einsum("ti,ti->t", jc[:, BODY.segment_index("LTibia")] - mid, fwd)
    assert knee.min() > -5.0 and knee.max() > 100.0


def test_two_subjects_walk_side_by_side() -> None:
    sim = Simulator(BODY, SimConfig(scenario="two", seed=3))
    assert sim.subject_names == ("Body1", "Body2")
    t = np.arange(0, 20, 1 / 20)
    qa, qb = sim.joint_states(t)
    pa = forward(BODY, qa).seg2world_t[:, 0]
    pb = forward(BODY, qb).seg2world_t[:, 0]
    d = np.linalg.norm(pa[:, :2] - pb[:, :2], axis=1)
    assert d.min() > 900.0 and d.max() < 1100.0
    f = sim.frame(10)
    assert set(f.point_subject.tolist()) == {0, 1}


def test_boot_places_subjects_anywhere_facing_anywhere() -> None:
    headings, places = [], []
    for seed in range(12):
        sim = Simulator(BODY, SimConfig(scenario="boot", seed=seed))
        f = sim.frame(0)
        r = f.subjects[0].seg2world_R[0]
        headings.append(math.atan2(r[1, 0], r[0, 0]))
        places.append(f.subjects[0].seg2world_t[0, :2])
        assert np.all(np.abs(f.subjects[0].markers[:, 0]) < 4000) and np.all(np.abs(f.subjects[0].markers[:, 1]) < 3000)
    h = np.sort(np.mod(headings, 2 * math.pi))
    gaps = np.diff(np.concatenate([h, h[:1] + 2 * math.pi]))
    assert gaps.max() < math.pi  # no half of the compass left out
    xy = np.array(places)
    assert np.ptp(xy[:, 0]) > 2500 and np.ptp(xy[:, 1]) > 1500
    # near neutral: joint angles stay within a few degrees of the neutral pose
    sim = Simulator(BODY, SimConfig(scenario="boot", seed=1))
    q = sim.joint_states(np.arange(0, 5, 0.05))[0]
    assert float(np.abs(q[:, 6:] - sim.plans[0].body.q0[6:]).max()) < math.radians(8)


def test_explicit_placement_and_heading() -> None:
    sim = Simulator(BODY, SimConfig(scenario="neutral", start_xy_mm=(1500.0, -700.0), heading_deg=90.0, seed=1))
    f = sim.frame(0)
    np.testing.assert_allclose(f.subjects[0].seg2world_t[0, :2], (1500.0, -700.0), atol=25.0)
    fwd = f.subjects[0].seg2world_R[0][:, 0]
    assert fwd[1] > 0.99


def test_locked_dofs_stay_locked_and_unknown_names_still_move() -> None:
    b = SkeletonBuilder("Odd")
    b.add_segment("Base", None, JointType.FREE, mean=[0, 0, 0, 0, 0, 1000.0])
    b.add_segment("Arm1", "Base", JointType.BALL, pre_position=[0, 0, 200], t=[0.2, None, 0.0])
    b.add_segment("Arm2", "Arm1", JointType.HINGE, pre_position=[0, 0, 300], axis=[1, 0, 0], t=[None])
    b.add_segment("Arm3", "Arm2", JointType.HARDYSPICER, pre_position=[0, 0, 300], t=[None, -0.3])
    for seg, z in (("Base", 0), ("Arm1", 150), ("Arm2", 150), ("Arm3", 100)):
        b.add_marker(f"{seg}_a", seg, (30, 0, z))
        b.add_marker(f"{seg}_b", seg, (-30, 20, z))
    odd = b.build()
    for scenario in SCENARIOS:
        sim = Simulator(odd, SimConfig(scenario=scenario, seed=2))
        q = sim.joint_states(np.arange(0, 30, 0.1))[0]
        assert np.all(q[:, odd.dof_locked] == odd.dof_lock_value[odd.dof_locked])
        free = ~odd.dof_locked
        free[:6] = False
        assert np.all(np.isfinite(q))
        if scenario == "rom":
            assert np.all(np.ptp(q[:, free], axis=0) > 0.05)  # every free DOF is swept
        f = sim.frame(100)
        assert f.points.shape == (odd.n_markers * len(sim.subject_names), 3)


def test_chain_model_without_known_names() -> None:
    sk = chain(JointType.BALL)
    for scenario in SCENARIOS:
        f = Simulator(sk, SimConfig(scenario=scenario, seed=1)).frame(500)
        assert np.all(np.isfinite(f.points))


def test_names_give_roles_and_sides() -> None:
    assert [name_side(n) for n in ("LFemur", "RightArm", "L_Toe", "left_knee", "Rknee", "Thorax", "LASI")] == [1, -1, 1, 1, 0, 0, 1]
    assert [name_role(n) for n in ("LeftUpLeg", "LeftLeg", "RTibia", "L_Foot", "LForeArm", "RHumerus", "Hips", "Widget")] == [
        "hip", "knee", "knee", "ankle", "elbow", "shoulder", "pelvis", "",
    ]


def test_fourier_series_reproduces_its_samples() -> None:
    u = np.arange(512) / 512
    x = np.stack([np.exp(np.cos(2 * np.pi * u) * 3), np.sin(6 * np.pi * u) + 0.5], axis=1)
    fs = FourierSeries.from_samples(x, 2.0)
    tol = 1e-4 * float(np.ptp(x))
    np.testing.assert_allclose(fs(u * 2.0), x, atol=tol)
    np.testing.assert_allclose(fs(u * 2.0 + 2.0 * 1000), x, atol=tol)  # periodic, far from zero
    assert fs.harmonics < 64


# ------------------------------------------------------------------------------ config


def test_config_reports_every_problem() -> None:
    with pytest.raises(ConfigError) as ei:
        SimConfig(scenario="dance", rate_hz=-1, occlusion=1.5, ghosts=-2, occlusion_mode="sometimes")
    text = str(ei.value)
    for key in ("sim.scenario", "sim.rate_hz", "sim.occlusion:", "sim.ghosts", "sim.occlusion_mode"):
        assert key in text
    assert len(ei.value.problems) == 5
    with pytest.raises(ConfigError):
        preset("nope")
    assert preset("target").frames == 10_000 and preset("target", seed=9).seed == 9
    assert set(PRESETS) >= {"target", "stress-occlusion", "stress-kicks", "stress-two", "boot"}


def test_a_sequence_of_named_models() -> None:
    sim = Simulator([("A", BODY), ("B", full_body("Other"))], SimConfig(scenario="neutral", subject_spacing_mm=1500.0))
    f = sim.frame(0)
    assert sim.subject_names == ("A", "B") and len(f.subjects) == 2
    d = np.linalg.norm(f.subjects[0].seg2world_t[0] - f.subjects[1].seg2world_t[0])
    assert 1400 < d < 1600
    with pytest.raises(ValueError):
        Simulator([("A", BODY), ("A", BODY)])


# ------------------------------------------------------------------------------ every model


def _real_models() -> list[str]:
    from tests.conftest import SHARED_DATA

    root = SHARED_DATA / "vst"
    return sorted(str(p.relative_to(SHARED_DATA)) for p in root.glob("*/*.vs[tk]")) if root.exists() else []


def _check_scenarios(sk: Skeleton) -> None:
    body = analyse_body(sk)
    for scenario in SCENARIOS:
        sim = Simulator(sk, SimConfig(scenario=scenario, seed=3, ghosts=2, occlusion=0.1))
        for i in (0, 97, 2 * BLOCK_FRAMES + 5):
            f = sim.frame(i)
            assert np.all(np.isfinite(f.points))
            assert f.points.shape[0] == int(sum(int(s.visible.sum()) for s in f.subjects)) + 2
            for st in f.subjects:
                if body.free_roots and sk.n_markers:
                    assert np.all(np.abs(st.markers[:, :2]) < np.array([4000.0, 3000.0]))
                    assert st.markers[:, 2].min() > -30.0 and st.markers[:, 2].max() < 2500.0


def test_every_scenario_runs_for_the_hand_built_body() -> None:
    _check_scenarios(BODY)


def test_every_scenario_runs_for_the_demo_model() -> None:
    demo = demo_skeleton()
    _check_scenarios(demo)
    body = analyse_body(demo)
    assert body.up[2] > 0.99 and body.leg_length_mm > 700


@pytest.mark.parametrize("rel", _real_models() or ["vst/(absent)"])
def test_every_scenario_runs_for_real_models(rel: str) -> None:
    from tests.conftest import shared_data
    from vststream.kinematics import compile as compile_model
    from vststream.template import load

    model = load(shared_data(rel))
    if not model.segments:
        pytest.skip(f"{rel}: an empty model")
    sk = compile_model(model)
    if sk.n_markers == 0:
        pytest.skip(f"{rel}: no segments or markers to simulate")
    _check_scenarios(sk)


def test_dropped_frames_are_skipped_by_iteration_but_computable() -> None:
    sim = Simulator(BODY, SimConfig(drop_frames=0.1, seed=5, frames=3000))
    got = [f.index for f in sim]
    assert 0.08 < 1 - len(got) / 3000 < 0.12
    missing = sorted(set(range(3000)) - set(got))
    assert all(not sim.delivered(i) for i in missing) and all(sim.delivered(i) for i in got[:50])
    assert sim.frame(missing[0]).index == missing[0]
    again = Simulator(BODY, SimConfig(drop_frames=0.1, seed=5, frames=3000))
    assert [f.index for f in again.frames(1000, 1200)] == [i for i in got if 1000 <= i < 1200]


def test_more_subjects_walk_in_pairs_inside_the_volume() -> None:
    sim = Simulator(BODY, SimConfig(scenario="walk", subjects=5, seed=2))
    t = np.arange(0, 30, 0.1)
    roots = np.array([forward(BODY, q).seg2world_t[:, 0] for q in sim.joint_states(t)])  # (5, T, 3)
    assert np.abs(roots[..., 0]).max() < 3500 and np.abs(roots[..., 1]).max() < 2500
    d = np.linalg.norm(roots[:, None, :, :2] - roots[None, :, :, :2], axis=3)
    off = ~np.eye(5, dtype=bool)
    assert d[off].min() > 700.0  # nobody walks through anybody


def test_a_ball_root_moves_in_place() -> None:
    b = SkeletonBuilder("Pendulum")
    b.add_segment("Top", None, JointType.BALL, pre_position=[0, 0, 1500])
    b.add_segment("Bob", "Top", JointType.HINGE, pre_position=[0, 0, -500], axis=[0, 1, 0])
    b.add_marker("T1", "Top", (50, 0, -100))
    b.add_marker("B1", "Bob", (0, 0, -100))
    sk = b.build()
    for scenario in SCENARIOS:
        sim = Simulator(sk, SimConfig(scenario=scenario, seed=1))
        q = sim.joint_states(np.arange(0, 20, 0.05))
        assert all(np.all(np.isfinite(x)) for x in q)
        assert np.allclose(forward(sk, q[0]).seg2world_t[:, 0], [0, 0, 1500])


def test_truth_json_is_one_line() -> None:
    from vststream.sim import truth_json

    f = Simulator(BODY, SimConfig(ghosts=1)).frame(0)
    line = truth_json(f)
    assert line.endswith(b"\n") and line.count(b"\n") == 1
    assert json.loads(line) == json.loads(json.dumps(truth_record(f)))


def test_more_points_than_a_frame_may_carry_is_a_config_error() -> None:
    b = SkeletonBuilder("Dense")
    b.add_segment("Root", None, JointType.FREE)
    for k in range(150):
        b.add_marker(f"M{k}", "Root", (k, 0, 0))
    with pytest.raises(ConfigError) as ei:
        Simulator(b.build(), SimConfig(subjects=16, ghosts=1000, ghosts_near=1000, scenario="neutral"))
    assert "MAX_POINTS" in str(ei.value)


def test_persistent_near_ghosts_follow_a_marker_then_move_on() -> None:
    cfg = SimConfig(scenario="walk", ghosts=0, ghosts_near=2, ghost_persist_ms=200.0, occlusion=0.2, noise_mm=0.5, seed=6, frames=960)
    sim = Simulator(BODY, cfg)
    hosts: list[list[int]] = [[], []]
    for f in sim:
        st = f.subjects[0]
        g = f.points[f.point_marker < 0]
        assert g.shape == (2, 3) and f.n_ghosts == 2
        d = np.linalg.norm(g[:, None, :] - st.markers[None], axis=2)  # no skin motion here
        for k in range(2):
            assert 10.0 - 1e-6 <= d[k].min() <= 30.0 + 1e-6
    # each ghost's host marker and its offset in the host segment's frame hold for an epoch
    occ = sim._persistent
    assert occ is not None
    t = np.arange(960) / 240.0
    seen = np.array([sim.frame(i).subjects[0].markers for i in range(960)])
    rs = np.array([sim.frame(i).subjects[0].seg2world_R for i in range(960)])[:, BODY.marker_segment]
    pos = occ(t, seen, rs)
    epochs = np.floor((t[:, None] + occ.phase_s[None]) / 0.2).astype(int)
    for k in range(2):
        for e in np.unique(epochs[:, k]):
            rows = np.flatnonzero(epochs[:, k] == e)
            m = int(np.argmin(np.linalg.norm(pos[rows[0], k] - seen[rows[0]], axis=1)))
            local = np.einsum("tji,tj->ti", rs[rows, m], pos[rows, k] - seen[rows, m])
            assert np.ptp(local, axis=0).max() < 1e-6
            hosts[k].append(m)
        assert len(set(hosts[k])) > 3  # it moves on to other markers
    # random access agrees
    other = Simulator(BODY, cfg)
    np.testing.assert_array_equal(other.frame(700).points, sim.frame(700).points)


def test_static_reflections_stay_put() -> None:
    sim = Simulator(BODY, SimConfig(reflections=3, ghosts=0, noise_mm=0.5, seed=2))
    first = np.sort(sim.frame(0).points[sim.frame(0).point_marker < 0], axis=0)
    later = np.sort(sim.frame(1000).points[sim.frame(1000).point_marker < 0], axis=0)
    assert first.shape == (3, 3)
    assert np.abs(first - later).max() < 5.0


def test_segments_no_marker_can_see_are_held_at_neutral() -> None:
    b = SkeletonBuilder("Tail")
    b.add_segment("Pelvis", None, JointType.FREE, mean=[0, 0, 0, 0, 0, 1000.0])
    b.add_segment("LFemur", "Pelvis", JointType.BALL, pre_position=[0, 90, -70])
    b.add_segment("LTibia", "LFemur", JointType.HINGE, pre_position=[0, 0, -400], axis=[0, 1, 0])
    b.add_segment("Tail", "Pelvis", JointType.BALL, pre_position=[-100, 0, 0])  # no markers
    for m, seg, p in (("A", "Pelvis", (50, 50, 0)), ("B", "Pelvis", (-50, -50, 0)), ("C", "LFemur", (0, 50, -200)),
                      ("D", "LTibia", (0, 50, -200)), ("E", "LTibia", (50, 0, -400))):
        b.add_marker(m, seg, p)
    sk = b.build()
    tail = slice(int(sk.dof_start[3]), int(sk.dof_start[3]) + 3)
    for scenario in SCENARIOS:
        q = Simulator(sk, SimConfig(scenario=scenario, seed=1)).joint_states(np.arange(0, 20, 0.1))[0]
        assert np.ptp(q[:, tail], axis=0).max() == 0.0
        assert np.ptp(q[:, int(sk.dof_start[1])]) > 0.0
