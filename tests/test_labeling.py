"""Labeler stages: gated assignment, boot from nothing, re-acquisition, ids, bad input.

Ground truth comes from forward kinematics of known joint states (these tests do not need the
simulator; the scenario tests against ``vststream.sim`` are in test_labeling_sim.py).
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.skeletons import full_body
from vststream.frames import MarkerFrame
from vststream.kinematics import Skeleton, forward
from vststream.labeling.assign import assign, kabsch
from vststream.labeling.boot import _rot_about, boot, move_root, warm_boot
from vststream.labeling.processor import FrameProcessor, default_solver_factory
from vststream.labeling.reacquire import search_segment


def _demo() -> Skeleton:
    from vststream.kinematics import compile as compile_model
    from vststream.template import load_demo

    return compile_model(load_demo())


@pytest.fixture(scope="module", params=["full_body", "demo"])
def skel(request: pytest.FixtureRequest) -> Skeleton:
    return full_body() if request.param == "full_body" else _demo()


def _placed(skel: Skeleton, rng: np.random.Generator, jitter: float = 0.05) -> np.ndarray:
    q = skel.zero_state() + rng.normal(0.0, jitter, skel.n_dof)
    q[skel.dof_locked] = skel.dof_lock_value[skel.dof_locked]
    heading = rng.uniform(0.0, 2.0 * np.pi)
    where = np.r_[rng.uniform(-3000.0, 3000.0, 2), 0.0]
    return move_root(skel, q, _rot_about(2, heading), where)


def _cloud(
    skel: Skeleton, q: np.ndarray, rng: np.random.Generator, *, noise: float = 1.0, occl: float = 0.1, ghosts: int = 5
) -> tuple[np.ndarray, np.ndarray]:
    x = forward(skel, q).markers[0]
    vis = rng.random(skel.n_markers) >= occl
    pts = [x[vis] + rng.normal(0.0, noise, (int(vis.sum()), 3)), rng.uniform([-4000, -3000, 0], [4000, 3000, 2000], (ghosts, 3))]
    truth = np.concatenate([np.flatnonzero(vis), np.full(ghosts, -1)])
    p = np.vstack(pts)
    perm = rng.permutation(p.shape[0])
    return p[perm], truth[perm]


# -- assignment ------------------------------------------------------------------------------


def test_assign_missing_and_ghost_options() -> None:
    rng = np.random.default_rng(1)
    pred = rng.uniform(0, 1000, (20, 3))
    pts = pred[:15] + rng.normal(0, 1.0, (15, 3))  # markers 15..19 unseen
    pts = np.vstack([pts, pred[16] + [40.0, 0, 0], rng.uniform(0, 1000, (5, 3)) + 5000.0])  # a ghost near 16, far ghosts
    a = assign(pred, np.full(20, 2.0), pts)
    assert (a.col[:15] == np.arange(15)).all()
    assert (a.col[15:] == -1).all()  # missing beats a point outside the gate
    taken = a.col[a.col >= 0]
    assert len(set(taken.tolist())) == taken.size


def test_assign_numba_equals_numpy_and_big_clouds() -> None:
    rng = np.random.default_rng(2)
    pred = rng.uniform(0, 2000, (40, 3))
    pts = np.vstack([pred + rng.normal(0, 2.0, (40, 3)), rng.uniform(0, 2000, (400, 3))])
    sig = rng.uniform(2.0, 10.0, 40)
    a = assign(pred, sig, pts)
    b = assign(pred, sig, pts, backend="numpy")
    assert np.array_equal(a.col, b.col)
    assert np.array_equal(a.ambiguous, b.ambiguous)
    avail = np.ones(pts.shape[0], dtype=bool)
    avail[:10] = False
    c = assign(pred, sig, pts, available=avail)
    assert not np.isin(c.col, np.arange(10)).any()


def test_assign_flags_ambiguity() -> None:
    pred = np.array([[0.0, 0, 0], [500.0, 0, 0]])
    pts = np.array([[0.5, 0, 0], [3.0, 0, 0], [500.0, 0, 0]])
    a = assign(pred, np.full(2, 3.0), pts, ratio=4.0, floor=1.0)
    assert a.col[0] == 0 and a.ambiguous[0]
    assert a.col[1] == 2 and not a.ambiguous[1]


def test_kabsch_recovers_rigid_motion() -> None:
    rng = np.random.default_rng(3)
    src = rng.normal(0, 300, (10, 3))
    rot = _rot_about(2, 1.1) @ _rot_about(0, 0.2)
    dst = src @ rot.T + [10.0, -20.0, 30.0]
    r, t = kabsch(src, dst)
    assert np.allclose(r, rot, atol=1e-9) and np.allclose(t, [10, -20, 30], atol=1e-6)
    r2, _ = kabsch(src, src @ _rot_about(2, 0.7).T, yaw_only=True)
    assert np.allclose(r2, _rot_about(2, 0.7), atol=1e-9)


# -- boot ------------------------------------------------------------------------------------


def test_boot_any_heading_anywhere(skel: Skeleton) -> None:
    rng = np.random.default_rng(4)
    solver = default_solver_factory(skel)
    correct = visible = wrong = 0
    for _ in range(8):
        q = _placed(skel, rng)
        pts, truth = _cloud(skel, q, rng)
        res = boot(skel, solver, pts)
        assert res is not None
        lab = res.labels
        ok = lab >= 0
        correct += int(np.sum(truth[lab[ok]] == np.flatnonzero(ok)))
        wrong += int(np.sum(truth[lab[ok]] != np.flatnonzero(ok)))
        visible += int(np.sum(truth >= 0))
    assert correct / visible >= 0.97
    assert wrong / visible <= 0.01


def test_boot_needs_enough_points(skel: Skeleton) -> None:
    solver = default_solver_factory(skel)
    rng = np.random.default_rng(5)
    assert boot(skel, solver, rng.uniform(0, 1000, (3, 3))) is None
    assert boot(skel, solver, np.zeros((0, 3))) is None


def test_warm_boot_finds_a_subject_moved_and_turned_from_its_last_pose(skel: Skeleton) -> None:
    """The last pose, 350 mm and 25° from where the subject is now, every joint ~3° off: found within
    reach; out of reach, nothing. The warm boot is the full boot's ICP without its cluster search,
    and it leaves the errors tracking's searches and audits are there to mend (a wrist marker one
    off, a heel on the ankle's point): here 5 of 6 found on the test body and 6 of 6 on the demo,
    96 % and 95 % of the visible markers right, 1.1 % and 1.9 % wrong (the full boot: 97-100 %)."""
    rng = np.random.default_rng(8)
    solver = default_solver_factory(skel)
    correct = visible = wrong = found = 0
    for _ in range(6):
        q_last = _placed(skel, rng)
        q_now = q_last + rng.normal(0.0, 0.05, skel.n_dof)
        q_now[skel.dof_locked] = skel.dof_lock_value[skel.dof_locked]
        step = rng.normal(0.0, 1.0, 2)
        step = np.r_[350.0 * step / np.linalg.norm(step), 0.0]
        centre = forward(skel, q_now).markers[0].mean(axis=0)
        turn = _rot_about(2, np.radians(25.0))
        q_now = move_root(skel, q_now, turn, centre - turn @ centre + step)
        pts, truth = _cloud(skel, q_now, rng)
        far = pts + np.array([2000.0, 0.0, 0.0])  # the subject 2 m further than it can have gone
        assert warm_boot(skel, solver, far, q_last, reach_mm=500.0) is None
        res = warm_boot(skel, solver, pts, q_last, reach_mm=500.0)
        if res is None:
            continue
        found += 1
        lab = res.labels
        ok = lab >= 0
        correct += int(np.sum(truth[lab[ok]] == np.flatnonzero(ok)))
        wrong += int(np.sum(truth[lab[ok]] != np.flatnonzero(ok)))
        visible += int(np.sum(truth >= 0))
    assert found >= 5
    assert correct / visible >= 0.93
    assert wrong / visible <= 0.03


def test_processor_boots_within_half_a_second(skel: Skeleton) -> None:
    rng = np.random.default_rng(6)
    for trial in range(3):
        proc = FrameProcessor([("S", skel)], rate_hz=240)
        q = _placed(skel, rng)
        first = None
        for i in range(120):
            pts, truth = _cloud(skel, q, rng)
            pf = proc.process(MarkerFrame.create(pts, frame=i))
            sp = pf.subjects[0]
            lab = _labels_of(sp.markers, pts)
            seen = truth[truth >= 0]
            good = np.sum(truth[lab[lab >= 0]] == np.flatnonzero(lab >= 0))
            if good >= 0.9 * seen.size:
                first = i
                break
        assert first is not None, f"trial {trial}: not labeled within 0.5 s at 240 Hz"
    assert proc.stats["boots"] >= 1


def _labels_of(markers: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Point index of each labeled marker position (exact copy of a point), -1 unlabeled."""
    eq = np.all(markers[:, None, :] == pts[None, :, :], axis=2)
    has = eq.any(axis=1)
    return np.where(has, eq.argmax(axis=1), -1)


# -- segment search --------------------------------------------------------------------------


def test_search_segment_finds_turned_segment() -> None:
    rng = np.random.default_rng(7)
    centre = np.array([100.0, 200.0, 300.0])
    local = np.array([[0.0, 40, -150], [-30, 40, -280], [20, -30, -280]])
    pred = centre + local
    turned = centre + local @ _rot_about(1, 0.9).T  # the segment swung 50 degrees away from its prediction
    pts = np.vstack([turned + rng.normal(0, 1.0, (3, 3)), rng.uniform(-1000, 1000, (6, 3))])
    avail = np.ones(pts.shape[0], dtype=bool)
    found = search_segment(centre, pred, pts, avail, tol_mm=8.0)
    assert found is not None and list(found) == [0, 1, 2]
    avail[1] = False  # a point claimed elsewhere is never taken
    found = search_segment(centre, pred, pts, avail, tol_mm=8.0)
    assert found is None or 1 not in found.tolist()


def test_search_segment_takes_a_swap_pairs_points_when_only_their_order_is_in_doubt() -> None:
    """A forearm's wrist pair (RoboSM's LWRA, LWRB: symmetric about the forearm's axis) seen with
    the forearm predicted turned a quarter round: both orders of the pair keep every distance and
    the prediction does not tell them apart. Without the pair known as a swap pair the search is
    ambiguous (None); with it the points are taken (the order is the fit's to decide: tie_at).
    A third labeling as near (a ghost on the shell, at the pair's distance from one of them) keeps
    it ambiguous."""
    from vststream.geometry.rotations import helical_to_matrix
    from vststream.labeling.reacquire import search_segment_ordered

    rng = np.random.default_rng(3)
    centre = np.array([-1500.0, -1500.0, 1050.0])
    local = np.array([[37.4, 30.0, -264.3], [-37.4, 30.0, -264.3]])
    pred = centre + local @ _rot_about(2, np.pi / 2).T  # turned a quarter round the forearm
    pts = np.vstack([centre + local + rng.normal(0, 0.5, (2, 3)), rng.uniform(-3000, 3000, (5, 3))])
    avail = np.ones(pts.shape[0], dtype=bool)
    pair = np.array([1, 0])
    assert search_segment(centre, pred, pts, avail, tol_mm=8.0) is None
    for backend in ("numba", "numpy"):
        found, tie = search_segment_ordered(centre, pred, pts, avail, tol_mm=8.0, partner=pair, backend=backend)
        assert found is not None and sorted(found.tolist()) == [0, 1] and tie == 0
        # a ghost where WRB would be with the forearm turned half a radian about the WRA direction
        ghost = centre + helical_to_matrix(local[0] / np.linalg.norm(local[0]) * 0.5) @ local[1]
        pts2 = np.vstack([pts, ghost])
        assert search_segment_ordered(centre, pred, pts2, np.ones(pts2.shape[0], dtype=bool), tol_mm=8.0,
                                      partner=pair, backend=backend) == (None, -1)


# -- ids -------------------------------------------------------------------------------------


def test_ids_skip_assignment_and_wrong_ids_are_caught() -> None:
    skel = full_body()
    rng = np.random.default_rng(8)
    q = _placed(skel, rng, jitter=0.02)
    proc = FrameProcessor([("S", skel)], rate_hz=240)
    names = (*skel.marker_names, "ghost")
    for i in range(40):
        x = forward(skel, q).markers[0] + rng.normal(0, 1.0, (skel.n_markers, 3))
        ids = np.arange(skel.n_markers)
        if i >= 20:
            ids = ids.copy()
            ids[[0, 20]] = ids[[20, 0]]  # LASI and a thigh marker swapped by the source
        pf = proc.process(MarkerFrame.create(x, ids=ids, labels=names, frame=i))
        sp = pf.subjects[0]
        if i >= 21:
            lab = _labels_of(sp.markers, x)
            assert lab[0] == 0 and lab[20] == 20, "a wrong id must be re-labeled to the right marker"
    assert proc.stats["wrong_ids"] >= 2


# -- bad input -------------------------------------------------------------------------------


def test_bad_frames_never_raise() -> None:
    skel = full_body()
    rng = np.random.default_rng(9)
    proc = FrameProcessor([("A", skel), ("B", skel)], rate_hz=240)
    q = _placed(skel, rng)
    good, _ = _cloud(skel, q, rng)
    frames = [
        np.zeros((0, 3)),
        rng.uniform(-5000, 5000, (4000, 3)),
        np.full((5, 3), 1e12),
        np.vstack([good, good]),  # every point twice
        np.vstack([good, [[np.nan, 0, 0]], [[1e12, 1e12, 1e12]]]),
        np.zeros((50, 3)),
    ]
    for i, pts in enumerate(frames * 2):
        f = MarkerFrame(points=np.asarray(pts, dtype=np.float64), frame=i)
        pf = proc.process(f)
        assert len(pf.subjects) == 2
        for sp in pf.subjects:
            assert np.isfinite(sp.seg2world_R).all() and np.isfinite(sp.seg2world_t).all()
            assert 0.0 <= sp.quality <= 1.0
        claimed = sum(int(np.isfinite(sp.markers).all(axis=1).sum()) for sp in pf.subjects)
        assert claimed + pf.unlabeled.shape[0] <= max(pts.shape[0], 0) + 0
        assert "label" in pf.latency_us and "solve" in pf.latency_us
    # a good frame after the garbage still labels
    for i in range(60):
        pts, truth = _cloud(skel, q, rng, ghosts=0)
        pf = proc.process(MarkerFrame.create(pts, frame=100 + i))
    n_lab = max(int(np.isfinite(sp.markers).all(axis=1).sum()) for sp in pf.subjects)
    assert n_lab >= 0.8 * int((truth >= 0).sum())


def test_replace_subject_and_skeletons() -> None:
    skel = full_body()
    proc = FrameProcessor([("A", skel), ("B", skel)])
    assert [n for n, _ in proc.skeletons] == ["A", "B"]
    proc.replace_subject("B", _demo())
    assert proc.skeletons[1][1].n_markers == _demo().n_markers
    with pytest.raises(KeyError):
        proc.replace_subject("C", skel)
    with pytest.raises(ValueError):
        FrameProcessor([("A", skel), ("A", skel)])


def test_subject_stats_count_each_subject_on_its_own() -> None:
    """Two subjects, one in view: its boot, its gap boot after 0.2 s of frames dropped and its quality are
    its own; the absent one has none and is not tracked; per event, the subjects' counts add up to
    the labeler's (what the daemon's ``vststream_subject_*`` metrics show)."""
    from vststream.labeling.labeler import SUBJECT_EVENTS

    demo = _demo()
    rng = np.random.default_rng(3)
    proc = FrameProcessor([("B", full_body()), ("A", demo)], rate_hz=240)  # the absent one first
    assert {n: r["quality"] for n, r in proc.subject_stats().items()} == {"B": 0.0, "A": 0.0}
    q = _placed(demo, rng)
    i = 0
    for _ in range(60):
        proc.process(MarkerFrame.create(_cloud(demo, q, rng, ghosts=2)[0], frame=i))
        i += 1
    st = proc.subject_stats()
    assert st["A"]["tracking"] == 1 and st["A"]["boots"] == 1 and st["A"]["quality"] > 0.5
    assert st["B"]["tracking"] == 0 and st["B"]["boots"] == 0 and st["B"]["quality"] == 0.0
    assert st["A"]["gap_boots"] == 0
    i += 48  # 0.2 s of frames the stream dropped
    for _ in range(10):
        proc.process(MarkerFrame.create(_cloud(demo, q, rng, ghosts=2)[0], frame=i))
        i += 1
    st = proc.subject_stats()
    assert st["A"]["gap_boots"] == 1 and st["A"]["gap_boots_found"] == 1 and st["A"]["tracking"] == 1
    assert st["B"]["gap_boots"] == 0 and st["B"]["boots"] == 0
    assert set(SUBJECT_EVENTS) | {"tracking", "quality"} == set(st["A"]) == set(st["B"])
    for key in SUBJECT_EVENTS:
        assert st["A"][key] + st["B"][key] == proc.stats[key], key
    # a new model for A (calibration): it boots again, its counts go on from where they were
    proc.replace_subject("A", demo)
    after = proc.subject_stats()["A"]
    assert after["boots"] == 1 and after["gap_boots"] == 1 and after["tracking"] == 0
