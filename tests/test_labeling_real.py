"""Labeling of the cadop-pyCGM static trials from unlabeled, shuffled clouds (``process --unlabeled``).

Issue 4 asks for >= 99.5 % of visible markers correct on these trials. RoboStatic reaches it. On
59993 and Sample every marker is labeled as the file labels it except one wrist pair each
(59993's left, Sample's right), which the labeler labels the other way round on every frame:
59993's model places WRA and WRB symmetric about the forearm axis (+-32.7, 0, -207), so a half
turn of the forearm exchanges them exactly and no fit can tell them apart; the labeler takes the
labeling whose forearm is turned less from the joint prior's mean (``chains.py``,
``Labeler._audit_swaps``). The file's labels of those two arms need the forearm turned 142-165
degrees from the model's neutral, while the other arm of the same subject sits within 40 degrees
(docs/labeling-real.md): those two pairs are pinned here as swapped, consistently, so that a change
that flips them (or loses any other marker) shows.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import shared_data
from tests.labeling_score import score_unlabeled


def _boot_of_before() -> Any:
    """The labeler with the boot of before 2026-12-25, night (``BootConfig.wait_for_parents``
    off), which these streams' episodes need: the boot now gets them right from the start."""
    from vststream.labeling.boot import BootConfig
    from vststream.labeling.labeler import LabelerConfig

    return LabelerConfig(boot=BootConfig(wait_for_parents=False))

# (model, trial, correct >= %, wrong <= %, the wrist pair labeled the other way round, or None)
CASES = [
    ("59993_Frame_SM.vsk", "59993_Frame_Static.c3d", 94.0, 6.0, ("LWRA", "LWRB")),
    ("RoboSM.vsk", "RoboStatic.c3d", 99.5, 0.1, None),
    ("Sample_SM.vsk", "Sample_Static.c3d", 94.0, 6.0, ("RWRA", "RWRB")),
]


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("vsk", "c3d", "min_correct", "max_wrong", "swapped"), CASES, ids=[c[1] for c in CASES])
def test_static_trial_unlabeled(vsk: str, c3d: str, min_correct: float, max_wrong: float,
                                swapped: tuple[str, str] | None) -> None:
    model = shared_data(f"vst/cadop-pyCGM/{vsk}")
    trial = shared_data(f"c3d/cadop-pyCGM/{c3d}")
    sc = score_unlabeled(Path(model), Path(trial), swapped)
    assert sc.pct_correct >= min_correct, f"{c3d}: {sc.pct_correct:.2f} % correct"
    assert sc.pct_wrong <= max_wrong, f"{c3d}: {sc.pct_wrong:.2f} % wrong"
    pair = [sc.marker_names.index(n) for n in swapped] if swapped else []
    correct, visible = sc.correct, sc.visible
    # every other marker: correct on >= 97 % of the frames it is visible in (the first frames after
    # the boot and the chain searches that place the arms are the rest)
    for k, name in enumerate(sc.marker_names):
        if k in pair:
            continue
        assert correct[k] >= 0.97 * visible[k], f"{c3d}: {name} correct on {correct[k]} of {visible[k]} frames"
    if pair:
        exchanged = sc.exchanged
        # the ambiguous pair is labeled the other way round, and consistently so (never half of it)
        assert exchanged >= 0.97 * min(visible[pair[0]], visible[pair[1]]), f"{c3d}: {swapped} exchanged {exchanged}"


@pytest.mark.timeout(120)
def test_robostatic_is_fitted_about_once_a_frame() -> None:
    """RoboSM's CLAV sits 28 mm off its model marker on every frame of RoboStatic. It is labeled
    in round 1 (round 2 then has no fit to redo), and the wrist pairs' audits, which the static
    pose (forearms turned far from their mean) keeps due, back off while they change nothing.
    Before both: 2.16 fits a frame and 46 fitted audits in the 560 frames."""
    from vststream.commands.process import load_models, read_c3d_input
    from vststream.labeling.processor import FrameProcessor

    model = shared_data("vst/cadop-pyCGM/RoboSM.vsk")
    trial = shared_data("c3d/cadop-pyCGM/RoboStatic.c3d")
    subjects = load_models([str(model)])
    inp = read_c3d_input(Path(trial), subjects, unlabeled=True, sel=None, seed=0, rate=None)
    proc = FrameProcessor(subjects, rate_hz=inp.rate_hz)
    solver = proc._labeler.tracks[0].solver
    fit = solver.fit
    calls = 0

    def counted(*args: object, **kw: object) -> object:
        nonlocal calls
        calls += 1
        return fit(*args, **kw)  # type: ignore[arg-type]

    solver.fit = counted  # type: ignore[method-assign]
    for f in inp.frames[:60]:  # the boot and its chain searches
        proc.process(f)
    calls = 0
    audits0 = proc.stats["swap_audits"]
    fixed0 = proc.stats["swaps_fixed"]  # both wrist pairs come out exchanged on frames 1-3, then fixed
    for f in inp.frames[60:]:
        proc.process(f)
    n = len(inp.frames) - 60
    assert calls / n < 1.3, f"{calls / n:.2f} fits a frame"
    assert proc.stats["swap_audits"] - audits0 <= 12
    assert proc.stats["swaps_fixed"] == fixed0


def _pelvis_hidden_error_mm(root_velocity: bool, seed: int) -> float:
    """RoboSM walking (no ghosts, no other occlusion); its pelvis and left thigh markers hidden
    for 0.3 s from 1 s on: the largest distance (mm) of the published pelvis from the true one
    from then until 1 s after."""
    import numpy as np

    from vststream.frames import MarkerFrame
    from vststream.labeling.labeler import LabelerConfig
    from vststream.labeling.processor import FrameProcessor
    from vststream.sim import Simulator, preset
    from vststream.sim.models import load_model

    name, skel = load_model(str(shared_data("vst/cadop-pyCGM/RoboSM.vsk")))[0]
    a, b = 240, 312
    cfg = preset("target", frames=b + 240, seed=seed).replace(occlusion=0.0, ghosts=0, ghosts_near=0)
    sim = Simulator(skel, cfg)
    proc = FrameProcessor([(name, skel)], rate_hz=240.0, config=LabelerConfig(root_velocity=root_velocity))
    hide = np.isin(skel.marker_segment, [skel.segment_names.index(s) for s in ("Pelvis", "LeftFemur")])
    worst = 0.0
    for i in range(b + 240):
        f = sim.frame(i)
        mf = f.to_marker_frame()
        pts = np.asarray(mf.points)
        if a <= i < b:
            pts = pts[~((f.point_marker >= 0) & hide[np.maximum(f.point_marker, 0)])]
        pf = proc.process(MarkerFrame.create(pts, frame=i, t_capture_us=mf.t_capture_us))
        if i >= a:
            worst = max(worst, float(np.linalg.norm(pf.subjects[0].seg2world_t[0] - f.subjects[0].seg2world_t[0])))
    return worst


@pytest.mark.timeout(120)
def test_a_hidden_pelvis_is_carried_along_by_the_legs() -> None:
    """RoboSM's pelvis is placed only by the legs while its own markers are hidden (its thorax
    and head are Free-jointed). Held still, with one thigh hidden too, the fit bent the hips and
    knees rather than carry it: 60-90 mm behind in seeds 1-4 with ``root_velocity`` off, 20-30 mm
    with it (``LabelerConfig.root_velocity``)."""
    for seed in (1, 2):
        assert _pelvis_hidden_error_mm(True, seed) <= 40.0, seed
    assert _pelvis_hidden_error_mm(False, 1) > 40.0  # what the rule is for (a change of the sim shows)


@pytest.mark.timeout(120)
def test_a_lost_pelvis_is_found_by_its_rigid_cluster_far_from_where_the_fit_held_it() -> None:
    """59993_Frame_SM walking under 30 % occlusion (seed 0): its four pelvis markers are hidden
    with most of the left leg, and the fit, with the pelvis placed only by the right leg (the
    thorax and head are Free-jointed), leaves it 70-140 mm from the true one. When its markers come
    back (frame 519) no gate and no segment search (60 mm) reached them: they stayed unlabeled for
    25 frames, were hidden again, and the subject was labeled 45-75 % for 3 s. A Free root with
    three or more markers, none labeled, is now searched as a rigid cluster within
    ``free_cluster_reach_mm`` of its prediction, as the Free children (thorax, head) are
    (``Labeler._search_free_children``): found on the frame it is seen again."""
    import numpy as np

    from vststream.labeling.processor import FrameProcessor
    from vststream.labeling.score import wanted_points
    from vststream.sim import Simulator, preset
    from vststream.sim.models import load_model

    name, skel = load_model(str(shared_data("vst/cadop-pyCGM/59993_Frame_SM.vsk")))[0]
    sim = Simulator(skel, preset("stress-occlusion", frames=560, seed=0))
    proc = FrameProcessor([(name, skel)], rate_hz=240.0)
    pelvis = np.flatnonzero(skel.marker_segment == skel.segment_names.index("Pelvis"))
    hidden = []
    wrong = []
    for i in range(560):
        f = sim.frame(i)
        pf = proc.process(f.to_marker_frame())
        truth = wanted_points(f.point_subject, f.point_marker, 0, skel.n_markers)
        if 512 <= i < 519:
            hidden.append(bool((truth[pelvis] < 0).all()))
        if i == 518:  # the published pelvis, held, is outside the segment search's reach
            off = float(np.linalg.norm(pf.subjects[0].seg2world_t[0] - f.subjects[0].seg2world_t[0]))
        if i >= 520:
            wrong += [(i, skel.marker_names[m]) for m in pelvis if truth[m] >= 0 and proc.last_labels[0][m] != truth[m]]
    assert all(hidden) and off > 60.0, off  # the episode is there (a change of the simulator shows)
    assert wrong == []


def test_moving_a_free_root_leaves_its_free_children_and_turns_its_thighs_as_they_were() -> None:
    """``boot.move_free_segment`` on RoboSM: the pelvis moves by the transform; the Free-jointed
    thorax and head (and what hangs on them) stay where they are in the world; the Ball-jointed
    thighs keep their world orientation (the legs move with the hip centres, unturned)."""
    import numpy as np

    from vststream.geometry.rotations import helical_to_matrix
    from vststream.kinematics.forward import forward
    from vststream.labeling.boot import move_free_segment
    from vststream.sim.models import load_model

    skel = load_model(str(shared_data("vst/cadop-pyCGM/RoboSM.vsk")))[0][1]
    rng = np.random.default_rng(0)
    q = skel.zero_state() + rng.normal(0.0, 0.2, skel.n_dof)
    q[skel.dof_locked] = skel.dof_lock_value[skel.dof_locked]
    rot = helical_to_matrix(np.array([0.3, -0.5, 1.2]))
    trans = np.array([120.0, -40.0, 15.0])
    before = forward(skel, q)
    after = forward(skel, move_free_segment(skel, q, 0, rot, trans))
    r0, t0 = before.seg2world_R[0], before.seg2world_t[0]
    r1, t1 = after.seg2world_R[0], after.seg2world_t[0]
    np.testing.assert_allclose(r1[0], rot @ r0[0], atol=1e-12)
    np.testing.assert_allclose(t1[0], rot @ t0[0] + trans, atol=1e-9)
    upper = [s for s, n in enumerate(skel.segment_names) if n in ("Head", "Thorax", "LeftHand", "RightRadius")]
    np.testing.assert_allclose(r1[upper], r0[upper], atol=1e-12)
    np.testing.assert_allclose(t1[upper], t0[upper], atol=1e-9)
    legs = [s for s, n in enumerate(skel.segment_names) if n.endswith(("Femur", "Tibia", "Foot"))]
    np.testing.assert_allclose(r1[legs], r0[legs], atol=1e-12)
    assert np.linalg.norm(t1[legs] - t0[legs], axis=1).min() > 50.0  # carried with the hips


@pytest.mark.timeout(120)
def test_a_pelvis_held_by_one_label_is_labeled_whole_and_leaves_the_thorax_where_it_is() -> None:
    """RoboSM walking under 30 % occlusion (seed 1): round 1 labels LASI and a wrong RASI (frame
    1 955); the fit rejects RASI and LASI alone turns the pelvis about itself, its other three
    markers 190-300 mm off and in view. A lost pelvis is searched, a partly labeled one was not:
    it stayed so for 500 frames. A Free root held by one label is now audited as a Free child is
    (markers added to the one it has), and fit 2 starts from the pelvis moved onto its points with
    the Free thorax left where it is (``boot.move_free_segment``): carried with the pelvis, the
    thorax's markers were 190-440 mm off and the upper body was lost for 800 frames."""
    import numpy as np

    from vststream.labeling.processor import FrameProcessor
    from vststream.labeling.score import wanted_points
    from vststream.sim import Simulator, preset
    from vststream.sim.models import load_model

    name, skel = load_model(str(shared_data("vst/cadop-pyCGM/RoboSM.vsk")))[0]
    sim = Simulator(skel, preset("stress-occlusion", frames=2010, seed=1))
    proc = FrameProcessor([(name, skel)], rate_hz=240.0)
    seg = skel.marker_segment
    pelvis = np.flatnonzero(seg == skel.segment_names.index("Pelvis"))
    upper = np.flatnonzero(np.isin(seg, [skel.segment_names.index(n) for n in ("Thorax", "Head")]))
    lone = []
    wrong = []
    for i in range(2010):
        f = sim.frame(i)
        proc.process(f.to_marker_frame())
        truth = wanted_points(f.point_subject, f.point_marker, 0, skel.n_markers)
        lab = proc.last_labels[0]
        if 1957 <= i < 1963:
            lone.append(int((lab[pelvis] >= 0).sum()) == 1 and int((truth[pelvis] >= 0).sum()) == 4)
        if i >= 1968:
            wrong += [(i, skel.marker_names[m]) for m in (*pelvis, *upper) if truth[m] >= 0 and lab[m] != truth[m]]
    assert all(lone)  # the episode is there (a change of the simulator shows)
    assert wrong == []


def _seed2_walk(vsk: str, until: int, config: Any = None) -> Iterator[tuple[Any, int, Any, Any]]:
    """A real model walking under the target preset (seed 2), labeled from a boot at frame 1900:
    per frame the skeleton, the frame index, the simulator's truth (point per marker) and the labels."""
    from vststream.labeling.processor import FrameProcessor
    from vststream.labeling.score import wanted_points
    from vststream.sim import Simulator, preset
    from vststream.sim.models import load_model

    name, skel = load_model(str(shared_data(f"vst/cadop-pyCGM/{vsk}")))[0]
    sim = Simulator(skel, preset("target", frames=until, seed=2))
    proc = FrameProcessor([(name, skel)], rate_hz=240.0, config=config)
    for i in range(1900, until):
        f = sim.frame(i)
        proc.process(f.to_marker_frame())
        yield skel, i, wanted_points(f.point_subject, f.point_marker, 0, skel.n_markers), proc.last_labels[0]


@pytest.mark.parametrize("vsk", ["Sample_SM.vsk", "59993_Frame_SM.vsk"])
@pytest.mark.parametrize("foot_search", [True, False])
def test_a_foot_seen_again_under_a_hidden_shank_is_found_about_the_knee(vsk: str, foot_search: bool) -> None:
    """Sample_SM and 59993_Frame_SM walking (seed 2): the left foot's markers and then LTIB and LANK
    are hidden; LHEE and LTOE come back at frame 2075 while the shank's stay hidden. With nothing on
    the tibia its Ball knee was held while the real one swung, the held foot drifted 150-340 mm
    off, and the foot was found only once the shank was seen again. A foot under a hidden shank,
    its thigh posed, is now searched about the knee (``limbs.find_foot``: two free points at the
    foot's pair distance that admit an ankle centre at the shank's length from the knee). In
    59993 the same two points heel for toe admit one too; the pair whose markers sit nearer their
    neutral angles at the ankle is taken. Found on 2077 in both. ``foot_search=False`` shows the
    episode is still there."""
    import dataclasses

    from vststream.labeling.labeler import LabelerConfig

    shank_hidden = []
    wrong = []
    for skel, i, truth, lab in _seed2_walk(vsk, 2096, dataclasses.replace(LabelerConfig(), foot_search=foot_search)):
        tib, ank, hee, toe = (skel.marker_names.index(m) for m in ("LTIB", "LANK", "LHEE", "LTOE"))
        if 2075 <= i < 2080:
            shank_hidden.append(bool(truth[tib] < 0 and truth[ank] < 0 and truth[hee] >= 0 and truth[toe] >= 0))
        if i >= 2078:
            wrong += [(i, skel.marker_names[m]) for m in (hee, toe) if truth[m] >= 0 and lab[m] != truth[m]]
    assert all(shank_hidden)  # the episode is there (a change of the simulator shows)
    assert (wrong == []) == foot_search, wrong[:4]


@pytest.mark.timeout(120)
def test_a_shank_seen_again_by_one_marker_finds_its_other_markers() -> None:
    """Sample_SM walking (seed 2): the left foot and shank markers are hidden, then the foot's and
    LANK come back while LTIB stays hidden (frames 2075-2092), then LTIB comes back. Its Ball knee
    is then posed by LTIB alone: its turn about the knee-LTIB line is undetermined, so LANK's
    prediction is 40-60 mm off and no gate takes it, and the foot's joint centre is off too. The
    tibia group was searched about the knee every 12th frame only: LANK and the foot stayed
    unlabeled for 20 frames (to 2114). A partly labeled group whose segment the fit leaves
    undetermined (its parent determined) is now searched every frame (``kernels.nb_group_selection``):
    LANK is labeled from 2095 and the foot, found about the ankle once the tibia is posed, a few
    frames later."""
    tib_seen = []
    wrong = []
    for skel, i, truth, lab in _seed2_walk("Sample_SM.vsk", 2113):  # from a boot 0.8 s before
        tib, ank, hee, toe = (skel.marker_names.index(m) for m in ("LTIB", "LANK", "LHEE", "LTOE"))
        if 2063 <= i < 2092:
            tib_seen.append(truth[tib] >= 0)
        # LANK by the tibia's audit; the foot, long lost, is searched every ``long_lost_every`` frames
        for m in (tib, ank) if 2096 <= i < 2100 else (tib, ank, hee, toe) if i >= 2100 else ():
            if truth[m] >= 0 and lab[m] != truth[m]:
                wrong.append((i, skel.marker_names[m]))
    assert not any(tib_seen)  # the episode is there (a change of the simulator shows)
    assert wrong == []


@pytest.mark.timeout(120)
def test_a_thorax_booted_turned_round_while_hidden_is_found_at_its_neutral_pose_with_its_arms() -> None:
    """Sample_SM twice, close together (stress-two, seed 2): one subject boots with its thorax
    markers hidden and round 1 takes the other subject's LBHD as its LELB, so the fit turns the
    Free-jointed thorax ~155 degrees round on the pelvis, with the arms hanging off it 0.2-1.2 m
    away. When the thorax markers come back (frame 38) they were 150-460 mm from that prediction,
    beyond the search's reach: thorax and arms unlabeled for 2 000 frames (73 % over the take).
    A lost Free child with no cluster near its prediction is now looked for about its neutral
    pose on the parent, its subtree at the reference state (found on frame 40), and a wrist pair
    the arm's search then leaves exchanged is audited from the humerus's reference state too,
    not the forearm's alone (``Labeler._audit_swaps``): from a humerus turned 150 degrees round,
    both orders fitted wrongly and the exchanged one scored better."""
    import numpy as np

    from vststream.labeling.processor import FrameProcessor
    from vststream.labeling.score import wanted_points
    from vststream.sim import Simulator, preset
    from vststream.sim.models import load_model

    _, skel = load_model(str(shared_data("vst/cadop-pyCGM/Sample_SM.vsk")))[0]
    sim = Simulator(skel, preset("stress-two", frames=80, seed=2))
    first = sim.frame(0)
    proc = FrameProcessor([(n, skel) for n in first.subject_names], rate_hz=240.0, config=_boot_of_before())
    seg = skel.marker_segment
    thorax = skel.segment_names.index("Thorax")
    upper = np.flatnonzero(np.isin(seg, [skel.segment_names.index(n) for n in (
        "Thorax", "LeftClavicle", "LeftHumerus", "LeftRadius", "LeftHand",
        "RightClavicle", "RightHumerus", "RightRadius", "RightHand")]))
    k = -1  # the labeler's subject on the simulator's subject 0 (which booted where is arbitrary)
    turned = 0.0
    wrong = []
    for i in range(80):
        f = sim.frame(i)
        pf = proc.process(f.to_marker_frame())
        if k < 0:
            owners = [np.bincount(f.point_subject[lab[lab >= 0]].clip(0), minlength=2)[0] for lab in proc.last_labels]
            k = int(np.argmax(owners))
        truth = wanted_points(f.point_subject, f.point_marker, 0, skel.n_markers)
        lab = proc.last_labels[k]
        if i == 30:  # the thorax as held from the boot, its markers hidden
            rel = pf.subjects[k].seg2world_R[thorax].T @ f.subjects[0].seg2world_R[thorax]
            turned = float(np.degrees(np.arccos(np.clip((np.trace(rel) - 1.0) / 2.0, -1.0, 1.0))))
            assert (truth[seg == thorax] < 0).all()
        if i >= 48:
            wrong += [(i, skel.marker_names[m]) for m in upper if truth[m] >= 0 and lab[m] != truth[m]]
    assert turned > 100.0, turned  # the episode is there (a change of the simulator or the boot shows)
    assert wrong == []


@pytest.mark.timeout(120)
def test_a_head_booted_on_the_other_subjects_head_is_found_about_its_neutral_pose() -> None:
    """RoboSM twice, close together (stress-two, seed 4): both subjects boot with their Free-jointed
    heads on the same head, two markers each, so one subject's head is held ~1 m from its own
    markers, all four in view. When it lost those labels (frame ~270) no cluster lay within
    ``free_cluster_reach_mm`` of that prediction: the head stayed unlabeled to the end of the
    take (89 % correct over 3 000 frames). A lost Free child with no cluster near its prediction
    is now looked for about its neutral pose on its parent: from frame ~280 each subject labels
    its own head. Since a head held that far from its neck is re-matched while still labeled
    (``free_far_mm``) the boot's crossing is undone within the boot window, so the episode is
    run with that rule off; with it on, each head is right from frame 120."""
    import numpy as np

    from vststream.labeling.labeler import LabelerConfig
    from vststream.labeling.processor import FrameProcessor
    from vststream.labeling.score import wanted_points
    from vststream.sim import Simulator, preset
    from vststream.sim.models import load_model

    _, skel = load_model(str(shared_data("vst/cadop-pyCGM/RoboSM.vsk")))[0]
    head = skel.segment_names.index("Head")
    hm = np.flatnonzero(skel.marker_segment == head)
    for far_rule in (False, True):
        sim = Simulator(skel, preset("stress-two", frames=340, seed=4))
        first = sim.frame(0)
        config = None if far_rule else LabelerConfig(free_far_mm=float("inf"))
        proc = FrameProcessor([(n, skel) for n in first.subject_names], rate_hz=240.0, config=config)
        owner = [0, 1]  # the simulator's subject each labeler subject tracks, by its labels
        wrong = []
        for i in range(340):
            f = sim.frame(i)
            pf = proc.process(f.to_marker_frame())
            if i == 120:
                owner = [int(np.bincount(f.point_subject[lab[lab >= 0]].clip(0), minlength=2).argmax())
                         for lab in proc.last_labels]
                assert sorted(owner) == [0, 1]
            if i == 200 and not far_rule:  # the episode: both heads on the same body, the other ~1 m away
                heads = [pf.subjects[k].seg2world_t[head] for k in range(2)]
                assert np.linalg.norm(heads[0] - heads[1]) < 50.0
                far = [float(np.linalg.norm(heads[k] - f.subjects[owner[k]].seg2world_t[head])) for k in range(2)]
                assert max(far) > 500.0, far
            if i >= (120 if far_rule else 300):
                for k in range(2):
                    truth = wanted_points(f.point_subject, f.point_marker, owner[k], skel.n_markers)
                    wrong += [(i, k, skel.marker_names[m]) for m in hm
                              if truth[m] >= 0 and proc.last_labels[k][m] != truth[m]]
        assert wrong == [], (far_rule, wrong[:5])
        assert (proc.stats["free_far"] >= 1) == far_rule


@pytest.mark.timeout(120)
def test_a_head_booted_on_the_other_subjects_head_is_moved_back_to_its_own_neck() -> None:
    """Sample_SM twice, close together (stress-two, seed 4): one subject boots with its head on the
    other body's four head markers, the other with its head unlabeled. A Free joint's translation
    has an SD of 1 m in the files, so nothing in the fit holds the head near its neck; it stayed
    there ~320 frames (0.75 % of that subject's labels wrong over 3 000 frames). A labeled Free
    child held more than ``free_far_mm`` from its neutral place on its parent is now re-matched
    about its neutral pose (``LabelerConfig.free_far_mm``): each subject wears its own head
    within the boot window."""
    import numpy as np

    from vststream.labeling.processor import FrameProcessor
    from vststream.labeling.score import wanted_points
    from vststream.sim import Simulator, preset
    from vststream.sim.models import load_model

    _, skel = load_model(str(shared_data("vst/cadop-pyCGM/Sample_SM.vsk")))[0]
    sim = Simulator(skel, preset("stress-two", frames=80, seed=4))
    first = sim.frame(0)
    proc = FrameProcessor([(n, skel) for n in first.subject_names], rate_hz=240.0)
    hm = np.flatnonzero(skel.marker_segment == skel.segment_names.index("Head"))
    crossed = False
    wrong = []
    for i in range(80):
        f = sim.frame(i)
        proc.process(f.to_marker_frame())
        for lab in proc.last_labels:
            owners = f.point_subject[lab[lab >= 0]]
            body = int(np.bincount(owners[owners >= 0]).argmax())
            heads = f.point_subject[lab[hm][lab[hm] >= 0]]
            if i == 0:
                crossed |= heads.size >= 3 and bool((heads != body).all())
            if i >= 40:
                truth = wanted_points(f.point_subject, f.point_marker, body, skel.n_markers)
                wrong += [(i, skel.marker_names[m]) for m in hm if truth[m] >= 0 and lab[m] != truth[m]]
    assert crossed  # the episode is there (a change of the simulator or the boot shows)
    assert proc.stats["free_far"] >= 1
    assert wrong == []


@pytest.mark.timeout(120)
def test_an_elbow_seen_again_far_from_where_the_fit_held_it_is_labeled() -> None:
    """Sample_SM twice, close together (stress-two, seed 4): RELB, the humerus's only marker, is
    hidden, and the joint prior and the chain hold the humerus where its elbow marker comes out
    60-85 mm from the point when it is seen again (frame 1379). A one-marker segment was searched
    within ``single_search_mm`` (60 mm) of its prediction only: RELB stayed unlabeled for 70 frames
    here and 276 later. Once its marker has been unseen for ``long_lost_frames`` it is searched
    within ``single_search_far_mm`` (its parent or the parent's parent labeled: RSHO is back on
    frame 1 385, the thorax labeled throughout), and fit 2 then runs long (two iterations left the humerus short
    of its point and the forearm off its wrist markers, and the rejection dropped RELB again)."""
    import numpy as np

    from vststream.labeling.processor import FrameProcessor
    from vststream.labeling.score import wanted_points
    from vststream.sim import Simulator, preset
    from vststream.sim.models import load_model

    _, skel = load_model(str(shared_data("vst/cadop-pyCGM/Sample_SM.vsk")))[0]
    sim = Simulator(skel, preset("stress-two", frames=1400, seed=4))
    first = sim.frame(0)
    proc = FrameProcessor([(n, skel) for n in first.subject_names], rate_hz=240.0, config=_boot_of_before())
    elb = skel.marker_names.index("RELB")
    body: list[int] = []
    hidden = []
    far = []
    wrong = []
    held = np.zeros((skel.n_markers, 3))
    for i in range(1400):
        f = sim.frame(i)
        proc.process(f.to_marker_frame())
        if i == 120:  # the same model twice: which body each subject booted on
            for lab in proc.last_labels:
                owners = f.point_subject[lab[lab >= 0]]
                body.append(int(np.bincount(owners[owners >= 0]).argmax()))
        if i < 1370:
            continue
        # the subject on body 0 (its RELB is the one hidden to frame 1378)
        k = body.index(0)
        truth = wanted_points(f.point_subject, f.point_marker, 0, skel.n_markers)
        if i == 1379:  # the fit of frame 1378 against the point of 1379
            far.append(float(np.linalg.norm(held[elb] - f.points[truth[elb]])))
        if i < 1379:
            hidden.append(truth[elb] < 0)
            held = np.asarray(proc._labeler.tracks[k].fit.model_markers)
        if i >= 1385 and proc.last_labels[k][elb] != truth[elb]:
            wrong.append(i)
    assert all(hidden) and far and far[0] > 60.0, far  # the episode is there (a change of the simulator shows)
    assert wrong == [], wrong[:5]
