"""Issue 4 "zero unrecovered losses": a clean cloud (every marker visible, no ghosts) is fully
labeled once the boot window is over, whatever the boot got wrong.

Regression: ``emit.py --record take.vstm --occlusion 0 --ghosts 0 --fast`` (seed 1) booted with
LHEE on LANK's point; the heel fitted its chain to ~1 mm and was never rejected, and the shank
group (LTIB, LANK) could never be found again because its search needs two markers and LANK's
point was held. LTIB, LANK, LTOE stayed unlabeled for the whole take. The same happened to the
wrists (a finger marker on a wrist marker's point, two wrist markers swapped) on other seeds.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from tests.test_sources_contract import emit
from vststream.frames import MarkerFrame
from vststream.kinematics import compile as compile_model
from vststream.kinematics.tree import Skeleton
from vststream.labeling.labeler import LabelerConfig
from vststream.labeling.processor import FrameProcessor
from vststream.labeling.score import wanted_points
from vststream.sim import SimConfig, Simulator
from vststream.template import load_demo
from vststream.wire import recording, vstm

RATE_HZ = 240.0
#: the boot window (0.5 s): after it every visible marker is labeled, and labeled right
SETTLE_FRAMES = 120


@pytest.fixture(scope="module")
def demo() -> Skeleton:
    return compile_model(load_demo())


def _bad_frames(skel: Skeleton, labels: list[np.ndarray], sim: Simulator) -> dict[str, int]:
    """Frames (after the boot window) in which each marker was unlabeled or labeled wrong."""
    names = list(skel.marker_names)
    bad: dict[str, int] = {}
    for i, lab in enumerate(labels):
        if i < SETTLE_FRAMES:
            continue
        f = sim.frame(i)
        want = wanted_points(f.point_subject, f.point_marker, 0, skel.n_markers)
        for m in np.flatnonzero(lab != want):
            bad[names[int(m)]] = bad.get(names[int(m)], 0) + 1
    return bad


def test_clean_recorded_walk_seed_1_is_fully_labeled_after_the_boot(tmp_path: Path, demo: Skeleton) -> None:
    """The QA recording itself (emit.py's defaults, seed 1), read back and run through FrameProcessor."""
    take = tmp_path / "w2.vstm"
    argv = ["--record", str(take), "--frames", "480", "--occlusion", "0", "--ghosts", "0", "--fast"]
    assert emit.main(argv) == 0
    cfg = emit.sim_config(emit.build_parser().parse_args(argv))
    assert cfg.seed == 1 and cfg.occlusion == 0 and cfg.ghosts == 0
    sim = Simulator(demo, cfg)
    proc = FrameProcessor([("Demo", demo)], rate_hz=RATE_HZ)
    labels: list[np.ndarray] = []
    for msg in recording.iter_recording(take):
        d = vstm.decode(msg)
        assert isinstance(d, vstm.Decoded)
        f = sim.frame(len(labels))
        assert d.frame == f.frame and d.points.shape == f.points.shape  # the recording is the simulator's walk
        proc.process(MarkerFrame(points=d.points, frame=d.frame, t_capture_us=d.t_capture_us))
        labels.append(proc.last_labels[0].copy())
    assert len(labels) == 480
    assert _bad_frames(demo, labels, sim) == {}
    assert proc.stats["errors"] == 0


@pytest.mark.parametrize("seed", [2, 3, 4, 5, 6, 7, 8, 9, 11])
def test_clean_walk_is_fully_labeled_after_the_boot_for_other_seeds(demo: Skeleton, seed: int) -> None:
    cfg = SimConfig(scenario="walk", rate_hz=RATE_HZ, noise_mm=1.0, occlusion=0.0, ghosts=0, seed=seed)
    sim = Simulator(demo, cfg)
    proc = FrameProcessor([("Demo", demo)], rate_hz=RATE_HZ)
    labels: list[np.ndarray] = []
    for i in range(360):
        f = sim.frame(i)
        assert f.n_ghosts == 0 and bool(f.subjects[0].visible.all())  # a clean cloud
        proc.process(f.to_marker_frame())
        labels.append(proc.last_labels[0].copy())
    assert _bad_frames(demo, labels, sim) == {}


def test_a_pelvis_lost_under_a_free_thorax_is_found_again(real_robo: Skeleton) -> None:
    """RoboSM (a PiG subject file: Thorax and Head joined to the Pelvis by Free joints) walking,
    its pelvis and legs hidden for 0.5 s. The thorax does not place a Free-jointed parent, so the
    fit let the pelvis drift, and the pelvis and legs were never found again: 17 of 35 markers
    labeled to the end (seen in the daemon on a slow machine, after frames dropped during the
    boot). A root left unplaced for ``root_lost_reinit_s`` now re-initialises the subject."""
    skel = real_robo
    sim = Simulator([("RoboSM", skel)], SimConfig(scenario="walk", rate_hz=RATE_HZ, noise_mm=1.0, occlusion=0.0,
                                                  ghosts=0, seed=2))
    low = [i for i, n in enumerate(skel.segment_names) if n == "Pelvis" or any(k in n for k in ("Femur", "Tibia", "Foot"))]
    hidden = np.flatnonzero(np.isin(skel.marker_segment, low))
    proc = FrameProcessor([("RoboSM", skel)], rate_hz=RATE_HZ)
    a, b, n = 600, 720, 1440
    labels: list[np.ndarray] = []
    for i in range(n):
        f = sim.frame(i)
        mf = f.to_marker_frame()
        if a <= i < b:
            keep = ~np.isin(f.point_marker, hidden)
            mf = MarkerFrame.create(mf.points[keep], frame=mf.frame, t_capture_us=mf.t_capture_us)
        proc.process(mf)
        labels.append(proc.last_labels[0].copy())
    assert proc.stats["root_reinits"] == 1
    # 0.5 s after the re-initialisation (1 s after the pelvis went), every marker is right again
    names = list(skel.marker_names)
    bad: dict[str, int] = {}
    for i in range(b + 240 + 120, n):
        f = sim.frame(i)
        want = wanted_points(f.point_subject, f.point_marker, 0, skel.n_markers)
        for m in np.flatnonzero(labels[i] != want):
            bad[names[int(m)]] = bad.get(names[int(m)], 0) + 1
    assert bad == {}, bad
    assert proc.stats["errors"] == 0


@pytest.fixture(scope="module")
def real_robo() -> Skeleton:
    from tests.conftest import shared_data
    from vststream.template import load

    return compile_model(load(shared_data("vst/cadop-pyCGM/RoboSM.vsk")))


#: The gap handling of 2026-12-24 and before: poses held after a gap of more than 8 frames, no warm
#: boot, and an unseen pelvis held still (``root_velocity``). The streams of the rule tests below
#: reached their wrong states through it; the gap handling of today no longer gets there
#: (``bench_recovery.py``: no re-initialisation in 40 seeds). With only ``root_velocity`` on, seed
#: 0's stream ends in another wrong state, which no rule undoes: RASI, LPSI and RPSI wrong on its
#: last 180 frames.
OLD_GAPS = LabelerConfig(max_gap_s=8 / RATE_HZ, gap_boot=False, root_velocity=False)


def _dropped_stream(skel: Skeleton, *, seed: int, until: int, scored_from: int,
                    config: LabelerConfig | None = None) -> tuple[FrameProcessor, dict[str, int]]:
    """RoboSM walking (1 mm noise, no occlusion, no ghosts) with, between frames 60 and 600, a burst
    of 5-60 dropped frames starting at each frame with probability 0.04 (``bench_recovery.py``'s
    stream): the processor after frame ``until``, and the frames from ``scored_from`` in which each
    marker was unlabeled or labeled wrong."""
    sim = Simulator([("RoboSM", skel)], SimConfig(scenario="walk", rate_hz=RATE_HZ, noise_mm=1.0, occlusion=0.0,
                                                  ghosts=0, seed=seed))
    rng = np.random.default_rng(seed)
    proc = FrameProcessor([("RoboSM", skel)], rate_hz=RATE_HZ, config=config)
    names = list(skel.marker_names)
    bad: dict[str, int] = {}
    i = 0
    while i < until:
        if 60 < i < 600 and rng.random() < 0.04:
            i += int(rng.integers(5, 60))  # a burst of dropped frames
        f = sim.frame(i)
        proc.process(f.to_marker_frame())
        if i >= scored_from:
            want = wanted_points(f.point_subject, f.point_marker, 0, skel.n_markers)
            for m in np.flatnonzero(proc.last_labels[0] != want):
                bad[names[int(m)]] = bad.get(names[int(m)], 0) + 1
        i += 1
    return proc, bad


def test_a_subject_stuck_in_a_partial_labeling_boots_again(real_robo: Skeleton) -> None:
    """RoboSM walking, with bursts of 5-60 frames dropped in its first 2.5 s (a daemon that fell
    behind on a slow machine). Seed 9 of that stream used to leave the subject with 18 of its 35
    markers labeled (thorax and arms) to the end, the other 17 in view and claimed by nobody, its
    pelvis placed by two markers; ``stuck_reinits`` was made for it. Since the wrist and foot audits
    (``order_ties``, ``_turn_pairs``) that stream no longer gets there, nor, since a lost or singly
    labeled Free child is also looked for about its neutral pose (2026-12-25), does seed 38, which
    took its place (every marker right, no boot). Seed 43 gets there: from about frame 570 RASI is
    held on RPSI's point and the other 15 markers of the pelvis and legs are unlabeled, in view and
    claimed by nobody. The stuck rule boots it again (frame 813) and every marker is right from
    frame 826. With the stuck rule off no other rule fires (the pelvis is placed, by its one label)
    and those 16 stay wrong to the end of the take; so here the labels depend on the stuck rule.
    It runs with the gap handling of before (``OLD_GAPS``), which got the stream there, and without
    ``root_single_label_match``: with it the pelvis's one wrong label is replaced by its cluster
    and the stream does not get there (every marker right from frame 583, without another boot)."""
    proc, bad = _dropped_stream(real_robo, seed=43, until=1600, scored_from=1100,
                                config=dataclasses.replace(OLD_GAPS, root_single_label_match=False))
    assert proc.stats["stuck_reinits"] >= 1 and proc.stats["root_reinits"] == 0
    assert bad == {}, bad
    assert proc.stats["errors"] == 0


def test_a_wrist_pair_found_in_doubt_of_its_order_is_labeled_right(real_robo: Skeleton) -> None:
    """The same stream, seed 11. RoboSM's wrist pairs (WRA, WRB) are symmetric about the forearm:
    a half turn of the forearm exchanges them. The stream's left wrist used to stay wrong for good
    (LWRA on LWRB's point, LWRB unlabeled, LFIN unlabeled or on LWRA's point): the search for the
    pair found both orders equally near its prediction and took neither. The points are right and
    only their order is in doubt, so the search now takes them (``order_ties``) and the pair's swap
    audit settles the order by fit."""
    proc, bad = _dropped_stream(real_robo, seed=11, until=900, scored_from=700)
    assert proc.stats["order_ties"] >= 1 and proc.stats["swaps_fixed"] >= 1
    assert bad == {}, bad
    assert proc.stats["errors"] == 0


def test_a_foot_turned_round_on_its_shank_is_labeled_right_again(real_robo: Skeleton) -> None:
    """The same stream, seed 6. A boot took the left foot heel on toe and toe on heel. No distance
    tells (the pair keeps its own), and the leg, fitted loosely around the foot turned 143° on its
    shank, held every residual under the rejection limits (8-19 mm) to the end of the take. A
    two-marker group's pair is now audited like a swap pair when its joints sit that far from their
    mean (``turn_doubt_sd2``): both labelings are fitted and the exchange wins."""
    proc, bad = _dropped_stream(real_robo, seed=6, until=900, scored_from=700)
    assert proc.stats["swaps_fixed"] >= 1
    assert bad == {}, bad
    assert proc.stats["errors"] == 0


def test_a_subject_fitted_turned_round_on_its_legs_boots_again(real_robo: Skeleton) -> None:
    """The same stream, seed 0. A boot in the middle of the walk took the pelvis with RASI on RPSI's
    point (LPSI and RPSI unlabeled); the thorax was then labeled turned round onto it, and the arms
    left for right. About two thirds of the markers stayed labeled, every residual under its limit,
    and it held to the end of the take. No body turns a joint that far: a fit that turns one more
    than ``pose_reinit_deg`` (160°) for ``pose_reinit_s`` now boots the subject again (frame 690),
    and 0.5 s later every marker is right. With the gap handling of before (``OLD_GAPS``) and
    without ``root_cluster_search``: with it the stream does not get there (every marker right,
    one boot fewer, no pose rule)."""
    old_boot = dataclasses.replace(OLD_GAPS.boot, wait_for_parents=False)  # the boot then (the episode)
    proc, bad = _dropped_stream(real_robo, seed=0, until=1000, scored_from=820,
                                config=dataclasses.replace(OLD_GAPS, root_cluster_search=False, boot=old_boot))
    assert bad == {}, bad
    assert proc.stats["pose_reinits"] >= 1
    assert proc.stats["errors"] == 0
    proc, bad = _dropped_stream(real_robo, seed=0, until=1000, scored_from=820, config=OLD_GAPS)
    assert bad == {}, bad


def test_a_daemon_that_drops_the_frames_of_every_boot_tracks_the_subject_again(real_robo: Skeleton) -> None:
    """A daemon on a slow machine spends 125-375 ms on a boot and drops the frames that came
    meanwhile (latest wins), so the frame after every boot is 30-90 frames on: RoboSM, walking on,
    is 150-450 mm from where it was booted. Tracking from the held pose with its tight gates used to
    label the rear of the pelvis on where the front had been; the subject was booted again (and
    frames dropped again), and ended in a wrong state: here RASI, LPSI and RPSI wrong on every frame
    of the last 2 s (``bench_recovery.py --after-boots``: none of seeds 0-3 right). After a gap that
    long, the subject is now first looked for about its last pose (``gap_boots``), and every marker
    is right over the last 2 s."""
    skel = real_robo
    sim = Simulator([("RoboSM", skel)], SimConfig(seed=1))
    rng = np.random.default_rng(1)
    proc = FrameProcessor([("RoboSM", skel)], rate_hz=RATE_HZ)
    names = list(skel.marker_names)
    bad: dict[str, int] = {}
    i = 0
    boots = 0
    while i < 240 * 8:
        f = sim.frame(i)
        proc.process(f.to_marker_frame())
        if i >= 240 * 6:
            want = wanted_points(f.point_subject, f.point_marker, 0, skel.n_markers)
            for m in np.flatnonzero(proc.last_labels[0] != want):
                bad[names[int(m)]] = bad.get(names[int(m)], 0) + 1
        i += 1
        if proc.stats["boot_attempts"] > boots:
            boots = proc.stats["boot_attempts"]
            i += int(rng.integers(30, 90))  # the frames that came while the boot ran
    assert bad == {}, bad
    assert proc.stats["gap_boots_found"] >= 1
    assert proc.stats["errors"] == 0


def test_two_subjects_of_one_model_keep_their_identities_through_the_gaps(demo: Skeleton) -> None:
    """The demo model twice (A and B, 1 m apart, walking), bursts of dropped frames in the first
    2.5 s and 30-90 frames dropped after every boot attempt. The warm boots after the gaps find
    each subject about its own last pose, so each keeps the identity its boot gave it (the boot
    cannot tell two subjects of one model apart: either identity is right) and every marker of
    both is right over the last second. With the gap handling of before, 7 644 of the 18 720
    marker-frames of that second were wrong (and a 10 s version of this stream ended wrong in
    each of seeds 0-5, with 14-22 re-initialisations each)."""
    pairs = [("A", demo), ("B", demo)]
    sim = Simulator(pairs, SimConfig(scenario="walk", seed=0, subject_spacing_mm=1000.0))
    rng = np.random.default_rng(0)
    proc = FrameProcessor(pairs, rate_hz=RATE_HZ)
    wrong = {0: 0, 1: 0}  # wrong marker-frames, with the identities as booted (0) and exchanged (1)
    i = 0
    boots = 0
    while i < 240 * 6:
        if 60 < i < 600 and rng.random() < 0.04:
            i += int(rng.integers(5, 60))
        f = sim.frame(i)
        proc.process(f.to_marker_frame())
        if i >= 240 * 5:
            for perm in (0, 1):
                for k in range(2):
                    want = wanted_points(f.point_subject, f.point_marker, k ^ perm, demo.n_markers)
                    wrong[perm] += int((proc.last_labels[k] != want).sum())
        if proc.stats["boot_attempts"] > boots:
            boots = proc.stats["boot_attempts"]
            i += int(rng.integers(30, 90))
        i += 1
    assert min(wrong.values()) == 0, wrong
    assert proc.stats["gap_boots_found"] >= 2
    assert proc.stats["errors"] == 0


def test_a_finger_under_a_lost_forearm_is_not_searched_far(demo: Skeleton) -> None:
    """The demo under 30 % occlusion (stress-occlusion, seed 1): the right arm is unlabeled from
    frame ~2 740, RFIN hidden for 60 frames, while RWRA is in view. ``single_search_far_mm`` lets a
    one-marker segment unseen for long be searched 120 mm from its prediction (an elbow the fit held
    off, ``test_labeling_real.py``); without the parent condition it took RWRA's point for RFIN on
    frame 2 777 (the only point on the hand's shell), and the fit pulled the arm onto it: RUPA,
    RELB, RFRM, RWRA and RWRB missed on frames 2 781-2 812. The far bound applies only when the
    segment's parent or the parent's parent has a marker labeled (its joint centre placed)."""
    from vststream.sim import preset

    sim = Simulator(demo, preset("stress-occlusion", frames=2815, seed=1))
    proc = FrameProcessor([("demo", demo)], rate_hz=RATE_HZ)
    names = demo.marker_names
    fin = names.index("RFIN")
    arm = [names.index(n) for n in ("RUPA", "RELB", "RFRM", "RWRA", "RWRB")]
    hidden = []
    wrong = []
    for i in range(2815):
        f = sim.frame(i)
        proc.process(f.to_marker_frame())
        if i < 2760:
            continue
        want = wanted_points(f.point_subject, f.point_marker, 0, demo.n_markers)
        lab = proc.last_labels[0]
        if 2774 <= i < 2790:
            hidden.append(want[fin] < 0 and want[names.index("RWRA")] >= 0)
        if lab[fin] >= 0 and lab[fin] != want[fin]:
            wrong.append((i, "RFIN"))
        if i >= 2800:
            wrong += [(i, names[m]) for m in arm if want[m] >= 0 and lab[m] != want[m]]
    assert all(hidden)  # the episode is there (a change of the simulator shows)
    assert wrong == [], wrong[:5]


def _default_stream(demo: Skeleton, seed: int, frames: int, config: LabelerConfig | None = None,
                    ) -> tuple[FrameProcessor, dict[str, int], Simulator]:
    """The stream ``vststream serve`` and ``bench_e2e.py`` run (emit.py's defaults: walking, 10 %
    occlusion, 3 ghosts) with another seed: the processor and the wrong labels after the boot
    window (a visible marker unlabeled does not count here: occlusion hides some every frame)."""
    sim = Simulator(demo, SimConfig(**{**emit.SIM_DEFAULTS, "seed": seed}))
    proc = FrameProcessor([("Demo", demo)], rate_hz=RATE_HZ, config=config)
    wrong: dict[str, int] = {}
    for i in range(frames):
        f = sim.frame(i)
        proc.process(f.to_marker_frame())
        if i >= SETTLE_FRAMES:
            want = wanted_points(f.point_subject, f.point_marker, 0, demo.n_markers)
            lab = proc.last_labels[0]
            for m in np.flatnonzero((lab >= 0) & (lab != want)):
                wrong[demo.marker_names[int(m)]] = wrong.get(demo.marker_names[int(m)], 0) + 1
    return proc, wrong, sim


def test_the_default_streams_head_is_booted_facing_forwards(demo: Skeleton) -> None:
    """Frame 4 of the default stream (seed 1): the boot's rigid-cluster path placed the pelvis
    and then searched every unlabeled group about its joint centre as the pelvis-only fit put it.
    The thorax, found in that same search, leant 8° from where that fit held it, so the head's
    centre was ~65 mm off and its four markers (a near-symmetric rectangle) matched half turned,
    each 20 mm off (RMS 9.6 mm, under the 12 mm acceptance). The head was tracked facing
    backwards until the pose test re-initialised the subject 0.5 s later, twice (1.98 % of the
    labels wrong after the boot window, 2 of 3 bench_e2e runs at 240 Hz re-initialising). A group
    is now searched only once the fit has placed its parent from markers of its own."""
    from vststream.labeling.boot import boot
    from vststream.labeling.processor import default_solver_factory

    sim = Simulator(demo, SimConfig(**{**emit.SIM_DEFAULTS, "seed": 1}))
    f = sim.frame(4)
    res = boot(demo, default_solver_factory(demo), np.asarray(f.to_marker_frame().points, dtype=np.float64))
    assert res is not None
    want = wanted_points(f.point_subject, f.point_marker, 0, demo.n_markers)
    head = [demo.marker_names.index(n) for n in ("LFHD", "RFHD", "LBHD", "RBHD")]
    assert all(want[m] >= 0 for m in head)  # the episode is there: all four in view
    assert [int(res.labels[m]) for m in head] == [int(want[m]) for m in head]
    assert float(res.fit.rms_mm) < 3.0
    # the episode is there: the boot of before turns the head round
    from vststream.labeling.boot import BootConfig

    old = boot(demo, default_solver_factory(demo), np.asarray(f.to_marker_frame().points, dtype=np.float64),
               cfg=BootConfig(wait_for_parents=False))
    assert old is not None
    assert all(int(old.labels[m]) != int(want[m]) for m in head)


def test_the_default_stream_is_tracked_without_a_re_initialisation(demo: Skeleton) -> None:
    """Seeds 1 and 15 of the default stream booted with the head facing backwards (above); each
    was labeled wrong until the pose test re-initialised it."""
    for seed in (1, 15):
        proc, wrong, _ = _default_stream(demo, seed, 720)
        assert wrong == {}, (seed, wrong)
        assert proc.stats["reinits"] == 0, (seed, proc.stats)
        assert proc.stats["errors"] == 0


def test_a_hand_fitted_half_turned_about_its_one_marker_is_refitted_not_re_initialised(demo: Skeleton) -> None:
    """Seed 19 of the default stream: every label right, but the fit held the left hand 167-177°
    turned about the line from the wrist to LFIN, its only marker (which stays where it belongs,
    so no residual tells). The pose test re-initialised the subject every 0.5 s, and each boot
    started from that last pose and turned the hand again: three re-initialisations in 3 s,
    endlessly in a daemon. A fit that turns a joint that far is now refitted with the segment at
    its reference state (``pose_repair``), and a boot no longer takes a joint so turned from the
    last pose."""
    proc, wrong, _ = _default_stream(demo, 19, 720)
    assert wrong == {}, wrong
    assert proc.stats["pose_repairs"] >= 1
    assert proc.stats["reinits"] == 0, proc.stats
    # the episode is there: without the repair the pose test re-initialises the subject, once
    # (three times before the boot left the turned hand out of its reference)
    off, wrong_off, _ = _default_stream(demo, 19, 720, LabelerConfig(pose_repair=False))
    assert off.stats["pose_reinits"] == 1, off.stats
    assert wrong_off == {}, wrong_off
