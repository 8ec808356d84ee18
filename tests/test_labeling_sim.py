"""Labeler + solver against simulator ground truth (short versions of the issue-4 scenarios).

The full-length runs (10 000 frames) and the stress figures are in benchmarks/bench_labeling.py.
Labeling figures are counted after the boot window (0.5 s at 240 Hz, its own test below).
"""

from __future__ import annotations

import numpy as np
import pytest

from vststream.frames import MarkerFrame
from vststream.kinematics import Skeleton, forward
from vststream.kinematics import compile as compile_model
from vststream.labeling.labeler import LabelerConfig
from vststream.labeling.processor import FrameProcessor
from vststream.labeling.score import SubjectScore, noise_floor_mm, wanted_points
from vststream.sim import SimConfig, Simulator, preset
from vststream.template import load_demo

BOOT_FRAMES = 120  # 0.5 s at 240 Hz


@pytest.fixture(scope="module")
def demo() -> Skeleton:
    return compile_model(load_demo())


def _run(skel: Skeleton, name: str, frames: int, seed: int = 1, **over: object) -> tuple[list[SubjectScore], FrameProcessor, float]:
    cfg = preset(name, frames=frames, seed=seed, **over)
    sim = Simulator(skel, cfg)
    first = sim.frame(0)
    proc = FrameProcessor([(n, skel) for n in first.subject_names], rate_hz=cfg.rate_hz)
    scores = [SubjectScore(n_segments=skel.n_segments, marker_segment=skel.marker_segment, loss_frames=24)
              for _ in first.subject_names]
    n_vis = 0.0
    n_pose = 0
    perm = list(range(len(scores)))
    for i in range(frames):
        f = sim.frame(i)
        pf = proc.process(f.to_marker_frame())
        labs = proc.last_labels
        used = np.concatenate([lab[lab >= 0] for lab in labs])
        assert used.size == np.unique(used).size, f"frame {i}: a point was claimed twice"
        if i < BOOT_FRAMES:
            continue
        if i == BOOT_FRAMES:
            # the same model twice: which body a subject booted on is arbitrary; fix it once here
            perm = []
            for lab in labs:
                owners = f.point_subject[lab[lab >= 0]]
                owners = owners[owners >= 0]
                perm.append(int(np.bincount(owners).argmax()) if owners.size else len(perm))
        for k, sc in enumerate(scores):
            sc.add_labels(labs[k], wanted_points(f.point_subject, f.point_marker, perm[k], skel.n_markers))
            tr = f.subjects[perm[k]]
            sp = pf.subjects[k]
            model = forward(skel, sp.q).markers[0]
            sc.add_pose(model[tr.visible], tr.markers[tr.visible], sp.seg2world_R, tr.seg2world_R)
            n_vis += float(tr.visible.sum())
            n_pose += 1
    return scores, proc, noise_floor_mm(cfg.noise_mm, skel.n_dof, n_vis / max(n_pose, 1))


def test_target_walk(demo: Skeleton) -> None:
    """1 mm noise, 10 % bursty occlusion, 5 ghosts/frame (2 near markers), walking, 240 Hz."""
    (sc,), proc, floor = _run(demo, "target", 1500)
    s = sc.summary()
    assert s["unrecovered"] == 0
    assert s["orient_mean_deg"] <= 1.0
    assert s["wrong_pct"] <= 0.05, s
    assert s["correct_pct"] >= 99.9, s
    assert s["marker_rms_mm"] <= 1.3 * floor, (s, floor)
    assert proc.stats["errors"] == 0


def test_boot_anywhere_any_heading(demo: Skeleton) -> None:
    """The boot preset: standing near neutral anywhere, any heading: labeled within 0.5 s."""
    for seed in (1, 2, 3, 4):
        cfg = preset("boot", seed=seed)
        sim = Simulator(demo, cfg)
        proc = FrameProcessor([("S", demo)], rate_hz=cfg.rate_hz)
        first = None
        for i in range(BOOT_FRAMES):
            f = sim.frame(i)
            proc.process(f.to_marker_frame())
            want = wanted_points(f.point_subject, f.point_marker, 0, demo.n_markers)
            got = proc.last_labels[0]
            vis = want >= 0
            if np.sum(vis & (got == want)) >= 0.95 * vis.sum() and np.sum(vis & (got >= 0) & (got != want)) == 0:
                first = i
                break
        assert first is not None, f"seed {seed}: not labeled within 0.5 s"


def test_reinitialisation_after_disappearing(demo: Skeleton) -> None:
    """The subject leaves (no points for 1 s), comes back elsewhere in its walk: re-initialised."""
    cfg = preset("target", frames=1400, seed=5)
    sim = Simulator(demo, cfg)
    proc = FrameProcessor([("S", demo)], rate_hz=cfg.rate_hz)
    gone = range(300, 540)
    back_at = None
    for i in range(1400):
        f = sim.frame(i)
        mf = f.to_marker_frame()
        if i in gone:
            mf = MarkerFrame(points=mf.points[f.point_subject < 0], frame=mf.frame, t_capture_us=mf.t_capture_us)
        pf = proc.process(mf)
        if i in gone:
            assert np.isfinite(pf.subjects[0].seg2world_t).all()
            continue
        if i > gone[-1] and back_at is None:
            want = wanted_points(f.point_subject, f.point_marker, 0, demo.n_markers)
            got = proc.last_labels[0]
            vis = want >= 0
            if np.sum(vis & (got == want)) >= 0.9 * vis.sum():
                back_at = i
    assert proc.stats["reinits"] >= 1
    assert back_at is not None and back_at - gone[-1] <= BOOT_FRAMES, back_at


def test_a_segment_a_search_relabels_is_predicted_where_it_was_found(demo: Skeleton) -> None:
    """When a search or an audit relabels a segment, its pose jumps from where wrong or missing
    labels held it to where its markers are: no motion of the body, so no velocity to extrapolate.
    Extrapolated, the jump threw the next frame's prediction as far again, the segment was lost
    once more, and so on (the stress-two walk's seed 1 at 10 000 frames: a forearm's wrist pair
    swapped over and over for 90 frames). On each frame after a search found something, every
    marker that frame labeled right is predicted within 25 mm of its next point (a fast limb moves
    ~10 mm a frame at 240 Hz). With the jump extrapolated, 9 of the 48 such frames of this walk
    had predictions 30-201 mm off."""
    cfg = preset("stress-occlusion", frames=1000, seed=1)
    sim = Simulator(demo, cfg)
    proc = FrameProcessor([("S", demo)], rate_hz=cfg.rate_hz)
    track = proc._labeler.tracks[0]
    counters = ("segment_searches_found", "audit_relabels")
    right: np.ndarray | None = None
    worst: list[tuple[float, int]] = []
    for i in range(1000):
        f = sim.frame(i)
        if right is not None:
            pred = track.predictor.predict(1).markers
            want = wanted_points(f.point_subject, f.point_marker, 0, demo.n_markers)
            seen = right & (want >= 0)
            if seen.any():
                worst.append((float(np.linalg.norm(pred[seen] - f.points[want[seen]], axis=1).max()), i))
        before = [proc.stats[k] for k in counters]
        proc.process(f.to_marker_frame())
        right = None
        if i >= BOOT_FRAMES and [proc.stats[k] for k in counters] != before:
            want = wanted_points(f.point_subject, f.point_marker, 0, demo.n_markers)
            right = (proc.last_labels[0] == want) & (want >= 0)
    assert len(worst) >= 20  # searches found something on that many frames
    far = [(round(e, 1), i) for e, i in worst if e > 25.0]
    assert far == [], far


def _wrong_or_missed(skel: Skeleton, frames: range, config: LabelerConfig) -> tuple[dict[int, int], FrameProcessor]:
    """The target walk (seed 1) up to the end of ``frames``: visible markers unlabeled or labeled
    wrong on each frame of ``frames`` that has any."""
    cfg = preset("target", frames=frames.stop, seed=1)
    sim = Simulator(skel, cfg)
    proc = FrameProcessor([("S", skel)], rate_hz=cfg.rate_hz, config=config)
    bad: dict[int, int] = {}
    for i in range(frames.stop):
        f = sim.frame(i)
        proc.process(f.to_marker_frame())
        if i in frames:
            want = wanted_points(f.point_subject, f.point_marker, 0, skel.n_markers)
            n = int(np.count_nonzero((proc.last_labels[0] != want) & (want >= 0)))
            if n:
                bad[i] = n
    return bad, proc


def test_a_root_match_on_ghosts_is_undone(demo: Skeleton) -> None:
    """The target walk, seed 1, frame 5 111: LPSI alone of the pelvis in view, labeled right. The
    root audit (``root_single_label_match``) found two ghosts and LPSI's point in the shape of the
    pelvis near its prediction and took them; fit 2 was then 55 mm off, and 27 labels were dropped
    on that frame. When fit 2 after such a match leaves residuals over the rejection limit and the
    fit with the one label back leaves fewer, the label is put back (``root_match_undo``)."""
    window = range(5105, 5125)
    bad, proc = _wrong_or_missed(demo, window, LabelerConfig())
    assert proc.stats["root_matches_undone"] >= 1
    assert bad == {}, bad
    bad, proc = _wrong_or_missed(demo, window, LabelerConfig(root_match_undo=False))
    assert proc.stats["root_matches_undone"] == 0
    assert max(bad.values(), default=0) >= 20, bad  # the episode: without the undo, it is back


def _frames_missing(skel: Skeleton, cfg: SimConfig, watch: list[int], start: int,
                    config: LabelerConfig) -> tuple[int, FrameProcessor]:
    """Frames from ``start`` to the end of ``cfg``'s take on which a marker of ``watch`` (each in
    view there) is unlabeled or labeled wrong."""
    assert cfg.frames is not None
    sim = Simulator(skel, cfg)
    proc = FrameProcessor([("S", skel)], rate_hz=cfg.rate_hz, config=config)
    n = 0
    for i in range(cfg.frames):
        f = sim.frame(i)
        proc.process(f.to_marker_frame())
        if i >= start:
            want = wanted_points(f.point_subject, f.point_marker, 0, skel.n_markers)[watch]
            assert (want >= 0).all(), f"frame {i}: a watched marker is hidden"
            n += int((proc.last_labels[0][watch] != want).any())
    assert proc.stats["errors"] == 0
    return n, proc


def test_a_foot_under_a_hidden_shank_and_a_hinge_knee_is_found_about_the_knee(demo: Skeleton) -> None:
    """30 % occlusion, seed 1: LHEE and LTOE come back at frame 846 while LTIB and LANK stay hidden
    to frame 884. The demo's knee is a Hinge, its tibia held while the real one swings: the held
    foot was 156-386 mm from its points, and both missed on 39 frames. The foot search about the
    knee (``limbs.find_foot``, the ankle on the hinge's circle) finds them once the thigh is
    labeled again (frame 850)."""
    cfg = preset("stress-occlusion", frames=885, seed=1)
    names = list(demo.marker_names)
    foot = [names.index("LHEE"), names.index("LTOE")]
    missed = {on: _frames_missing(demo, cfg, foot, 846, LabelerConfig(foot_search=on))[0] for on in (True, False)}
    assert missed[True] <= 5, missed  # frames 846-850: the thigh hidden as well, nothing to search from
    assert missed[False] >= 30, missed


def test_a_hinged_shank_is_found_by_its_one_marker_in_view(demo: Skeleton) -> None:
    """30 % occlusion, seed 3, frames 285-308: of the left tibia only LTIB is in view (LANK hidden),
    its thigh labeled. The group search about the knee needs two markers, and the held tibia put
    LTIB 23-32 mm from its point, outside the gates: missed on 24 frames, and LTOE below it too.
    LTIB runs on a circle about the knee's axis; its point, the one free point on that circle,
    is found (``LabelerConfig.ring_search``) and the foot follows."""
    cfg = preset("stress-occlusion", frames=309, seed=3)
    tib = [list(demo.marker_names).index("LTIB")]
    missed = {}
    for on in (True, False):
        missed[on], proc = _frames_missing(demo, cfg, tib, 285, LabelerConfig(ring_search=on))
        assert (proc.stats["ring_searches_found"] > 0) == on
    assert missed == {True: 0, False: 24}, missed


def test_two_subjects_close_together(demo: Skeleton) -> None:
    """Same model twice, 1 m apart, walking side by side: no point claimed twice (checked every
    frame in _run), both tracked, losses recovered."""
    scores, proc, _ = _run(demo, "stress-two", 800)
    assert proc.stats["subjects_tracking"] == 2
    for sc in scores:
        s = sc.summary()
        assert s["correct_pct"] >= 95.0, s
        assert s["unrecovered"] == 0, s


def test_ids_from_the_simulator_with_wrong_ones(demo: Skeleton) -> None:
    """Points with ids (a labeled replay): gated, a wrong id is caught and the point relabeled."""
    cfg = preset("target", frames=400, seed=2, ghosts=0, ghosts_near=0)
    sim = Simulator(demo, cfg)
    proc = FrameProcessor([("S", demo)], rate_hz=cfg.rate_hz)
    names = demo.marker_names
    la, ra = names.index("LASI"), names.index("RASI")
    for i in range(400):
        f = sim.frame(i)
        ids = np.where(f.point_marker >= 0, f.point_marker, 0xFFFF).astype(np.int64)
        if i >= 200:  # the source swaps two ids from here on
            ids = np.where(ids == la, -1, ids)
            ids = np.where(ids == ra, la, ids)
            ids = np.where(ids == -1, ra, ids)
        mf = MarkerFrame(points=f.points, ids=ids, labels=names, frame=f.frame, t_capture_us=f.t_capture_us)
        proc.process(mf)
        if i >= 210:
            want = wanted_points(f.point_subject, f.point_marker, 0, demo.n_markers)
            got = proc.last_labels[0]
            for m in (la, ra):
                if want[m] >= 0:
                    assert got[m] == want[m], f"frame {i}: {names[m]} keeps a wrong id"
    assert proc.stats["wrong_ids"] > 0
