"""The per-frame labeler for one or more subjects, around the kinematic fit.

Per frame, for the subjects being tracked (all of them together, so that each point is claimed
by at most one subject):

1. **Predict** every marker from the skeleton (damped constant velocity of the fitted pose,
   ``predict.py``); the gate sigma grows while a marker is unseen.
2. **Round 1**: a wide gated assignment (χ²₃ 99.9 % on the Mahalanobis distance, a missing option
   per marker, a ghost option per point) of the markers seen recently; only unambiguous pairings
   feed the first fit (and stand: round 2 re-assigns the ambiguous and unlabeled markers).
3. **Fit** (``Solver.fit``, warm start = the predicted joint state).
4. **Round 2**: a tight gate around the fitted model markers (sigma from each marker's own
   residual history), the same joint assignment; markers that were unseen for a while are
   **re-acquired** with a gate that widens with the time unseen, but only when unambiguous and
   rigidly consistent with the labeled markers of their segment.
5. **Fit** again; **residual-based rejection** (a labeled point far from its model marker is
   dropped and the fit redone) and **loss detection** (a segment whose residuals blow up loses
   its labels and is searched for with wide gates: a counted loss event; its return is a
   counted re-acquisition).
   Between round 2 and fit 2: every rigid group (a segment plus its Dummy-attached children)
   whose markers have all been unseen for ``reacq_after_frames`` is searched about its joint
   centre (``reacquire.search_segment``), partly labeled groups are audited the same way every
   ``audit_frames`` (staggered), and on every frame while their labels leave the segment's pose
   undetermined under a parent that is not (a Ball knee with only LTIB labeled: LANK's prediction is then off by centimetres,
   only the search about the knee finds it; those audits add labels, never move them), and labels
   that break their rigid body's distances are dropped (``_rigid_consistency``: catches swaps). A
   fully labeled group that is a mirror image of its model (distances right, handedness wrong: two
   wrist markers swapped) is audited too. The search
   may take a point held by the *lone* label of another group (nothing rigid confirms it: a heel
   booted on the ankle's point fits its chain to ~1 mm and would otherwise hold the point forever)
   when it labels the whole group or three of its markers rigidly; the robbed segment is then
   predicted from the reference pose. A limb whose top group is lost for good (never tracked since
   the boot, or unseen for 0.25 s) is searched as a chain, proximal first, scored by the fit
   (``chains.py``, ``_search_lost_chains``): a real subject file 20–40 mm off its body, a static pose
   far from neutral. Two markers a half turn exchanges (a wrist pair) are decided by the joint
   prior (``_audit_swaps``): a search that finds their two points and cannot tell their order takes
   them and leaves the order to that audit (``order_ties``); a two-marker group's pair (a foot's heel
   and toe) is audited the same way when its joints sit far from their mean (``_turn_pairs``).
   When round 2 changes nothing, the first fit stands.
6. **Re-initialisation**: a subject with too few labeled markers for ``reinit_after_s`` goes
   back to booting (``boot.py``) from the free points, with its last pose as an extra hypothesis;
   so does one whose root has been unplaced for ``root_lost_reinit_s``, one stuck in a partial
   labeling (``stuck_reinit_s``) and one whose fit turns a joint further than a body can
   (``pose_reinit_deg`` for ``pose_reinit_s``).
7. **After a long gap** (longer than ``gap_boot_s`` and ``max_gap_s`` since the last
   frame: a daemon that fell behind, frames never delivered), a tracked subject is first looked
   for about its last pose (``boot.warm_boot``, ``gap_boots``): the held pose's tight gates would
   label it where it was, not where it is. Tracking goes on as before when that finds nothing.

Points that come with ids (``MarkerFrame.ids`` named by ``MarkerFrame.labels``) skip the
assignment but are gated against the prediction and the fit like any label: a wrong id is
caught, counted (``wrong_ids``) and the point goes back to the pool to be labeled normally.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from vststream.kinematics.forward import forward
from vststream.kinematics.tree import JointType, Skeleton
from vststream.labeling.assign import CHI2_3_999, assign, kabsch
from vststream.labeling.boot import (
    BootConfig,
    SolverLike,
    boot,
    free_root,
    free_roots,
    move_free_segment,
    warm_boot,
)
from vststream.labeling.chains import (
    ChainConfig,
    group_parents,
    prior_cost,
    prior_dofs,
    score_labels,
    search_chain,
)
from vststream.labeling.kernels import (
    nb_all_finite,
    nb_any,
    nb_bad_residuals,
    nb_chain_bookkeeping,
    nb_chain_due,
    nb_chain_groups,
    nb_claim,
    nb_count_false,
    nb_group_selection,
    nb_lone_labels,
    nb_min_joint_cos,
    nb_mirrored,
    nb_observed,
    nb_reacquired,
    nb_reject_limit,
    nb_rigid_check,
    nb_rigid_consistency,
    nb_round1_free,
    nb_round1_rows,
    nb_round2_sigma,
    nb_round2_split,
    nb_same_labels,
    nb_search_lost_segments,
    nb_swap_due,
    nb_tight_sigma,
    nb_update_state,
    nb_valid_points,
)
from vststream.labeling.limbs import (
    HangingFoot,
    HingeRing,
    find_foot,
    find_on_ring,
    hanging_feet,
    hinge_axis,
    hinge_rings,
    joint_centre,
    other_foot_fits,
    swing_shank,
)
from vststream.labeling.predict import Predictor, prediction_sigma
from vststream.labeling.reacquire import (
    CHIRAL_MIN,
    DISTINCT_RATIO,
    MAX_CANDIDATES,
    MAX_COMBINATIONS,
    SEARCH_MAX_ANGLE_RAD,
    cluster_match,
    rigid_groups,
    search_segment_ordered,
)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

#: Points with a coordinate beyond this (mm) are never labeled (absurd input).
MAX_ABS_MM = 1.0e6
#: the search's angle bound as the kernel takes it
_SEARCH_COS_MIN = float(np.cos(SEARCH_MAX_ANGLE_RAD))
#: an empty index array: the forced ids of a subject without any (``nb_round2_split`` reads it only
#: when told there are), no markers to watch (``nb_claim``)
_NO_INDICES = np.zeros(0, dtype=np.int64)
#: Subject states.
BOOTING = 0
TRACKING = 1
#: The labeler's counters kept per subject as well (``Labeler.subject_stats``, the daemon's
#: ``vststream_subject_events_total``): what tells an operator why a subject's quality fell.
SUBJECT_EVENTS = (
    "boots", "boot_attempts", "reinits", "root_reinits", "stuck_reinits", "pose_reinits", "pose_repairs",
    "gap_boots", "gap_boots_found", "lost_events", "reacquisitions", "wrong_ids",
)


@dataclass(frozen=True, slots=True, kw_only=True)
class LabelerConfig:
    """Tuning of the labeler; distances in mm, times in seconds (converted with the rate)."""

    rate_hz: float = 240.0
    #: marker noise floor (sigma, mm); a marker's own COVARIANCE raises it.
    sigma_meas_mm: float = 1.0
    #: round 1: prediction sigma at 240 Hz (scaled by 240 / rate), its growth per unseen frame, cap.
    sigma_pred_mm: float = 6.0
    sigma_growth_mm: float = 3.0
    sigma_cap_mm: float = 40.0
    gate_chi2: float = CHI2_3_999
    ambiguity_ratio: float = 4.0
    #: round 2: sigma floor and factor on a marker's residual RMS history.
    sigma_tight_mm: float = 3.0
    resid_factor: float = 2.5
    #: and a floor of this factor times the subject's running fit RMS.
    subject_rms_factor: float = 1.5
    #: round 1: a marker whose residual RMS history is above this (mm: the model places it that
    #: far off the subject's marker) is gated with at least its round-2 sigma.
    round1_resid_mm: float = 10.0
    #: round 2 widening for markers unseen for a while (re-acquisition), per unseen frame, cap.
    reacq_growth_mm: float = 2.0
    reacq_cap_mm: float = 30.0
    #: a marker unseen this many frames is re-acquired only unambiguously and rigidly consistent.
    reacq_after_frames: int = 3
    #: a group unseen for more than long_lost_frames is searched every long_lost_every frames only.
    long_lost_frames: int = 24
    long_lost_every: int = 3
    #: partly labeled rigid groups are re-searched every this many frames (staggered per group).
    audit_frames: int = 12
    #: lost Free-jointed children: rigid-cluster tolerance (mm) and how far from the prediction (mean, mm).
    free_cluster_tol_mm: float = 30.0
    free_cluster_reach_mm: float = 250.0
    #: ... and so is a Free root (a PiG pelvis) with >= 3 markers, when none is labeled or one label
    #: alone holds it (audited then). Under a Free-jointed thorax it is placed only by the legs while
    #: its markers are hidden, and the fit can leave it 70-140 mm off, beyond every gate and the segment
    #: search: 59993_Frame_SM under 30 % occlusion (seed 0) then had its pelvis in view and
    #: unlabeled for 25 frames at a time, and the subject 45-75 % labeled for 3 s (88.5 % correct
    #: over the take, 99.3 % with this). Fit 2 then starts from the pelvis moved onto its points,
    #: the thorax and head left where they are and the thighs turned as they were
    #: (``boot.move_free_segment``): carried along with the pelvis, RoboSM's thorax (seed 1) ended
    #: 190-440 mm off and was lost for 800 frames.
    root_cluster_search: bool = True
    #: ... and a root held by its one label, when no cluster near the prediction keeps that label,
    #: takes a whole cluster there that does not: the label may be on another marker's point
    #: (RASI on RPSI's, the rest of the pelvis unlabeled: too few markers unlabeled for
    #: ``stuck_reinit_s``). Under the old gap handling (``bench_recovery.py --old-gaps``) every
    #: marker is right in 117 of 120 seeds with it, 115 without. The cluster may be ghosts: when fit
    #: 2 with it leaves residuals over the rejection limit and a fit with the one label back leaves
    #: fewer, the label is put back (``root_match_undo``; counter ``root_matches_undone``).
    root_single_label_match: bool = True
    root_match_undo: bool = True
    #: A foot (two markers) under a hidden shank, its thigh posed, is searched about the knee
    #: (``limbs.py``): two free points at the foot's pair distance that admit an ankle centre at
    #: the shank's length from the knee, within foot_tol_mm. Of several such pairs (the same two
    #: points heel for toe, often) the one nearest its neutral angles at the ankle, if clearly so.
    foot_search: bool = True
    foot_tol_mm: float = 15.0
    #: A Hinge-jointed segment with two or more markers (the demo's tibia, forearm), all of them
    #: unseen for reacq_after_frames, its parent posed by labels of its own: each marker runs on a
    #: circle about the joint's axis, and a single free point on one of them (within ring_tol_mm,
    #: turned at most ring_max_turn_deg from the prediction) is taken when it is the only one
    #: (``limbs.find_on_ring``); the group search about the joint centre needs two.
    ring_search: bool = True
    ring_tol_mm: float = 10.0
    ring_max_turn_deg: float = 90.0
    ring_min_radius_mm: float = 45.0
    #: a labeled Free-jointed child turned more than free_flip_deg from its neutral orientation
    #: relative to its parent (a head labeled back to front) is re-matched every free_flip_every
    #: frames (staggered); a rigid labeling within free_flip_accept_deg of neutral replaces it.
    free_flip_deg: float = 100.0
    free_flip_accept_deg: float = 60.0
    free_flip_every: int = 6
    flip_fit_iterations: int = 30
    #: ... and one held more than free_far_mm from its neutral place on its parent (the files give
    #: a Free joint's translation an SD of 1 m: no prior holds it) is re-matched about its neutral
    #: pose on the same frames; a rigid labeling of unclaimed points within free_cluster_reach_mm
    #: of it, with at least as many markers, replaces its labels. Two subjects close together can
    #: boot with one's head on the other's head (~1 m off), and no residual or gate ever tells
    #: (Sample_SM stress-two seed 4: 200 frames wrong, then unlabeled and held there to the end).
    #: pyCGM's Head hangs off the Pelvis: a trunk bent 45° moves it ~500 mm from neutral, and a
    #: right labeling of 59993's static trial holds it 250-400 mm off (nothing is replaced there).
    free_far_mm: float = 500.0
    #: a one-marker segment is re-acquired by the search only this close to its prediction (mm).
    single_search_mm: float = 60.0
    #: ... and this close once its marker has been unseen for long_lost_frames while its parent or
    #: the parent's parent has a marker labeled (its joint centre placed): with its only marker hidden, a one-marker
    #: segment (pyCGM's humerus, RELB) is posed by its joint prior and the chain, and the fit can
    #: hold it 60-85 mm off for seconds after the marker is back, the marker the single point on its
    #: shell all along (Sample stress-two seed 4: RELB missed while visible in runs of 70-276
    #: frames). Under an unlabeled parent (a hand under a lost forearm) the far bound took a wrist
    #: marker's point for the finger.
    single_search_far_mm: float = 120.0
    #: rigidity tolerance (mm) for a re-acquired marker against labeled markers of its segment.
    rigid_tol_mm: float = 12.0
    #: a labeled point whose residual exceeds max(reject_sigma × sigma, reject_floor_mm) is dropped.
    reject_sigma: float = 4.0
    reject_floor_mm: float = 8.0
    #: rejection rounds (drop the worst labels, refit) before a segment is declared lost.
    reject_rounds: int = 2
    #: a segment whose median residual exceeds this (mm) is declared lost (labels dropped).
    seg_lost_mm: float = 25.0
    #: re-initialise a subject with fewer than this fraction of markers labeled for this long.
    reinit_fraction: float = 0.25
    reinit_after_s: float = 0.25
    #: ... and one whose root segment (the pelvis) has been unplaced this long (s): no label on it,
    #: nor on a segment joined to it without a Free joint (the legs; the demo's Ball-jointed
    #: thorax). A pelvis under a Free-jointed thorax (PiG subject files) is not placed by the
    #: thorax, so once it and the legs are lost they are never found again about where the fit
    #: holds them, however well the thorax and arms track. The boot finds the whole subject again.
    root_lost_reinit_s: float = 1.0
    #: A Free root (the pelvis) with none of its own markers labeled keeps the velocity of its
    #: translation as the fit moves it, rather than none (what an unseen segment gets). A PiG
    #: pelvis under a Free-jointed thorax is then placed only by the legs through the hips, and the
    #: fit, warm started from a pelvis held still, bent the hips and knees to reach the leg markers
    #: rather than carry the pelvis along: RoboSM walking under the target preset, its four pelvis
    #: markers hidden for 0.27 s, fell 150 mm behind and turned its head labels round (seed 1: 2.3 %
    #: of markers wrong, 0.003 % with this). Its rotation stays held.
    root_velocity: bool = True
    #: ... and one with fewer than stuck_fraction of its markers labeled while at least
    #: max(stuck_free_min, stuck_free_ratio × its unlabeled markers) valid points are claimed by
    #: nobody, for stuck_reinit_s: its markers are there to see, and it does not find them.
    stuck_fraction: float = 0.6
    stuck_free_min: int = 8
    stuck_free_ratio: float = 0.75
    stuck_reinit_s: float = 1.0
    #: ... and one whose fit turns any joint (not Free, not Dummy) more than pose_reinit_deg from
    #: its reference orientation for pose_reinit_s: no body does that (walking turns a knee 65°,
    #: fast kicks 87°), a labeling with the pelvis and thorax turned round on the legs does.
    pose_reinit_deg: float = 160.0
    pose_reinit_s: float = 0.5
    #: A fit that turns a joint that far is first refitted with that segment and what hangs on it
    #: started at the reference state; the refit is kept (counter ``pose_repairs``) when it turns
    #: no joint that far and its RMS residual is at most pose_repair_rms_mm worse. A segment held
    #: by one marker (the demo's hand) can sit half turned about the line from its joint to that
    #: marker, the marker where it belongs: the labels are right and only the warm start is wrong,
    #: which re-initialising the whole subject does not mend (its last pose is a boot reference).
    pose_repair: bool = True
    pose_repair_rms_mm: float = 0.5
    #: retry interval of a failed boot (s), doubling with every failed attempt up to boot_retry_max_s.
    boot_retry_s: float = 0.02
    boot_retry_max_s: float = 0.25
    #: fit iterations per round.
    iterations_round1: int = 2
    iterations_round2: int = 2
    alpha: float = 0.7
    boot: BootConfig = field(default_factory=BootConfig)
    #: frame gaps up to this long (s: 24 frames at 240 Hz, 100 at 1 kHz) are extrapolated over
    #: (damped constant velocity, gates widened with the gap); longer ones hold the last pose. 8
    #: frames at 240 Hz held the pose after a 12-frame gap (50 ms: a chain search on a slow machine,
    #: in a daemon that drops what came meanwhile), and a walking subject was 60 mm on, out of every gate.
    max_gap_s: float = 0.1
    #: after a gap of more than gap_boot_s (and max_gap_s), each tracked subject is first
    #: looked for about its last pose (``boot.warm_boot``) within gap_reach_mm_s × the gap's
    #: duration (at least gap_reach_min_mm, at most gap_reach_max_mm); False keeps tracking from the
    #: held pose. Shorter gaps track from the held pose: a warm boot costs tens of ms on a slow
    #: machine, and a daemon dropping frames meanwhile must not find a long gap after every one.
    gap_boot: bool = True
    gap_boot_s: float = 0.1
    gap_reach_mm_s: float = 2500.0
    gap_reach_min_mm: float = 300.0
    gap_reach_max_mm: float = 3000.0
    #: a lost chain of groups (an arm) is searched at most every this many frames: ``chains.py``.
    chain_every: int = 12
    #: longest chain searched (groups: an arm from the clavicle is 4).
    chain_max_groups: int = 4
    #: searches of one chain that change nothing space out, doubling, to at most this (s).
    chain_backoff_max_s: float = 1.0
    #: for this many frames after a boot, audits, searches and flip checks run every frame.
    eager_frames: int = 12
    #: a chain's search result replaces its labels when it scores this much better (mm², chains.py).
    chain_margin_mm2: float = 200.0
    #: the residual a chain marker tracked for chain_history_frames may keep: this factor times its
    #: residual RMS history, at least chain_floor_mm, at most ChainConfig.miss_mm (else miss_mm).
    chain_rms_factor: float = 5.0
    chain_floor_mm: float = 10.0
    #: frames a marker must have been labeled (since the boot) for its history to count.
    chain_history_frames: int = 60
    #: symmetric marker pairs (``_audit_swaps``) are checked every this many frames (staggered),
    #: and re-scored when both come back; fit iterations of each of the two labelings.
    swap_audit_every: int = 24
    swap_iterations: int = 15
    #: a periodic audit that fitted both labelings and kept the current one doubles that pair's
    #: period, up to this many frames; a marker of the pair unlabeled, or an exchange, resets it.
    swap_audit_max_every: int = 240
    #: a periodic audit fits the exchange only when the pair's joints (the current fit) are this many
    #: squared standard deviations from their mean (a forearm turned half round: about 6.5).
    swap_doubt_sd2: float = 2.0
    #: the same for a two-marker group's pair (``_turn_pairs``: a foot's heel and toe), whose
    #: exchange no distance keeps: a walking knee or ankle reaches 2.7, a foot turned round 8.7.
    turn_doubt_sd2: float = 5.0
    #: a chain below a group tracked before is searched only once the group has been lost this long (s).
    chain_lost_s: float = 0.25
    chain: ChainConfig = field(default_factory=ChainConfig)


@dataclass(frozen=True, slots=True, kw_only=True)
class SubjectResult:
    """The labeling of one subject in one frame.

    labels: (M,) index into the frame's points for each template marker, -1 unlabeled.
    fit: the solver's result (``q``, ``seg2world_R``, ...) or None before the first boot.
    tracking: the subject is tracked (False while booting: its pose is the last one).
    """

    labels: IntArray
    fit: Any
    tracking: bool


@dataclass(frozen=True, slots=True, kw_only=True)
class LabelResult:
    subjects: tuple[SubjectResult, ...]
    claimed: BoolArray  # (N,) a subject took the point
    label_ns: int
    solve_ns: int


@dataclass(slots=True)
class _Track:
    name: str
    skel: Skeleton
    solver: SolverLike
    predictor: Predictor
    base_sigma: FloatArray  # (M,) marker noise sigma (mm)
    seg_markers: list[IntArray]
    status: int = BOOTING
    miss: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    resid_ms: FloatArray = field(default_factory=lambda: np.zeros(0))  # running mean square residual
    seg_lost: BoolArray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    fit: Any = None
    bad_frames: int = 0
    #: markers on a root segment, and on segments joined to it without a Free joint (which place it)
    root_markers: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    root_lost_frames: int = 0  # frames in a row with none of them labeled
    stuck_frames: int = 0  # frames in a row stuck in a partial labeling (``LabelerConfig.stuck_fraction``)
    pose_frames: int = 0  # frames in a row with a joint turned past ``LabelerConfig.pose_reinit_deg``
    #: (J,) the segments with a Hinge, HardySpicer or Ball joint, (J,) their parents, and (J, 3, 3)
    #: each one's orientation relative to its parent in the reference pose (``nb_min_joint_cos``)
    joint_seg: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    joint_parent: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    joint_rel0: FloatArray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    next_boot_frame: int = -(10**9)
    booted_once: bool = False
    seg_mask: BoolArray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))  # (S, M)
    has_markers: BoolArray = field(default_factory=lambda: np.zeros(0, dtype=bool))  # (S,)
    groups: list[tuple[int, IntArray]] = field(default_factory=list)  # rigid marker groups (reacquire.py)
    single_markers: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # of one-marker groups
    dof_segment: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (D,) owning segment
    group_start: IntArray = field(default_factory=lambda: np.zeros(1, dtype=np.int64))  # (G+1,) into group_members
    group_members: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # markers of every group
    group_seg: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (G,) each group's segment
    rms_ema: float = 0.0  # running fit RMS of the subject (mm)
    free_children: list[tuple[int, IntArray]] = field(default_factory=list)  # Free non-root segments, >= 3 markers
    free_rel0_R: list[FloatArray] = field(default_factory=list)  # their neutral child-to-parent rotations
    root_clusters: list[tuple[int, IntArray]] = field(default_factory=list)  # Free roots with >= 3 markers
    root_cluster_markers: tuple[int, ...] = ()  # all their markers, as ints (checked every frame)
    hanging_feet: list[HangingFoot] = field(default_factory=list)  # feet under a Ball or Hinge shank (limbs.py)
    hinge_rings: list[HingeRing] = field(default_factory=list)  # Hinge segments searched by one marker (limbs.py)
    ring_lists: tuple[tuple[int, ...], ...] = ()  # each one's segment's markers, as ints (checked every frame)
    pair_a: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # marker pairs on one rigid body
    pair_b: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    pair_d: FloatArray = field(default_factory=lambda: np.zeros(0))  # their model distance (mm)
    #: (S,) segments whose pose was fitted to a label found wrong (a robbed lone label): the
    #: prediction returns them to the reference pose rather than holding the wrong one
    pose_doubt: BoolArray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    group_parent: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (G,) chains.py
    #: marker pairs of one rigid group whose exchange keeps the group's distances, with the
    #: segments whose joint prior scores them (the group's and its parent's): ``_audit_swaps``
    swap_pairs: list[tuple[int, int, IntArray]] = field(default_factory=list)
    swap_priors: list[tuple[IntArray, FloatArray, FloatArray]] = field(default_factory=list)  # chains.prior_dofs
    swap_due: BoolArray = field(default_factory=lambda: np.zeros(0, dtype=bool))  # (P,) audit at once
    swap_a: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (P,) the pairs' markers
    swap_b: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    swap_period: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (P,) frames, 0: the base
    swap_next: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (P,) no periodic audit before
    #: (M,) each marker's swap partner (−1 none; a marker of two pairs has none), and (M,) the
    #: markers a segment search placed with their pair's order in doubt (cleared once flagged due)
    swap_partner: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    swap_turn: BoolArray = field(default_factory=lambda: np.zeros(0, dtype=bool))  # (P,) a _turn_pairs pair
    order_tie: BoolArray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    subtree_dofs: list[IntArray] = field(default_factory=list)  # (S,) DOFs of each segment and its descendants
    subtree: BoolArray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))  # (S, S) _subtrees
    #: (S,) segments whose labels this frame's searches or audits changed: the pose they jump to is
    #: no velocity, so their subtrees' velocity is not extrapolated (``_update_state``)
    reposed: BoolArray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    seen_frames: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (M,) frames labeled since the boot
    vouched: BoolArray = field(default_factory=lambda: np.zeros(0, dtype=bool))  # (M,) placed by a chain search
    any_vouched: bool = False  # vouched.any(), kept by _update_state
    boot_fails: int = 0  # boot attempts that failed in a row (their retry interval doubles)
    jumped: bool = False  # a chain search re-posed a limb this frame (the predictor restarts)
    eager_until: int = 0  # audits and searches run every frame until this frame (right after a boot)
    chain_next: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (G,) next chain search
    chain_fail: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (G,) searches in vain
    q_zero: FloatArray = field(default_factory=lambda: np.zeros(0))  # (D,) the reference joint state
    #: (3 R,) the translation DOFs of its Free roots (``LabelerConfig.root_velocity``)
    root_trans_dofs: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    #: this subject's share of the labeler's counters named in ``SUBJECT_EVENTS``
    events: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SUBJECT_EVENTS, 0))
    no_skip: BoolArray = field(default_factory=lambda: np.zeros(0, dtype=bool))  # (M,) all False (nb_observed)


def _on_points(labels: IntArray, idx: IntArray) -> IntArray:
    """A boot's labels (indices into ``points[idx]``) as indices into ``points``; -1 stays -1."""
    out: IntArray = np.where(labels >= 0, idx[np.maximum(labels, 0)], -1).astype(np.int64)
    return out


def _stack(parts: list[tuple[FloatArray, FloatArray]]) -> tuple[FloatArray, FloatArray]:
    """The rows of every tracked subject, one after another: (positions (k, 3), sigmas (k,))."""
    if len(parts) == 1:
        return parts[0]  # one subject: its own arrays (fresh each frame), no copy
    return np.concatenate([p for p, _ in parts]), np.concatenate([s for _, s in parts])


def _at_reference(t: _Track, q: FloatArray, seg: int) -> FloatArray:
    """A copy of ``q`` with ``seg`` and what hangs on it at the reference state."""
    out = q.copy()
    sub = t.subtree_dofs[seg]
    out[sub] = t.q_zero[sub]
    return out


def _relabel(lab: IntArray, sm: IntArray, had: IntArray, new: IntArray, taken: BoolArray) -> None:
    """Markers ``sm`` relabeled from ``had`` to ``new``, the points' claims moved with them."""
    taken[had[had >= 0]] = False
    lab[sm] = new
    taken[new[new >= 0]] = True


def _moved_onto(skel: Skeleton, q: FloatArray, seg: int, pred: FloatArray, points: FloatArray,
                new: IntArray) -> FloatArray:
    """``q`` with the Free segment ``seg`` moved rigidly from its predicted markers ``pred`` onto
    the points labeled ``new`` (``boot.move_free_segment``)."""
    ok = new >= 0
    rot, tr = kabsch(pred[ok], points[new[ok]])
    return move_free_segment(skel, q, seg, rot, tr)


def _base_sigma(skel: Skeleton, floor: float) -> FloatArray:
    tr = np.trace(skel.marker_covariance, axis1=1, axis2=2) / 3.0
    tr = np.where(np.isfinite(tr) & (tr > 0), tr, 1.0)
    # Vicon COVARIANCE entries are often normalised (1 = default); treat them as mm² over the floor.
    out: FloatArray = np.maximum(np.sqrt(tr), floor)
    return out


def _root_placing_markers(skel: Skeleton) -> IntArray:
    """Markers whose labels place a root segment: on the root, or on a segment whose joints up to
    the root are none of them Free (a Free joint's translation lets the root sit anywhere)."""
    placed = np.zeros(skel.n_segments, dtype=bool)
    for s in range(skel.n_segments):
        a = s
        while skel.parent[a] >= 0 and int(skel.joint_type[a]) != int(JointType.FREE):
            a = int(skel.parent[a])
        placed[s] = skel.parent[a] < 0
    return np.flatnonzero(placed[skel.marker_segment]).astype(np.int64)


def _subtrees(skel: Skeleton) -> BoolArray:
    """(S, S): row s marks segment s and its descendants."""
    out = np.zeros((skel.n_segments, skel.n_segments), dtype=bool)
    for s in range(skel.n_segments):
        segs = [s]
        k = 0
        while k < len(segs):
            segs.extend(int(c) for c in np.flatnonzero(skel.parent == segs[k]))
            k += 1
        out[s, segs] = True
    return out


def _subtree_dofs(skel: Skeleton) -> list[IntArray]:
    dof_segment = np.repeat(np.arange(skel.n_segments), skel.dof_count)
    return [np.flatnonzero(row[dof_segment]).astype(np.int64) for row in _subtrees(skel)]


def _swap_pairs(skel: Skeleton, groups: list[tuple[int, IntArray]], ref: FloatArray,
                tol_mm: float) -> list[tuple[int, int, IntArray]]:
    """Marker pairs (a, b) of one rigid group that a half turn about an axis through the group's
    joint centre could exchange: equally far from the centre, equally far from every other marker
    of the group."""
    centres = forward(skel, skel.zero_state()).joint2world_t[0]
    out: list[tuple[int, int, IntArray]] = []
    for s, gm in groups:
        c = centres[s]
        for x in range(gm.size):
            for y in range(x + 1, gm.size):
                a, b = int(gm[x]), int(gm[y])
                if abs(float(np.linalg.norm(ref[a] - c)) - float(np.linalg.norm(ref[b] - c))) > tol_mm:
                    continue
                others = [int(o) for o in gm if o not in (a, b)]
                if others:
                    da = np.linalg.norm(ref[others] - ref[a], axis=1)
                    db = np.linalg.norm(ref[others] - ref[b], axis=1)
                    if float(np.abs(da - db).max()) > tol_mm:
                        continue
                p = int(skel.parent[s])
                segs = np.array([s] + ([p] if p >= 0 else []), dtype=np.int64)
                out.append((a, b, segs))
    return out


def _turn_pairs(skel: Skeleton, groups: list[tuple[int, IntArray]],
                have: list[tuple[int, int, IntArray]]) -> list[tuple[int, int, IntArray]]:
    """The marker pair of every two-marker rigid group that is not a swap pair (a foot's heel and
    toe, a thigh's THI and KNE). No distance keeps their exchange, but a segment turned round with
    its leg fitted loosely around it can hold it at residuals under the rejection limits (RoboSM's
    foot booted heel on toe: 8-19 mm down the leg, the foot turned 143° on its shank). Audited
    like the swap pairs (``_audit_swaps``), when the fit turns their joints ``turn_doubt_sd2``."""
    seen = {(a, b) for a, b, _ in have}
    out: list[tuple[int, int, IntArray]] = []
    for s, gm in groups:
        if gm.size != 2 or (int(gm[0]), int(gm[1])) in seen:
            continue
        p = int(skel.parent[s])
        out.append((int(gm[0]), int(gm[1]), np.array([s] + ([p] if p >= 0 else []), dtype=np.int64)))
    return out


def _swap_partners(n_markers: int, pairs: list[tuple[int, int, IntArray]]) -> IntArray:
    """(M,) each marker's swap partner, −1 for none and for a marker in more than one pair (its
    order with either is not a single exchange)."""
    out = np.full(n_markers, -1, dtype=np.int64)
    count = np.zeros(n_markers, dtype=np.int64)
    for a, b, _ in pairs:
        out[a], out[b] = b, a
        count[a] += 1
        count[b] += 1
    out[count > 1] = -1
    return out


class Labeler:
    """Labels and fits one or more subjects per frame (see the module docstring)."""

    def __init__(
        self,
        subjects: Sequence[tuple[str, Skeleton]],
        solver_factory: Callable[[Skeleton], SolverLike],
        config: LabelerConfig | None = None,
    ) -> None:
        self.config = config or LabelerConfig()
        self._solver_factory = solver_factory
        self.tracks: list[_Track] = [self._make_track(n, s) for n, s in subjects]
        self.stats: dict[str, int] = {
            "frames": 0,
            "boots": 0,
            "boot_attempts": 0,
            "lost_events": 0,
            "reacquisitions": 0,
            "reinits": 0,
            "root_reinits": 0,
            "stuck_reinits": 0,
            "pose_reinits": 0,
            "pose_repairs": 0,
            "wrong_ids": 0,
            "rejected": 0,
            "absurd_points": 0,
            "segment_searches_found": 0,
            "free_flips": 0,
            "free_far": 0,
            "singles_far": 0,
            "singles_far_dropped": 0,
            "rigid_drops": 0,
            "audit_relabels": 0,
            "lone_labels_taken": 0,
            "chain_searches": 0,
            "chain_searches_found": 0,
            "swaps_fixed": 0,
            "swap_audits": 0,
            "root_matches_undone": 0,
            "ring_searches_found": 0,
            "order_ties": 0,
            "gap_boots": 0,
            "gap_boots_found": 0,
        }
        self._frame_index = 0
        self._pose_cos = float(np.cos(np.radians(self.config.pose_reinit_deg)))
        self._chain_ns = 0  # fit time inside this frame's chain searches (counted as solve time)
        self._last_frame: int | None = None

    # -- subjects -------------------------------------------------------------------------
    def _make_track(self, name: str, skel: Skeleton) -> _Track:
        seg_markers = [np.flatnonzero(skel.marker_segment == s).astype(np.int64) for s in range(skel.n_segments)]
        m = skel.n_markers
        seg_mask = skel.marker_segment[None, :] == np.arange(skel.n_segments)[:, None]
        groups = rigid_groups(skel)
        pa: list[int] = []
        pb: list[int] = []
        for _, gm in groups:
            for x in range(gm.size):
                for y in range(x + 1, gm.size):
                    pa.append(int(gm[x]))
                    pb.append(int(gm[y]))
        # distances on the rigid body, from the reference pose (a group turns as one)
        ref = forward(skel, skel.zero_state()).markers[0]
        free_children = [
            (s, np.flatnonzero(skel.marker_segment == s).astype(np.int64))
            for s in range(skel.n_segments)
            if int(skel.parent[s]) >= 0 and int(skel.joint_type[s]) == 6 and int((skel.marker_segment == s).sum()) >= 3
        ]
        root_clusters = [(r, np.flatnonzero(skel.marker_segment == r).astype(np.int64)) for r in free_roots(skel)
                         if int((skel.marker_segment == r).sum()) >= 3]
        ref_poses = forward(skel, skel.zero_state())
        ref_R = ref_poses.seg2world_R[0]
        free_rel0_R = [ref_R[int(skel.parent[c])].T @ ref_R[c] for c, _ in free_children]
        pair_a = np.asarray(pa, dtype=np.int64)
        pair_b = np.asarray(pb, dtype=np.int64)
        pair_d = np.linalg.norm(ref[pair_a] - ref[pair_b], axis=1) if pa else np.zeros(0)
        sym = _swap_pairs(skel, groups, ref, self.config.rigid_tol_mm)
        joint_seg = np.array([s for s in range(skel.n_segments) if int(skel.parent[s]) >= 0
                              and int(skel.joint_type[s]) not in (JointType.DUMMY, JointType.FREE)], dtype=np.int64)
        joint_parent = skel.parent[joint_seg].astype(np.int64)
        joint_rel0 = np.ascontiguousarray(np.einsum("jki,jkl->jil", ref_R[joint_parent], ref_R[joint_seg]))
        turn = _turn_pairs(skel, groups, sym)
        pairs = sym + turn
        rings = hinge_rings(skel, self.config.ring_min_radius_mm) if self.config.ring_search else []
        return _Track(
            name=name,
            free_children=free_children,
            free_rel0_R=free_rel0_R,
            root_clusters=root_clusters,
            root_cluster_markers=tuple(int(m) for _, sm in root_clusters for m in sm),
            hanging_feet=hanging_feet(skel) if self.config.foot_search else [],
            hinge_rings=rings,
            ring_lists=tuple(tuple(int(m) for m in seg_markers[r.seg]) for r in rings),
            pair_a=pair_a,
            pair_b=pair_b,
            pair_d=pair_d,
            skel=skel,
            solver=self._solver_factory(skel),
            predictor=Predictor(skel, alpha=self.config.alpha, max_gap=self._max_gap_frames()),
            base_sigma=_base_sigma(skel, self.config.sigma_meas_mm),
            seg_markers=seg_markers,
            miss=np.full(m, 10**6, dtype=np.int64),
            resid_ms=np.full(m, self.config.sigma_tight_mm**2),
            seg_lost=np.zeros(skel.n_segments, dtype=bool),
            pose_doubt=np.zeros(skel.n_segments, dtype=bool),
            q_zero=np.asarray(skel.zero_state(), dtype=np.float64).reshape(-1),
            no_skip=np.zeros(m, dtype=bool),
            seg_mask=seg_mask,
            has_markers=seg_mask.any(axis=1),
            groups=groups,
            single_markers=np.array([int(gm[0]) for _, gm in groups if gm.size == 1], dtype=np.int64),
            root_markers=_root_placing_markers(skel),
            root_trans_dofs=np.array([int(skel.dof_start[r]) + k for r in free_roots(skel) for k in (3, 4, 5)],
                                     dtype=np.int64),
            group_parent=group_parents(skel, groups),
            chain_next=np.zeros(len(groups), dtype=np.int64),
            chain_fail=np.zeros(len(groups), dtype=np.int64),
            seen_frames=np.zeros(m, dtype=np.int64),
            vouched=np.zeros(m, dtype=bool),
            swap_pairs=pairs,
            subtree_dofs=_subtree_dofs(skel),
            subtree=_subtrees(skel),
            reposed=np.zeros(skel.n_segments, dtype=bool),
            swap_priors=[prior_dofs(skel, segs) for _, _, segs in pairs],
            swap_due=np.zeros(len(pairs), dtype=bool),
            swap_a=np.array([a for a, _, _ in pairs], dtype=np.int64),
            swap_b=np.array([b for _, b, _ in pairs], dtype=np.int64),
            swap_period=np.zeros(len(pairs), dtype=np.int64),
            swap_next=np.zeros(len(pairs), dtype=np.int64),
            swap_partner=_swap_partners(m, sym),
            joint_seg=joint_seg,
            joint_parent=joint_parent,
            joint_rel0=joint_rel0,
            swap_turn=np.array([False] * len(sym) + [True] * len(turn), dtype=bool),
            order_tie=np.zeros(m, dtype=bool),
            group_start=np.cumsum([0] + [gm.size for _, gm in groups]).astype(np.int64),
            group_members=np.concatenate([gm for _, gm in groups] + [np.zeros(0, dtype=np.int64)]).astype(np.int64),
            group_seg=np.array([sg for sg, _ in groups], dtype=np.int64),
            dof_segment=np.repeat(np.arange(skel.n_segments), skel.dof_count).astype(np.int64),
        )

    def set_rate(self, rate_hz: float) -> None:
        """Convert times with this capture rate (Hz) from the next frame on."""
        self.config = replace(self.config, rate_hz=float(rate_hz))
        for t in self.tracks:
            t.predictor.max_gap = self._max_gap_frames()  # the one limit step() reads too

    def _max_gap_frames(self) -> int:
        """``max_gap_s`` in frames at the current rate (at least 1)."""
        return max(1, round(self.config.max_gap_s * self.config.rate_hz))

    def replace_subject(self, name: str, skel: Skeleton) -> None:
        """Swap a subject's model (calibration); it boots again on the new model."""
        for i, t in enumerate(self.tracks):
            if t.name == name:
                self.tracks[i] = self._make_track(name, skel)
                self.tracks[i].events = t.events  # counted since start, as the metrics are
                return
        raise KeyError(f"no subject named {name!r}")

    # -- one frame ------------------------------------------------------------------------
    def _frames_since(self, frame: int | None) -> int:
        """Capture frames since the last step (1 when frame numbers are unknown or go backwards)."""
        if frame is None or self._last_frame is None:
            return 1
        g = int(frame) - int(self._last_frame)
        return g if g >= 1 else 1

    def step(
        self,
        points: FloatArray,
        *,
        frame: int | None = None,
        forced: Sequence[IntArray | None] | None = None,
    ) -> LabelResult:
        """Label one frame. points: (N, 3) mm; forced: per subject (M,) point index from ids, -1 none."""
        t0 = time.perf_counter_ns()
        solve_ns = 0
        self._chain_ns = 0
        cfg = self.config
        points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        n = points.shape[0]
        since = self._frames_since(frame)
        max_gap = self.tracks[0].predictor.max_gap if self.tracks else self._max_gap_frames()
        gap = since if since <= max_gap else 1  # longer: the held pose (and a warm boot first)
        self._last_frame = frame
        self._frame_index += 1
        self.stats["frames"] += 1
        valid, n_bad = nb_valid_points(points, MAX_ABS_MM)
        if n_bad:
            self.stats["absurd_points"] += n_bad
        claimed: BoolArray = ~valid
        rate_scale = 240.0 / max(cfg.rate_hz, 1.0)
        labels: list[IntArray] = [np.full(t.skel.n_markers, -1, dtype=np.int64) for t in self.tracks]
        forced_l: list[IntArray | None] = list(forced) if forced is not None else [None] * len(self.tracks)

        tracked = [i for i, t in enumerate(self.tracks) if t.status == TRACKING]
        if since > max(max_gap, cfg.gap_boot_s * cfg.rate_hz) and cfg.gap_boot and n:
            # ---- a long gap: each tracked subject looked for about its last pose first
            found: list[int] = []
            for i in tracked:
                blab, ns = self._gap_boot(self.tracks[i], points, claimed, since)
                solve_ns += ns
                if blab is not None:
                    labels[i] = blab
                    claimed[blab[blab >= 0]] = True
                    found.append(i)
            tracked = [i for i in tracked if i not in found]
        # ---- prediction
        preds: dict[int, tuple[FloatArray, FloatArray]] = {}
        for i in tracked:
            p = self.tracks[i].predictor.predict(gap)
            preds[i] = (p.q, p.markers)
        # ---- forced (id) pairs: gate against the prediction
        for i in tracked:
            f = forced_l[i]
            if f is None:
                continue
            t = self.tracks[i]
            ok = (f >= 0) & (f < n)
            ok[ok] &= valid[f[ok]] & ~claimed[f[ok]]
            idx = np.flatnonzero(ok)
            if idx.size:
                sig = prediction_sigma(
                    t.base_sigma[idx], np.minimum(t.miss[idx], 10**4) * gap,
                    sigma_pred_mm=cfg.sigma_pred_mm * rate_scale * 2.0,
                    growth_mm=cfg.sigma_growth_mm * rate_scale, cap_mm=cfg.sigma_cap_mm * 2.0,
                )
                d2 = np.sum((points[f[idx]] - preds[i][1][idx]) ** 2, axis=1) / sig**2
                good = d2 < cfg.gate_chi2
                self._count(t, "wrong_ids", int((~good).sum()))
                take = idx[good]
                labels[i][take] = f[take]
                claimed[f[take]] = True
        # ---- round 1: wide, joint over the tracked subjects
        rows_s: list[int] = []
        rows_m: list[IntArray] = []
        for i in tracked:
            # markers unseen for a while are re-acquired in round 2 / the group search, never with
            # a wide round-1 gate (that is where a ghost next to a hidden segment gets taken)
            free_m = nb_round1_free(labels[i], self.tracks[i].miss, cfg.reacq_after_frames)
            rows_s.append(i)
            rows_m.append(free_m)
        amb1: dict[int, BoolArray] = {i: np.zeros(self.tracks[i].skel.n_markers, dtype=bool) for i in tracked}
        if tracked and n:
            parts = []
            for i, m in zip(rows_s, rows_m, strict=True):
                t = self.tracks[i]
                parts.append(nb_round1_rows(
                    preds[i][1], m, t.base_sigma, t.any_vouched, t.vouched, t.resid_ms, cfg.sigma_tight_mm, t.miss,
                    gap, cfg.sigma_pred_mm * rate_scale * gap, cfg.sigma_growth_mm * rate_scale, cfg.sigma_cap_mm,
                    float(t.rms_ema), cfg.subject_rms_factor, cfg.resid_factor, cfg.round1_resid_mm**2,
                ))
            pred_rows, sig_rows = _stack(parts)
            a = assign(pred_rows, sig_rows, points, gate=cfg.gate_chi2, ratio=cfg.ambiguity_ratio, available=~claimed)
            o = 0
            for i, m in zip(rows_s, rows_m, strict=True):
                labels[i][m] = a.col[o : o + m.size]
                amb1[i][m] = a.ambiguous[o : o + m.size]
                o += m.size
        # ---- fit 1
        fits1: dict[int, Any] = {}
        for i in tracked:
            t = self.tracks[i]
            obs = nb_observed(labels[i], amb1[i], points)
            ts = time.perf_counter_ns()
            fits1[i] = t.solver.fit(obs, preds[i][0], iterations=cfg.iterations_round1)
            solve_ns += time.perf_counter_ns() - ts
        # ---- round 2: tight around the fit, widened for long-unseen markers (re-acquisition)
        claimed2: BoolArray = claimed.copy()  # ids that passed the first gate stay claimed; round-1 labels are redone
        for i in tracked:
            f = forced_l[i]
            if f is None:
                continue
            t = self.tracks[i]
            lab = labels[i]
            fm = np.flatnonzero((f >= 0) & (lab == f) & (lab >= 0))
            if fm.size:
                x = np.asarray(fits1[i].model_markers)[fm]
                sig = self._tight_sigma(t, fm)
                d2 = np.sum((points[lab[fm]] - x) ** 2, axis=1) / (2.0 * sig) ** 2
                bad = fm[d2 >= cfg.gate_chi2]
                if bad.size:
                    self._count(t, "wrong_ids", int(bad.size))
                    claimed2[lab[bad]] = False
                    lab[bad] = -1
        # unambiguous round-1 labels stand (the residual test after the fit is as tight as the
        # round-2 gate); round 2 re-assigns the ambiguous and unlabeled markers only
        used1: dict[int, IntArray] = {}
        rows_s = []
        rows_m = []
        for i in tracked:
            f = forced_l[i]
            used1[i], redo = nb_round2_split(labels[i], amb1[i], f if f is not None else _NO_INDICES, f is not None,
                                             claimed2)
            rows_s.append(i)
            rows_m.append(redo)
        if tracked and n and sum(m.size for m in rows_m):
            pred_rows, sig_rows = _stack([
                (np.asarray(fits1[i].model_markers)[m], self._round2_sigma(self.tracks[i], m))
                for i, m in zip(rows_s, rows_m, strict=True)
            ])
            a = assign(pred_rows, sig_rows, points, gate=cfg.gate_chi2, ratio=cfg.ambiguity_ratio, available=~claimed2)
            o = 0
            for i, m in zip(rows_s, rows_m, strict=True):
                col = a.col[o : o + m.size].copy()
                amb = a.ambiguous[o : o + m.size]
                t = self.tracks[i]
                # re-acquisitions: only unambiguous and rigidly consistent
                reacq, n_reacq = nb_reacquired(col, t.miss, m, cfg.reacq_after_frames)
                if n_reacq:
                    col[reacq & amb] = -1
                    labels[i][m] = col
                    self._rigid_check(t, labels[i], points, m[reacq & ~amb], pred_rows[o : o + m.size][reacq & ~amb])
                else:
                    labels[i][m] = col
                o += m.size
        # ---- segment re-acquisition: groups lost at the start of the frame are searched about their
        # joint centres (pose-independent, rigid); round-2 labels stand only when the search finds nothing
        flipped: set[int] = set()  # tracks whose Free child was turned round: fit 2 runs long
        far: dict[int, IntArray] = {}  # one-marker groups found far off (``_far_singles``): fit 2 runs long
        chain_q: dict[int, FloatArray] = {}  # tracks whose lost chain was found: fit 2 starts from its fit
        root_swaps: dict[int, list[tuple[IntArray, IntArray]]] = {}  # roots' single labels replaced: (markers, had)
        if tracked and n:
            taken = claimed2.copy()
            for i in tracked:
                nb_claim(labels[i], taken, _NO_INDICES)
            for i in tracked:
                before = labels[i].copy()
                # a root with all its markers labeled has nothing to search: the common case
                if self.tracks[i].free_children or any(labels[i][m] < 0 for m in self.tracks[i].root_cluster_markers):
                    swaps: list[tuple[IntArray, IntArray]] = []
                    q_root = self._search_free_children(self.tracks[i], labels[i], fits1[i], points, taken, swaps)
                    if swaps:
                        root_swaps[i] = swaps
                    if q_root is not None:
                        chain_q[i] = q_root
                    flip, q_far = self._check_free_flips(self.tracks[i], labels[i], fits1[i], points, taken,
                                                         chain_q.get(i))
                    if flip:
                        flipped.add(i)
                    if q_far is not None:
                        chain_q[i] = q_far
                n_found = self.stats["segment_searches_found"]
                self._search_lost_segments(self.tracks[i], labels[i], fits1[i], points, taken)
                if self.stats["segment_searches_found"] != n_found and cfg.single_search_far_mm > cfg.single_search_mm:
                    far_m = self._far_singles(self.tracks[i], before, labels[i], fits1[i], points)
                    if far_m.size:
                        far[i] = far_m
                        self.stats["singles_far"] += int(far_m.size)
                if self.tracks[i].hanging_feet:
                    others = [(self.tracks[j], fits1[j], labels[j]) for j in tracked if j != i]
                    q_foot = self._search_hanging_feet(self.tracks[i], labels[i], fits1[i], points, taken, others)
                    if q_foot is not None:
                        chain_q[i] = q_foot
                if self.tracks[i].hinge_rings:
                    q_ring = self._search_hinge_rings(self.tracks[i], labels[i], fits1[i], points, taken, chain_q.get(i))
                    if q_ring is not None:
                        chain_q[i] = q_ring
                q_chain = self._search_lost_chains(self.tracks[i], labels[i], fits1[i], points, taken)
                if q_chain is None:
                    q_chain = self._audit_swaps(self.tracks[i], labels[i], fits1[i], points)
                if q_chain is not None:
                    chain_q[i] = q_chain
                if not nb_same_labels(labels[i], before):
                    t = self.tracks[i]
                    t.reposed[t.skel.marker_segment[labels[i] != before]] = True
        # ---- rigidity: labels on one rigid body must keep their model distances (catches swaps)
        for i in tracked:
            self._rigid_consistency(self.tracks[i], labels[i], points)
        # ---- fit 2 + rejection + segment loss
        fits2: dict[int, Any] = {}
        min_cos: dict[int, float] = {}
        for i in tracked:
            t = self.tracks[i]
            lab = labels[i]
            q_ref = np.asarray(fits1[i].q)
            if i in chain_q:
                q_ref = chain_q[i]  # the arm found by the chain search is posed there, not at fit 1
            if forced_l[i] is None and nb_same_labels(lab, used1[i]):
                fit = fits1[i]  # round 2 changed nothing: the first fit stands
            else:
                ts = time.perf_counter_ns()
                it2 = cfg.flip_fit_iterations if i in flipped or i in far else cfg.iterations_round2
                fit = self._fit_labels(t, lab, points, q_ref, it2)
                if i in flipped:
                    q_ref = np.asarray(fit.q)  # the turned child's new pose is the reference
                solve_ns += time.perf_counter_ns() - ts
            limit = nb_reject_limit(t.base_sigma, t.resid_ms, float(t.rms_ema), cfg.sigma_tight_mm, cfg.subject_rms_factor,
                                    cfg.resid_factor, float(cfg.reject_sigma), float(cfg.reject_floor_mm))
            if i in far and nb_bad_residuals(lab, np.asarray(fit.residuals, dtype=np.float64), limit)[1]:
                lab[far[i]] = -1  # the far point does not fit: fit 2 as without it
                self.stats["singles_far_dropped"] += int(far[i].size)
                ts = time.perf_counter_ns()
                fit = self._fit_labels(t, lab, points, q_ref, cfg.iterations_round2)
                solve_ns += time.perf_counter_ns() - ts
            if i in root_swaps and cfg.root_match_undo:
                ts = time.perf_counter_ns()
                fit, q_ref = self._undo_root_match(t, lab, points, fit, q_ref, np.asarray(fits1[i].q), limit,
                                                   root_swaps[i], [labels[j] for j in tracked if j != i])
                solve_ns += time.perf_counter_ns() - ts
            # residual-based rejection, worst first: one bad label spreads residual over its chain,
            # so drop the worst offenders and refit from the first fit before judging the rest
            for _ in range(cfg.reject_rounds):
                res = np.asarray(fit.residuals, dtype=np.float64)
                bad, n_bad = nb_bad_residuals(lab, res, limit)
                if not n_bad:
                    break
                worst = bad & (res >= 0.7 * float(res[bad].max()))
                self.stats["rejected"] += int(worst.sum())
                lab[worst] = -1
                ts = time.perf_counter_ns()
                fit = self._fit_labels(t, lab, points, q_ref, cfg.iterations_round2)
                solve_ns += time.perf_counter_ns() - ts
            res = np.asarray(fit.residuals, dtype=np.float64)
            bad, n_bad = nb_bad_residuals(lab, res, limit)
            if n_bad:
                # segments whose residuals still blow up: lost (labels dropped, searched for next frames)
                for s in np.unique(t.skel.marker_segment[bad]):
                    sm = t.seg_markers[int(s)]
                    sl = sm[lab[sm] >= 0]
                    if sl.size and float(np.median(res[sl])) > cfg.seg_lost_mm:
                        lab[sm] = -1
                        t.miss[sm] = np.maximum(t.miss[sm], cfg.reacq_after_frames + 10)
                        if not t.seg_lost[int(s)]:
                            t.seg_lost[int(s)] = True
                            self._count(t, "lost_events")
                rej = bad & (lab >= 0)
                self.stats["rejected"] += int(rej.sum())
                lab[rej] = -1
                ts = time.perf_counter_ns()
                fit = self._fit_labels(t, lab, points, np.asarray(fits1[i].q), cfg.iterations_round2)
                solve_ns += time.perf_counter_ns() - ts
            # the pose test's smallest joint cosine, once per frame (used below)
            cos = nb_min_joint_cos(np.asarray(fit.seg2world_R, dtype=np.float64), t.joint_seg, t.joint_parent,
                                   t.joint_rel0) if t.joint_seg.size else 1.0
            if cfg.pose_repair and cos < self._pose_cos:
                ts = time.perf_counter_ns()
                fit, cos = self._repair_turned(t, lab, points, fit, cos)
                solve_ns += time.perf_counter_ns() - ts
            fits2[i] = fit
            min_cos[i] = cos
        # ---- state update, claims, subject health
        n_labeled: dict[int, int] = {}
        for i in tracked:
            t = self.tracks[i]
            lab = labels[i]
            fit = fits2[i]
            n_lab, root_seen = nb_claim(lab, claimed, t.root_markers)
            n_labeled[i] = n_lab
            self._update_state(t, lab, fit, gap)
            frac = n_lab / lab.size if lab.size else 0.0
            if frac < cfg.reinit_fraction:
                t.bad_frames += 1
            else:
                t.bad_frames = 0
            if t.root_markers.size and not root_seen:
                t.root_lost_frames += 1
            else:
                t.root_lost_frames = 0
            root_lost = t.root_lost_frames > cfg.root_lost_reinit_s * cfg.rate_hz
            if t.bad_frames > cfg.reinit_after_s * cfg.rate_hz or root_lost:
                self._reinit(t, "root_reinits" if root_lost else None)
        # a subject that leaves many visible points unclaimed while most of its markers are unlabeled
        # is stuck in a partial labeling no search gets out of: it boots again
        n_free = nb_count_false(claimed)
        for i in tracked:
            t = self.tracks[i]
            if t.status != TRACKING:
                continue
            n_un = labels[i].size - n_labeled[i]
            if (n_un > (1.0 - cfg.stuck_fraction) * labels[i].size
                    and n_free >= max(cfg.stuck_free_min, cfg.stuck_free_ratio * n_un)):
                t.stuck_frames += 1
            else:
                t.stuck_frames = 0
            if t.stuck_frames > cfg.stuck_reinit_s * cfg.rate_hz:
                self._reinit(t, "stuck_reinits")
                continue
            # a fit that turns a joint further than any body can has labels no audit undoes
            # (the pelvis and thorax turned round on the legs): it boots again
            if min_cos[i] < self._pose_cos:
                t.pose_frames += 1
            else:
                t.pose_frames = 0
            if t.pose_frames > cfg.pose_reinit_s * cfg.rate_hz:
                self._reinit(t, "pose_reinits")
        # ---- boot / re-initialise the others from the free points
        for i, t in enumerate(self.tracks):
            if t.status == TRACKING:
                continue
            blab, _, ns = self._try_boot(t, points, claimed, valid, forced_l[i])
            solve_ns += ns
            if blab is not None:
                labels[i] = blab
                claimed[blab[blab >= 0]] = True
        results = tuple(
            SubjectResult(labels=labels[i], fit=t.fit, tracking=t.status == TRACKING) for i, t in enumerate(self.tracks)
        )
        solve_ns += self._chain_ns
        total = time.perf_counter_ns() - t0
        return LabelResult(subjects=results, claimed=claimed & valid, label_ns=max(total - solve_ns, 0), solve_ns=solve_ns)

    # -- helpers --------------------------------------------------------------------------
    def _tight_sigma(self, t: _Track, m: IntArray) -> FloatArray:
        cfg = self.config
        return nb_tight_sigma(np.ascontiguousarray(m, dtype=np.int64), t.base_sigma, t.resid_ms, float(t.rms_ema),
                              cfg.sigma_tight_mm, cfg.subject_rms_factor, cfg.resid_factor)

    def _round2_sigma(self, t: _Track, m: IntArray) -> FloatArray:
        cfg = self.config
        return nb_round2_sigma(np.ascontiguousarray(m, dtype=np.int64), t.skel.marker_segment, t.skel.n_segments,
                               t.miss, t.base_sigma, t.resid_ms, float(t.rms_ema), cfg.sigma_tight_mm,
                               cfg.subject_rms_factor, cfg.resid_factor, cfg.reacq_growth_mm, cfg.reacq_cap_mm)

    def _rigid_check(self, t: _Track, lab: IntArray, points: FloatArray, new: IntArray, pred: FloatArray) -> None:
        """Drop re-acquired labels that break their segment's rigid distances; a re-acquired
        marker alone on its segment stays only inside the tight (unwidened) gate."""
        cfg = self.config
        # a segment whose labeled markers already sit X mm off the model (an uncalibrated thorax)
        # tolerates distance errors of that size in a marker coming back
        nb_rigid_check(lab, points, np.ascontiguousarray(new, dtype=np.int64), np.ascontiguousarray(pred),
                       self._tight_sigma(t, new), t.skel.marker_segment, t.skel.marker_local, t.resid_ms,
                       float(cfg.gate_chi2), float(cfg.rigid_tol_mm))

    def _search_free_children(self, t: _Track, lab: IntArray, fit: Any, points: FloatArray,
                              taken: BoolArray, root_swaps: list[tuple[IntArray, IntArray]] | None = None,
                              ) -> FloatArray | None:
        """A lost Free-jointed child (pyCGM's Thorax, Head: no fixed joint centre) is found by a
        rigid-cluster match of its markers near where the chain predicts it, or else near its
        neutral pose on its parent; a partly labeled one is audited (markers added, never moved,
        but a single label may be replaced by a match about the neutral pose);
        so is a Free root, audited only while one label holds it
        (``LabelerConfig.root_cluster_search``), whose label a whole cluster near the prediction
        may replace (``root_single_label_match``). Returns, when a root or a child found about its
        neutral pose was relabeled, the first fit's state with that segment moved onto its points
        (``boot.move_free_segment``): fit 2 starts there. A root's single label so replaced is
        appended to ``root_swaps`` as (markers, labels before) for ``_undo_root_match``."""
        cfg = self.config
        model = np.asarray(fit.model_markers, dtype=np.float64)
        n_children = len(t.free_children)
        q_out: FloatArray | None = None
        for g, (seg, sm) in enumerate(t.free_children + (t.root_clusters if cfg.root_cluster_search else [])):
            had = lab[sm].copy()
            n_had = int(np.count_nonzero(had >= 0))
            lost = n_had == 0 and int(t.miss[sm].min()) >= cfg.reacq_after_frames
            eager = self._frame_index < t.eager_until
            # a root only while a single label holds it (the fit turns it about that marker): one
            # held by two or more is placed well enough, and auditing it cost the demo 0.1 %
            audit = 0 < n_had < (sm.size if g < n_children else 2) and (
                eager or (self._frame_index + g) % max(cfg.audit_frames, 1) == 0)
            if not (lost and (eager or (self._frame_index + g) % max(cfg.long_lost_every, 1) == 0)) and not audit:
                continue
            avail = ~taken
            avail[had[had >= 0]] = True
            # the match is of the rigid shape alone; the prediction only bounds where it may be
            cands = cluster_match(model[sm], points, avail, tol_mm=cfg.free_cluster_tol_mm, max_results=4)
            if not cands:
                continue
            q_from = np.asarray(fit.q if q_out is None else q_out, dtype=np.float64)
            pred = model[sm]
            best = self._nearest_cluster(cands, points, pred, had if audit else None)
            moved = g >= n_children
            if best is None and (lost or (audit and n_had == 1)) and g < n_children:
                # held far off (turned round, carried away by wrong labels on its chain while none
                # of its own was seen): looked for about its neutral pose on the parent, with what
                # hangs on it (arms posed off a turned thorax) at their reference state too. So is
                # one held by a single label that no match near the prediction keeps: that label
                # may be on another marker's point (a thorax turned round, CLAV on C7's point)
                q_from = _at_reference(t, q_from, seg)
                pred = forward(t.skel, q_from).markers[0][sm]
                best = self._nearest_cluster(cands, points, pred, None)
                moved = True
            elif best is None and audit and g >= n_children and cfg.root_single_label_match:
                # a root held by its one label: that label may be on another marker's point (RASI
                # on RPSI's), the fit turned about it; a whole cluster near the prediction that
                # does not keep it replaces it
                best = self._nearest_cluster(cands, points, pred, None)
                if best is not None and int(np.count_nonzero(best >= 0)) <= n_had:
                    best = None
                if best is not None and root_swaps is not None:
                    root_swaps.append((sm, had))
            if best is None:
                continue
            _relabel(lab, sm, had, best, taken)
            self.stats["segment_searches_found"] += 1
            if moved:
                q_out = _moved_onto(t.skel, q_from, seg, pred, points, best)
        return q_out

    def _undo_root_match(self, t: _Track, lab: IntArray, points: FloatArray, fit: Any, q_ref: FloatArray,
                         q1: FloatArray, limit: FloatArray, swaps: list[tuple[IntArray, IntArray]],
                         others: list[IntArray]) -> tuple[Any, FloatArray]:
        """Fit 2 after a root's single label was replaced by a cluster (``root_single_label_match``):
        when it leaves residuals over ``limit`` the cluster may be ghosts near the prediction (the
        demo walk, frame 5 111: LPSI alone in view, two ghosts and its point taken for the pelvis,
        fit 2 55 mm off and 27 labels dropped). A fit from the first fit's state ``q1`` with the
        label put back replaces it when it leaves fewer such residuals. Returns (fit, reference)."""
        _, n_bad = nb_bad_residuals(lab, np.asarray(fit.residuals, dtype=np.float64), limit)
        if not n_bad:
            return fit, q_ref
        alt = lab.copy()
        for sm, had in swaps:
            alt[sm] = -1
            used = np.concatenate([alt[alt >= 0], *[o[o >= 0] for o in others]])
            keep = (had >= 0) & ~np.isin(had, used)
            alt[sm[keep]] = had[keep]
        fit_alt = self._fit_labels(t, alt, points, q1, self.config.iterations_round2)
        _, n_alt = nb_bad_residuals(alt, np.asarray(fit_alt.residuals, dtype=np.float64), limit)
        if n_alt >= n_bad:
            return fit, q_ref
        lab[:] = alt
        self.stats["root_matches_undone"] += 1
        return fit_alt, q1

    def _nearest_cluster(self, cands: list[tuple[int, float, IntArray]], points: FloatArray, pred: FloatArray,
                         had: IntArray | None) -> IntArray | None:
        """Of ``cluster_match``'s labelings, the one with the most markers (then the nearest) whose
        points lie within ``free_cluster_reach_mm`` (mean) of ``pred``; with ``had`` (an audit)
        only one that keeps those labels and adds to them."""
        best: tuple[int, float, IntArray] | None = None
        n_had = 0 if had is None else int(np.count_nonzero(had >= 0))
        for n_m, _, cl in cands:
            ok = cl >= 0
            if had is not None and (n_m <= n_had or not np.array_equal(cl[had >= 0], had[had >= 0])):
                continue  # an audit only adds markers to the labels it has
            d = float(np.mean(np.linalg.norm(points[cl[ok]] - pred[ok], axis=1)))
            if d <= self.config.free_cluster_reach_mm and (best is None or (n_m, -d) > (best[0], -best[1])):
                best = (n_m, d, cl)
        return None if best is None else best[2]

    def _search_hanging_feet(self, t: _Track, lab: IntArray, fit: Any, points: FloatArray, taken: BoolArray,
                             others: Sequence[tuple[_Track, Any, IntArray]] = ()) -> FloatArray | None:
        """A foot with at most one label, lost a while, under a shank with none, its thigh posed by
        the first fit, is searched about the knee (``limbs.find_foot``). A pair that another foot
        not wholly labeled, of this subject or of ``others`` (track, first fit, labels), could be
        hanging from its own knee is refused. Returns the first fit's state with the shank swung
        to the found ankle (fit 2 starts there), or None."""
        due = [hf for hf in t.hanging_feet if all(lab[m] < 0 for m in hf.between_list)]
        if not due:
            return None  # every shank has a label: the common case
        cfg = self.config
        q_out: FloatArray | None = None
        seg_R = np.asarray(fit.seg2world_R, dtype=np.float64)
        seg_t = np.asarray(fit.seg2world_t, dtype=np.float64)
        det = np.asarray(fit.dof_determined, dtype=np.bool_)
        skel = t.skel
        for hf in due:
            fl = lab[hf.markers]
            if int((fl >= 0).sum()) > 1 or int(t.miss[hf.markers].max()) < cfg.reacq_after_frames:
                continue
            a0, n_a = int(skel.dof_start[hf.anchor]), int(skel.dof_count[hf.anchor])
            if not det[a0 : a0 + n_a].all() or int(lab[skel.marker_segment == hf.anchor].max()) < 0:
                continue  # the thigh has to be posed, by labels of its own
            knee = joint_centre(skel, hf.shank, seg_R, seg_t)
            ankle_now = joint_centre(skel, hf.foot, seg_R, seg_t)
            avail = ~taken
            avail[fl[fl >= 0]] = True
            axis = None if hf.axial_mm is None else hinge_axis(skel, hf.shank, seg_R[hf.anchor])
            got = find_foot(hf, knee, ankle_now, points, avail, pair_tol_mm=cfg.foot_tol_mm, reach_tol_mm=cfg.foot_tol_mm,
                            axis=axis)
            if got is None:
                continue
            cl, ankle, tie = got
            if self._another_foot_fits(hf, points[cl], [(t, fit, lab), *others]):
                continue  # another foot's points fit this one as well (feet close together): ambiguous
            taken[fl[fl >= 0]] = False
            lab[hf.markers] = cl
            taken[cl] = True
            self.stats["segment_searches_found"] += 1
            if tie:
                t.order_tie[hf.markers] = True  # heel or toe: the pair's swap audit decides
                self._order_ties_due(t, 1)
            q0 = np.asarray(fit.q if q_out is None else q_out, dtype=np.float64)
            q_out = swing_shank(skel, q0, hf, ankle_now, ankle, knee, seg_R[hf.anchor])
        return q_out

    def _search_hinge_rings(self, t: _Track, lab: IntArray, fit: Any, points: FloatArray, taken: BoolArray,
                            q_from: FloatArray | None) -> FloatArray | None:
        """A Hinge-jointed segment with none of its markers labeled, all unseen a while, its parent
        posed by labels of its own: the one free point on one of its markers' circles about the
        joint's axis is labeled that marker (``limbs.find_on_ring``), and fit 2 starts from the
        hinge turned onto it. Returns that state, or None."""
        due = [g for g, ms in enumerate(t.ring_lists) if lab[ms[0]] < 0 and all(lab[m] < 0 for m in ms[1:])]
        if not due:
            return None  # the common case: every ring segment has a marker labeled
        cfg = self.config
        skel = t.skel
        det = np.asarray(fit.dof_determined, dtype=np.bool_)
        q_out: FloatArray | None = None
        seg_R: FloatArray | None = None
        for g in due:
            r = t.hinge_rings[g]
            miss = int(t.miss[r.markers].min())
            if miss < cfg.reacq_after_frames or (
                    miss > cfg.long_lost_frames and (self._frame_index + g) % max(cfg.long_lost_every, 1)):
                continue  # unseen for long: searched every long_lost_every frames (staggered)
            pm = t.seg_markers[r.parent]
            p0, n_p = int(skel.dof_start[r.parent]), int(skel.dof_count[r.parent])
            if int(lab[pm].max()) < 0 or not det[p0 : p0 + n_p].all():
                continue  # the parent has to be posed, by labels of its own
            if seg_R is None:
                seg_R = np.asarray(fit.seg2world_R, dtype=np.float64)
                seg_t = np.asarray(fit.seg2world_t, dtype=np.float64)
            centre = joint_centre(skel, r.seg, seg_R, seg_t)
            axis = hinge_axis(skel, r.seg, seg_R[r.parent])
            pred = np.asarray(fit.model_markers, dtype=np.float64)[r.markers]
            got = find_on_ring(r, centre, axis, pred, points, ~taken, tol_mm=cfg.ring_tol_mm,
                               max_turn_rad=float(np.radians(cfg.ring_max_turn_deg)))
            if got is None:
                continue
            k, pt, ang = got
            lab[r.markers[k]] = pt
            taken[pt] = True
            self.stats["ring_searches_found"] += 1
            start = q_out if q_out is not None else (q_from if q_from is not None else fit.q)
            q_out = np.array(start, dtype=np.float64)  # a copy: the hinge turned onto the found point
            q_out[int(skel.dof_start[r.seg])] += ang
        return q_out

    def _another_foot_fits(self, hf: HangingFoot, pair: FloatArray, tracks: Sequence[tuple[_Track, Any, IntArray]]) -> bool:
        """Whether ``pair`` could be the points of a foot other than ``hf`` that is not wholly
        labeled, hanging from its own knee (each track with its first fit and labels)."""
        for tr, fit, lab in tracks:
            seg_R = np.asarray(fit.seg2world_R, dtype=np.float64)
            seg_t = np.asarray(fit.seg2world_t, dtype=np.float64)
            for o in tr.hanging_feet:
                if o is hf or int(lab[o.markers].min()) >= 0:
                    continue
                if other_foot_fits(o, joint_centre(tr.skel, o.shank, seg_R, seg_t), pair, self.config.foot_tol_mm):
                    return True
        return False

    def _free_turn_deg(self, t: _Track, g: int, lab_g: IntArray, points: FloatArray, parent_R: FloatArray) -> float:
        """How far (degrees) the Free child ``g`` labeled ``lab_g`` is turned from its neutral
        orientation relative to its parent (rigid fit of its model markers to the labeled points)."""
        sm = t.free_children[g][1]
        ok = lab_g >= 0
        rot, _ = kabsch(t.skel.marker_local[sm][ok], points[lab_g[ok]])
        rel = t.free_rel0_R[g].T @ (parent_R.T @ rot)
        cos = (float(np.trace(rel)) - 1.0) / 2.0
        return float(np.degrees(np.arccos(min(1.0, max(-1.0, cos)))))

    def _check_free_flips(self, t: _Track, lab: IntArray, fit: Any, points: FloatArray, taken: BoolArray,
                          q_from: FloatArray | None = None) -> tuple[bool, FloatArray | None]:
        """A Free-jointed child (pyCGM's Head, Thorax) has no joint limit in the fit, so a labeling
        of its near-symmetric marker layout turned round (front markers on the back ones) fits as
        well as the right one and never breaks a gate. A body does not turn a head or a thorax
        round on its parent: a labeled child turned more than ``free_flip_deg`` from its neutral
        orientation relative to its parent is re-matched (rigid cluster) and the labeling with as
        many markers nearest to neutral is taken when it is within ``free_flip_accept_deg``.
        A labeled child held more than ``free_far_mm`` from its neutral place on its parent (on
        another body's points) is re-matched about its neutral pose (``_free_far``).
        Returns whether a labeling was replaced (fit 2 then runs ``flip_fit_iterations``) and, when
        a child held far off was moved, the state fit 2 starts from (``q_from`` or the first fit's,
        with that child moved onto its points)."""
        cfg = self.config
        changed = False
        q_out: FloatArray | None = None
        seg_R = np.asarray(fit.seg2world_R, dtype=np.float64)
        q_fit = np.asarray(fit.q, dtype=np.float64)
        for g, (c, sm) in enumerate(t.free_children):
            if self._frame_index >= t.eager_until and (self._frame_index + g) % max(cfg.free_flip_every, 1) != 0:
                continue
            had = lab[sm].copy()
            n_had = int((had >= 0).sum())
            if n_had == 0:
                continue
            d0 = int(t.skel.dof_start[c])
            if float(np.linalg.norm(q_fit[d0 + 3 : d0 + 6] - t.q_zero[d0 + 3 : d0 + 6])) > cfg.free_far_mm:
                q_base = q_out if q_out is not None else q_from if q_from is not None else q_fit
                q_new = self._free_far(t, c, sm, lab, had, points, taken, q_base)
                if q_new is not None:
                    q_out = q_new
                    changed = True
                    continue
            if n_had < 3:
                continue
            parent_R = seg_R[int(t.skel.parent[c])]
            if self._free_turn_deg(t, g, had, points, parent_R) <= cfg.free_flip_deg:
                continue
            avail = ~taken
            avail[had[had >= 0]] = True
            best: tuple[float, IntArray] | None = None
            for n_m, _, cl in cluster_match(t.skel.marker_local[sm], points, avail, tol_mm=cfg.free_cluster_tol_mm,
                                            max_results=8):
                if n_m < n_had:
                    continue
                turn = self._free_turn_deg(t, g, cl, points, parent_R)
                if turn <= cfg.free_flip_accept_deg and (best is None or turn < best[0]):
                    best = (turn, cl)
            if best is None:
                continue
            _relabel(lab, sm, had, best[1], taken)
            self.stats["free_flips"] += 1
            changed = True
        return changed, q_out

    def _free_far(self, t: _Track, seg: int, sm: IntArray, lab: IntArray, had: IntArray, points: FloatArray,
                  taken: BoolArray, q_from: FloatArray) -> FloatArray | None:
        """The Free child ``seg`` held far from its parent: a rigid labeling of its markers with at
        least as many as it has, within ``free_cluster_reach_mm`` of its neutral pose on the parent
        (its subtree at the reference state), replaces its labels. Returns the state fit 2 starts
        from (``boot.move_free_segment``), or None when none was found."""
        cfg = self.config
        avail = ~taken
        avail[had[had >= 0]] = True
        n_had = int((had >= 0).sum())
        cands = [c for c in cluster_match(t.skel.marker_local[sm], points, avail, tol_mm=cfg.free_cluster_tol_mm,
                                          max_results=4) if c[0] >= n_had]
        if not cands:
            return None
        q0 = _at_reference(t, q_from, seg)
        pred = forward(t.skel, q0).markers[0][sm]
        best = self._nearest_cluster(cands, points, pred, None)
        if best is None or np.array_equal(best, had):
            return None
        _relabel(lab, sm, had, best, taken)
        self.stats["free_far"] += 1
        return _moved_onto(t.skel, q0, seg, pred, points, best)

    def _search_lost_segments(self, t: _Track, lab: IntArray, fit: Any, points: FloatArray, taken: BoolArray) -> None:
        """Search lost groups (every frame) and audit partly labeled ones (every ``audit_frames``,
        staggered): a rigid labeling of a group with more markers than it has now replaces its labels
        (a wrist labeled one marker off, a heel on the ankle's point). One compiled call
        (``kernels.nb_search_lost_segments``); ``_search_lost_segments_numpy`` is the reference."""
        if not t.groups:
            return
        cfg = self.config
        skel = t.skel
        counts = nb_search_lost_segments(
            t.group_start, t.group_members, t.group_seg, skel.parent, skel.pre_t, skel.marker_segment,
            np.ascontiguousarray(fit.seg2world_R, dtype=np.float64), np.ascontiguousarray(fit.seg2world_t, dtype=np.float64),
            np.ascontiguousarray(fit.model_markers, dtype=np.float64), skel.dof_start, skel.dof_count,
            np.ascontiguousarray(fit.dof_determined, dtype=np.bool_), points, lab, taken, t.miss, t.pose_doubt,
            self._frame_index, cfg.reacq_after_frames, cfg.long_lost_frames, cfg.long_lost_every, cfg.audit_frames,
            self._frame_index < t.eager_until, cfg.rigid_tol_mm, _SEARCH_COS_MIN, cfg.single_search_mm,
            cfg.single_search_far_mm,
            MAX_CANDIDATES, MAX_COMBINATIONS, DISTINCT_RATIO, CHIRAL_MIN, t.swap_partner, t.order_tie)
        if counts[0]:
            self.stats["audit_relabels"] += int(counts[0])
        if counts[1]:
            self.stats["lone_labels_taken"] += int(counts[1])
        if counts[2]:
            self.stats["segment_searches_found"] += int(counts[2])
        if counts[3]:
            self._order_ties_due(t, int(counts[3]))

    def _order_ties_due(self, t: _Track, n: int) -> None:
        """A segment search placed n swap pairs' points with their order in doubt (``t.order_tie``):
        the fit decides it, in the pairs' swap audits of the next frames."""
        self.stats["order_ties"] += n
        t.swap_due |= t.order_tie[t.swap_a] & t.order_tie[t.swap_b]
        t.order_tie[:] = False

    def _search_lost_segments_numpy(self, t: _Track, lab: IntArray, fit: Any, points: FloatArray,
                                    taken: BoolArray) -> None:
        """The reference of ``_search_lost_segments``, in Python and numpy (tests compare them)."""
        cfg = self.config
        skel = t.skel
        if not t.groups:
            return
        # lost groups (a group hidden for long is searched every ``long_lost_every`` frames,
        # staggered: its return is found a few ms later, at a fraction of the cost of a search every
        # frame); audited ones (partly labeled); and mirror-checked ones: three or more labels with
        # every distance right can still be a mirror image of the group (two wrist markers swapped).
        # Right after a boot the audits run every frame; a group whose segment the fit leaves
        # undetermined is audited on the frames between too, adding markers only.
        lost, audit, add_only, check_mirror, n_lab = nb_group_selection(
            t.group_start, t.group_members, t.group_seg, skel.parent, skel.dof_start, skel.dof_count,
            np.ascontiguousarray(fit.dof_determined, dtype=np.bool_), t.miss, lab, self._frame_index,
            cfg.reacq_after_frames, cfg.long_lost_frames, cfg.long_lost_every, cfg.audit_frames,
            self._frame_index < t.eager_until)
        if not (lost | audit | check_mirror).any():
            return
        seg_R = np.asarray(fit.seg2world_R, dtype=np.float64)
        seg_t = np.asarray(fit.seg2world_t, dtype=np.float64)
        model = np.asarray(fit.model_markers, dtype=np.float64)

        def centre_of(s: int) -> FloatArray:
            p = int(skel.parent[s])
            c: FloatArray = skel.pre_t[s].copy() if p < 0 else seg_t[p] + seg_R[p] @ skel.pre_t[s]
            return c

        flip = np.zeros(len(t.groups), dtype=bool)
        for g in np.flatnonzero(check_mirror):
            s, sm = t.groups[int(g)]
            ok = lab[sm] >= 0
            c = centre_of(s)
            flip[g] = nb_mirrored(model[sm][ok] - c, points[lab[sm][ok]] - c, CHIRAL_MIN)
        sel = np.flatnonzero(lost | audit | flip)
        for g in sel:
            s, sm = t.groups[int(g)]
            had = lab[sm].copy()
            avail = ~taken
            avail[had[had >= 0]] = True  # this group's current picks compete in the search
            # points held by the lone label of another group compete too: nothing rigid
            # vouches for such a label (a heel booted on the ankle's point fits its chain to a few mm
            # and is never rejected), and while it holds the point the group it belongs to can never
            # be found (the search needs two markers). A rigid labeling of this group takes it.
            lone = self._lone_labels(t, lab, exclude=int(g))
            avail[lab[lone]] = True
            centre = centre_of(s)
            part = np.array([int(np.flatnonzero(sm == t.swap_partner[m])[0]) if t.swap_partner[m] in sm else -1
                             for m in sm], dtype=np.int64)
            smax = cfg.single_search_mm
            p = int(skel.parent[s])
            if sm.size == 1 and int(t.miss[sm[0]]) >= cfg.long_lost_frames and p >= 0:
                # its joint centre placed: a marker labeled on its parent or the parent's parent
                near = t.seg_markers[p] if skel.parent[p] < 0 else np.r_[t.seg_markers[p],
                                                                          t.seg_markers[int(skel.parent[p])]]
                if (lab[near] >= 0).any():
                    smax = max(smax, cfg.single_search_far_mm)
            found, tie = search_segment_ordered(centre, model[sm], points, avail, tol_mm=cfg.rigid_tol_mm,
                                                single_max_mm=smax, partner=part, backend="numpy")
            if found is None:
                continue
            n_found = int((found >= 0).sum())
            if flip[g]:
                if n_found < int(n_lab[g]):
                    continue  # a mirrored labeling is replaced by a proper one with as many markers
            elif not lost[g]:
                if n_found <= int(n_lab[g]):
                    continue  # an audit keeps the current labels unless the search explains more markers
                if add_only[g] and not np.array_equal(found[had >= 0], had[had >= 0]):
                    continue  # an audit between the audit frames only adds markers to the labels it has
            robbed = lone[np.isin(lab[lone], found[found >= 0])]
            if robbed.size and n_found < min(3, sm.size):
                # only a rigid labeling of the whole group or of three of its markers (two alone
                # match many pairs of points) outranks another group's lone label
                continue
            if not lost[g] and not np.array_equal(found[had >= 0], had[had >= 0]):
                self.stats["audit_relabels"] += 1
            if robbed.size:
                # the robbed marker is treated as long unseen: it comes back through the re-acquisition
                # paths (rigid, unambiguous), never through the wide round-1 gate onto the same point
                lab[robbed] = -1
                t.miss[robbed] = np.maximum(t.miss[robbed], cfg.reacq_after_frames)
                t.pose_doubt[skel.marker_segment[robbed]] = True
                self.stats["lone_labels_taken"] += int(robbed.size)
            taken[had[had >= 0]] = False
            lab[sm] = found
            taken[found[found >= 0]] = True
            self.stats["segment_searches_found"] += 1
            if tie >= 0:
                t.order_tie[sm[[tie, int(part[tie])]]] = True
                self._order_ties_due(t, 1)

    def _search_lost_chains(
        self, t: _Track, lab: IntArray, fit: Any, points: FloatArray, taken: BoolArray
    ) -> FloatArray | None:
        """Re-label a limb chain below a lost group (``chains.py``). A rigid group whose markers have
        all been unseen for ``reacq_after_frames``, under a parent group that is seen (or a seen Free
        body), is the top of a chain: it and every group below it. One chain per frame, each every
        ``chain_every`` frames (right after a boot, at once), only when free points lie within its
        reach. Only for groups never tracked for ``chain_history_frames`` or lost for ``chain_lost_s``,
        at most ``chain_max_groups`` long, searches that change nothing spacing out (doubling to
        ``chain_backoff_max_s``). The chain's current labels compete (a finger on a wrist marker's
        point, an elbow booted on the shoulder's point); the search's labeling replaces them when it
        scores better by ``chain_margin_mm2`` and drops no label that fits. The residual a marker may
        keep (its miss cost and acceptance bound) is ``chain_rms_factor`` times its own residual RMS
        for a tracked marker, times the 90th percentile of the tracked markers' for one never
        tracked, within [``chain_floor_mm``, ``ChainConfig.miss_mm``]: a simulated subject fitting to
        1 mm takes no point 30 mm off, a real one whose file is 20–40 mm off its body has to. Found
        markers start with their found residual as their residual history (and a widened round-1
        gate), so that they keep their labels. Returns the joint state of the accepted fit (fit 2
        starts there) or None."""
        cfg = self.config
        if not t.groups or cfg.chain_every <= 0:
            return None
        lost_frames = cfg.chain_lost_s * cfg.rate_hz
        if not nb_chain_due(lab, t.miss, t.seen_frames, cfg.reacq_after_frames, cfg.chain_history_frames,
                            float(lost_frames)):
            return None  # nothing lost that a chain search is for: the common case
        # groups wholly lost and due, under a labeled parent group, and never tracked or lost for
        # long (one tracked before and hidden briefly is the segment search's: found when back)
        cand, _ = nb_chain_groups(t.group_start, t.group_members, lab, t.miss, t.seen_frames, t.chain_next,
                                  t.group_parent, self._frame_index, cfg.reacq_after_frames,
                                  cfg.chain_history_frames, float(lost_frames))
        if cand.size == 0:
            return None
        skel = t.skel
        labeled_seg = np.bincount(skel.marker_segment[lab >= 0], minlength=skel.n_segments) > 0
        for g in cand.tolist():
            pg = int(t.group_parent[g])
            root_seg = t.groups[g][0]
            if pg < 0:
                a = int(skel.parent[root_seg])
                while a >= 0 and not labeled_seg[a] and int(skel.joint_type[a]) != 6:
                    a = int(skel.parent[a])
                if a < 0 or not labeled_seg[a]:
                    continue  # the anchor is not seen: nothing to hang the chain on
            gm = t.groups[g][1]
            chain = [g]
            k = 0
            while k < len(chain):
                chain.extend(int(c) for c in np.flatnonzero(t.group_parent == chain[k]))
                k += 1
            if len(chain) > cfg.chain_max_groups:
                continue  # not a limb (a thorax with head and arms): losing it is the boot's business
            cm = np.concatenate([t.groups[c][1] for c in chain]).astype(np.int64)
            seg_R = np.asarray(fit.seg2world_R, dtype=np.float64)
            seg_t = np.asarray(fit.seg2world_t, dtype=np.float64)
            pa = int(skel.parent[root_seg])
            centre = seg_t[pa] + seg_R[pa] @ skel.pre_t[root_seg] if pa >= 0 else skel.pre_t[root_seg].copy()
            model = np.asarray(fit.model_markers, dtype=np.float64)[cm]
            reach = float(np.linalg.norm(model - centre, axis=1).max()) * 1.5 + cfg.chain.shell_mm
            if not (~taken & (np.linalg.norm(points - centre, axis=1) < reach)).any():
                continue  # no free point the chain could take
            # the top group must find a candidate (nothing below it is labeled otherwise): a cheap
            # shell test about its joint centre, before any fit
            r_top = np.linalg.norm(np.asarray(fit.model_markers, dtype=np.float64)[gm] - centre, axis=1)
            held_top = lab[cm][lab[cm] >= 0]
            pool = ~taken
            pool[held_top] = True
            r_pts = np.linalg.norm(points[pool] - centre, axis=1)
            if not (np.abs(r_pts[None, :] - r_top[:, None]) < cfg.chain.shell_mm).any():
                t.chain_next[g] = self._frame_index + cfg.chain_every
                continue
            # one search per frame; this chain again in chain_every frames, doubling with every search
            # that changes nothing (at most chain_backoff_max_s apart; right after a boot, at once)
            wait = cfg.chain_every * (1 << min(int(t.chain_fail[g]), 10))
            t.chain_next[g] = self._frame_index + min(wait, max(cfg.chain_every, int(cfg.chain_backoff_max_s * cfg.rate_hz)))
            t.chain_fail[g] += 1
            self.stats["chain_searches"] += 1
            held = lab[cm][lab[cm] >= 0]
            avail = ~taken
            avail[held] = True
            # a marker tracked for a while keeps what its own residual history allows; one (nearly)
            # never labeled since the boot (an arm the boot could not pose) what the subject's tracked
            # markers show (their residual RMS, 90th percentile: a simulated subject gets the floor)
            tracked_m = t.seen_frames >= cfg.chain_history_frames
            rms_m = np.sqrt(t.resid_ms)
            model_err = float(np.percentile(rms_m[tracked_m], 90)) if tracked_m.any() else cfg.chain.miss_mm
            unseen_mm = float(np.clip(cfg.chain_rms_factor * model_err, cfg.chain_floor_mm, cfg.chain.miss_mm))
            miss_mm = np.where(tracked_m, np.clip(cfg.chain_rms_factor * rms_m, cfg.chain_floor_mm, cfg.chain.miss_mm),
                               unseen_mm)
            ts = time.perf_counter_ns()

            def fit_fn(lab2: IntArray, q0: FloatArray) -> Any:
                return self._fit_labels(t, lab2, points, q0, cfg.chain.iterations)

            q_now = np.asarray(fit.q, dtype=np.float64)
            current = fit_fn(lab, q_now)
            cur_score = score_labels(current, lab, cm, cfg.chain, None, miss_mm)
            lab0 = lab.copy()
            lab0[cm] = -1
            base = fit_fn(lab0, q_now)
            found = search_chain(skel, t.groups, chain, lab0, points, avail, fit_fn, base, cfg.chain, miss_mm,
                                 t.group_parent)
            self._chain_ns += time.perf_counter_ns() - ts
            if found is None:
                return None
            new_lab, new_fit, score = found
            if score > cur_score - cfg.chain_margin_mm2 or np.array_equal(new_lab[cm], lab[cm]):
                return None
            cur_res = np.asarray(current.residuals, dtype=np.float64)
            dropped = cm[(lab[cm] >= 0) & (new_lab[cm] < 0) & ~np.isin(lab[cm], new_lab[cm])]
            if (np.nan_to_num(cur_res[dropped], nan=np.inf) <= miss_mm[dropped]).any():
                return None  # it would drop a label that fits: a search may re-label, never just unlabel
            # every labeled marker, not just the chain's: the new pose moves its parents' markers too
            # (an elbow that fitted the old forearm pose sits 30 mm off the new one)
            mk = np.flatnonzero(new_lab >= 0)
            res = np.asarray(new_fit.residuals, dtype=np.float64)[mk]
            t.resid_ms[mk] = np.maximum(t.resid_ms[mk], np.minimum(np.nan_to_num(res) ** 2, 400.0))
            t.vouched[mk] = True
            t.any_vouched = True
            taken[held] = False
            lab[:] = new_lab
            taken[lab[cm][lab[cm] >= 0]] = True
            self.stats["chain_searches_found"] += 1
            t.chain_fail[g] = 0
            t.jumped = True
            for k, (a, b, _) in enumerate(t.swap_pairs):
                if a in cm or b in cm:
                    t.swap_due[k] = True  # the pair the search placed is audited in the next frames
            return np.asarray(new_fit.q, dtype=np.float64)
        return None

    def _audit_swaps(self, t: _Track, lab: IntArray, fit: Any, points: FloatArray) -> FloatArray | None:
        """Two markers of one rigid group whose exchange keeps every distance of the group (a wrist
        pair placed symmetric about the forearm) cannot be told apart by the gates, the rigidity
        test or the residuals: a half turn of the segment swaps them. While both are labeled (right
        after a chain search placed them; else every ``swap_audit_every`` frames, staggered, and when
        both come back, but only if the current fit turns the pair's joints ``swap_doubt_sd2`` or more
        from their mean) both labelings are fitted from the segment's reference state, and from its
        parent's unless that is a Free body, and scored like chain hypotheses
        (``chains.score_labels``: residuals plus the joint prior), each by its better start; the
        exchange replaces the current one when it scores better by ``chain_margin_mm2``. One pair
        per frame.
        A periodic audit that keeps the labels doubles the pair's period (to
        ``swap_audit_max_every``) until a marker of the pair is unlabeled or the pair exchanged.
        A two-marker group's pair (``_turn_pairs``) is audited the same way, at ``turn_doubt_sd2``."""
        cfg = self.config
        if not t.swap_pairs or cfg.swap_audit_every <= 0:
            return None
        k = int(nb_swap_due(lab, t.miss, t.swap_a, t.swap_b, t.swap_due, t.swap_period, t.swap_next,
                            self._frame_index, cfg.swap_audit_every))
        if k >= 0:
            # due: right after a chain search placed the pair, or periodically (and when both come
            # back) if the pair's joints sit far from their mean: an exchanged pair turns its
            # segment half round, which the current fit shows at no cost
            a, b, segs = t.swap_pairs[k]
            placed = bool(t.swap_due[k])
            t.swap_due[k] = False
            prior = t.swap_priors[k]
            doubt = cfg.turn_doubt_sd2 if t.swap_turn[k] else cfg.swap_doubt_sd2
            if not placed and prior_cost(fit, prior, cfg.chain) < doubt * cfg.chain.prior_mm2:
                return None  # the pair's joints sit near their mean: nothing to doubt, no fit spent
            ts = time.perf_counter_ns()
            self.stats["swap_audits"] += 1
            q_now = np.asarray(fit.q, dtype=np.float64)
            mk = np.array([a, b], dtype=np.int64)
            it = cfg.swap_iterations
            # both labelings are fitted from the segment (and what hangs on it) at its reference
            # state: from the current pose the other one would need a half turn the fit cannot make.
            # Right after a search placed the pair, if the better of the two still leaves the pair's
            # joints in doubt, from its parent's too (a humerus held turned half round: neither
            # order fits from the forearm's alone); each labeling scores its better start. Not on
            # the periodic audits: an arm held out (a static pose) would pay two more fits each time
            lab2 = lab.copy()
            lab2[a], lab2[b] = lab[b], lab[a]
            s_cur = s_alt = np.inf
            cur: Any = None
            alt: Any = None
            tops = [int(segs[0])] + [int(p) for p in segs[1:] if placed and int(t.skel.joint_type[p]) != JointType.FREE
                                     and int(t.skel.parent[p]) >= 0]  # never a whole Free body's subtree
            for n_top, top in enumerate(tops):
                if n_top and prior_cost(cur if s_cur <= s_alt else alt, prior, cfg.chain) < doubt * cfg.chain.prior_mm2:
                    break
                q0 = _at_reference(t, q_now, top)
                f_cur = self._fit_labels(t, lab, points, q0, it)
                f_alt = self._fit_labels(t, lab2, points, q0, it)
                s_c = score_labels(f_cur, lab, mk, cfg.chain, prior)
                s_a = score_labels(f_alt, lab2, mk, cfg.chain, prior)
                if s_c < s_cur:
                    s_cur, cur = s_c, f_cur
                if s_a < s_alt:
                    s_alt, alt = s_a, f_alt
            self._chain_ns += time.perf_counter_ns() - ts
            if s_alt < s_cur - cfg.chain_margin_mm2:
                lab[a], lab[b] = lab2[a], lab2[b]
                self.stats["swaps_fixed"] += 1
                t.jumped = True
                t.swap_period[k] = 0
                t.swap_next[k] = 0
                return np.asarray(alt.q, dtype=np.float64)
            if not placed:
                # the labels held: this pair's next periodic audit waits twice as long (a forearm
                # that sits turned, as in a static pose, would otherwise cost its long fits
                # every swap_audit_every frames)
                period = min(2 * max(int(t.swap_period[k]), cfg.swap_audit_every), max(cfg.swap_audit_max_every, 1))
                t.swap_period[k] = period
                t.swap_next[k] = self._frame_index + period
            return None
        return None

    def _lone_labels(self, t: _Track, lab: IntArray, *, exclude: int) -> IntArray:
        """Markers that are the only labeled one of their rigid group (group ``exclude`` left out):
        labels no rigid distance confirms (a one-marker group's label never has one)."""
        return nb_lone_labels(t.group_start, t.group_members, lab, exclude)

    def _rigid_consistency(self, t: _Track, lab: IntArray, points: FloatArray) -> None:
        if t.pair_a.size == 0:
            return
        self.stats["rigid_drops"] += int(nb_rigid_consistency(lab, points, t.pair_a, t.pair_b, t.pair_d, t.resid_ms,
                                                              self.config.rigid_tol_mm))

    def _far_singles(self, t: _Track, before: IntArray, lab: IntArray, fit: Any, points: FloatArray) -> IntArray:
        """The markers of one-marker groups labeled by this frame's search farther from their model
        markers than ``single_search_mm`` (``single_search_far_mm``). Fit 2 runs
        ``flip_fit_iterations`` for them: two iterations from fit 1 leave the humerus most of the
        way to its elbow point and the forearm off its wrist markers, 17-25 mm each, and the
        rejection drops the point again. When that fit leaves any residual over its limit, they
        are dropped and fit 2 is redone without them (a ghost on a hidden shoulder's shell)."""
        sm = t.single_markers
        if not sm.size:
            return _NO_INDICES
        new = sm[(before[sm] < 0) & (lab[sm] >= 0)]
        if not new.size:
            return _NO_INDICES
        d = points[lab[new]] - np.asarray(fit.model_markers, dtype=np.float64)[new]
        far: IntArray = new[np.einsum("ij,ij->i", d, d) > self.config.single_search_mm ** 2]
        return far

    def _fit_labels(self, t: _Track, lab: IntArray, points: FloatArray, q0: FloatArray, iterations: int) -> Any:
        return t.solver.fit(nb_observed(lab, t.no_skip, points), q0, iterations=iterations)

    def _turned_too_far(self, t: _Track, seg_R: FloatArray) -> IntArray:
        """The segments whose joint the fit (``seg_R``, segment to world) turns further than
        ``pose_reinit_deg`` from the reference orientation (``nb_min_joint_cos`` joint by joint)."""
        rel = np.einsum("jki,jkl->jil", seg_R[t.joint_parent], seg_R[t.joint_seg])
        cos = (np.einsum("jab,jab->j", t.joint_rel0, rel) - 1.0) / 2.0
        return np.asarray(t.joint_seg[cos < self._pose_cos], dtype=np.int64)

    def _at_reference_where_turned(self, t: _Track, q: FloatArray, seg_R: FloatArray) -> FloatArray:
        """``q`` with every segment turned too far, and what hangs on it, at the reference state."""
        out = q
        for s in self._turned_too_far(t, seg_R):
            out = _at_reference(t, out, int(s))
        return out

    def _repair_turned(self, t: _Track, lab: IntArray, points: FloatArray, fit: Any, cos: float) -> tuple[Any, float]:
        """``fit`` turns a joint further than a body can (smallest joint cosine ``cos``): the same
        labels refitted from that subtree's reference state, kept when no joint is turned that far
        and the residual holds (``LabelerConfig.pose_repair``); else ``fit`` (the pose test
        re-initialises it in time). Returns the fit kept and its smallest joint cosine."""
        cfg = self.config
        q0 = self._at_reference_where_turned(t, np.asarray(fit.q, dtype=np.float64),
                                             np.asarray(fit.seg2world_R, dtype=np.float64))
        new = self._fit_labels(t, lab, points, q0, cfg.flip_fit_iterations)
        r_new, r_old = float(new.rms_mm), float(fit.rms_mm)
        if not np.isfinite(r_new) or (np.isfinite(r_old) and r_new > r_old + cfg.pose_repair_rms_mm):
            return fit, cos
        cos_new = nb_min_joint_cos(np.asarray(new.seg2world_R, dtype=np.float64), t.joint_seg, t.joint_parent,
                                   t.joint_rel0)
        if cos_new < self._pose_cos:
            return fit, cos
        self._count(t, "pose_repairs")
        return new, cos_new

    def _update_state(self, t: _Track, lab: IntArray, fit: Any, gap: int) -> None:
        # one kernel (labeling/kernels.py): re-acquisition of lost segments (unseen for
        # reacq_after_frames, or dropped on residuals), residual statistics, miss counters, and the
        # segments with no labeled marker of their own (no measured velocity: held, not extrapolated)
        res = np.asarray(fit.residuals, dtype=np.float64)
        # frames labeled since the boot; vouches of markers lost now dropped; a group seen again
        # starts its next loss with short search intervals
        t.any_vouched = bool(nb_chain_bookkeeping(lab, t.seen_frames, t.vouched, t.chain_fail, t.group_start,
                                                  t.group_members))
        frozen_dofs = np.empty(t.skel.n_dof, dtype=np.bool_)
        frozen_markers = np.empty(t.skel.n_markers, dtype=np.bool_)
        n_back, rms = nb_update_state(
            lab, t.skel.marker_segment, t.dof_segment, t.has_markers, res, int(gap), self.config.reacq_after_frames,
            t.seg_lost, t.miss, t.resid_ms, frozen_dofs, frozen_markers,
        )
        if n_back:
            self._count(t, "reacquisitions", int(n_back))
        if rms == rms:  # not NaN: some labeled marker had a residual
            t.rms_ema = rms if t.rms_ema == 0.0 else 0.95 * t.rms_ema + 0.05 * rms
        q = np.asarray(fit.q, dtype=np.float64)
        x = np.asarray(fit.model_markers, dtype=np.float64)
        if nb_all_finite(q, x):
            if nb_any(t.pose_doubt):  # usually none: then nothing to clear either
                doubt = t.pose_doubt & ~(np.bincount(t.skel.marker_segment[lab >= 0], minlength=t.skel.n_segments) > 0)
                if nb_any(doubt):
                    # a segment fitted to a wrong label (a finger on a wrist marker's point) holds a pose
                    # far from its markers; the reference pose is the better guess for its re-acquisition
                    dofs = doubt[t.dof_segment]
                    q = q.copy()
                    q[dofs] = t.q_zero[dofs]
                    x = np.asarray(forward(t.skel, q).markers[0], dtype=np.float64)
                t.pose_doubt[:] = False
            if t.jumped:
                # a chain search moved a limb in one frame: that is no velocity to extrapolate
                t.predictor.reset(q, x)
                t.jumped = False
            else:
                if self.config.root_velocity and t.root_trans_dofs.size:
                    frozen_dofs[t.root_trans_dofs] = False  # moved by the fit: see root_velocity
                if nb_any(t.reposed):
                    # a segment a search relabeled jumps from where its wrong or missing labels held
                    # it: extrapolated, that jump would throw the next prediction as far again
                    sub = np.asarray(t.subtree[t.reposed].any(axis=0), dtype=np.bool_)
                    frozen_dofs |= sub[t.dof_segment]
                    frozen_markers |= sub[t.skel.marker_segment]
                t.predictor.update(q, x, gap=gap, frozen_dofs=frozen_dofs, frozen_markers=frozen_markers)
            t.fit = fit
        t.reposed[:] = False

    def _try_boot(
        self, t: _Track, points: FloatArray, claimed: BoolArray, valid: BoolArray, forced: IntArray | None
    ) -> tuple[IntArray | None, Any, int]:
        cfg = self.config
        m = t.skel.n_markers
        n = points.shape[0]
        # ids: a direct boot from the given labels (rigid root, then fit; residual gate)
        if forced is not None:
            f = forced.copy()
            ok = (f >= 0) & (f < n)
            ok[ok] &= valid[f[ok]] & ~claimed[f[ok]]
            f[~ok] = -1
            if int(ok.sum()) >= max(cfg.boot.min_markers, 3):
                ts = time.perf_counter_ns()
                lab, fit = self._boot_from_ids(t, points, f)
                ns = time.perf_counter_ns() - ts
                if lab is not None:
                    return lab, fit, ns
        if self._frame_index < t.next_boot_frame:
            return None, None, 0
        avail = np.flatnonzero(~claimed & valid)
        if avail.size < max(cfg.boot.min_markers, int(np.ceil(cfg.boot.accept_fraction * m))):
            t.next_boot_frame = self._frame_index + max(1, int(cfg.boot_retry_s * cfg.rate_hz))
            return None, None, 0
        self._count(t, "boot_attempts")
        ts = time.perf_counter_ns()
        # the last pose is a reference, but not a joint it turned further than a body can: that
        # may be why the subject is booting again (pose_reinits), and its markers alone do not undo it
        refs = [self._at_reference_where_turned(t, np.asarray(t.fit.q, dtype=np.float64),
                                                np.asarray(t.fit.seg2world_R, dtype=np.float64))
                ] if t.fit is not None else []
        try:
            res = boot(t.skel, t.solver, points[avail], cfg=cfg.boot, references=refs)
        except (ValueError, np.linalg.LinAlgError, FloatingPointError):
            res = None
        ns = time.perf_counter_ns() - ts
        if res is None:
            # a cloud the model does not fit (another person, a wrong subject file) would otherwise
            # cost a full boot every boot_retry_s: failed attempts space out, doubling to boot_retry_max_s
            wait_s = min(cfg.boot_retry_s * (1 << min(t.boot_fails, 16)), max(cfg.boot_retry_max_s, cfg.boot_retry_s))
            t.boot_fails += 1
            t.next_boot_frame = self._frame_index + max(1, int(wait_s * cfg.rate_hz))
            return None, None, ns
        lab = _on_points(res.labels, avail)
        self._start_tracking(t, lab, res.fit)
        return lab, res.fit, ns

    def _gap_boot(self, t: _Track, points: FloatArray, claimed: BoolArray, since: int) -> tuple[IntArray | None, int]:
        """A tracked subject after ``since`` frames unseen: ``boot.warm_boot`` from its last pose."""
        cfg = self.config
        if t.fit is None:
            return None, 0
        avail = np.flatnonzero(~claimed)
        reach = min(max(cfg.gap_reach_mm_s * since / max(cfg.rate_hz, 1.0), cfg.gap_reach_min_mm),
                    cfg.gap_reach_max_mm)
        self._count(t, "gap_boots")
        ts = time.perf_counter_ns()
        try:
            res = warm_boot(t.skel, t.solver, points[avail], np.asarray(t.fit.q, dtype=np.float64), reach_mm=reach,
                            cfg=cfg.boot)
        except (ValueError, np.linalg.LinAlgError, FloatingPointError):
            res = None
        ns = time.perf_counter_ns() - ts
        if res is None:
            return None, ns
        self._count(t, "gap_boots_found")
        lab = _on_points(res.labels, avail)
        self._start_tracking(t, lab, res.fit, boot=False)
        return lab, ns

    def _boot_from_ids(self, t: _Track, points: FloatArray, f: IntArray) -> tuple[IntArray | None, Any]:
        from vststream.labeling.boot import move_root

        skel = t.skel
        q_ref = skel.zero_state() if t.fit is None else np.asarray(t.fit.q, dtype=np.float64)
        ok = f >= 0
        q = q_ref
        if free_root(skel) >= 0:
            x_ref = forward(skel, q_ref).markers[0]
            rot, tr = kabsch(x_ref[ok], points[f[ok]])
            q = move_root(skel, q_ref, rot, tr)
        lab = f.copy()
        fit = self._fit_labels(t, lab, points, q, 10)
        res = np.asarray(fit.residuals, dtype=np.float64)
        bad = (lab >= 0) & np.isfinite(res) & (res > max(self.config.reject_floor_mm * 3.0, 25.0))
        if bad.any():
            self._count(t, "wrong_ids", int(bad.sum()))
            lab[bad] = -1
            fit = self._fit_labels(t, lab, points, np.asarray(fit.q), 10)
        if not np.isfinite(float(fit.rms_mm)) or float(fit.rms_mm) > self.config.boot.accept_rms_mm * 2:
            return None, None
        self._start_tracking(t, lab, fit)
        return lab, fit

    def _count(self, t: _Track, event: str, n: int = 1) -> None:
        """Count ``n`` ``event``s of subject ``t``: in ``stats`` and in the subject's own ``events``."""
        self.stats[event] += n
        t.events[event] += n

    def reset_stats(self) -> None:
        """Zero every counter, the labeler's and each subject's (after a warm-up run)."""
        for key in self.stats:
            self.stats[key] = 0
        for t in self.tracks:
            t.events = dict.fromkeys(SUBJECT_EVENTS, 0)

    def subject_stats(self) -> dict[str, dict[str, int]]:
        """Per subject: its ``SUBJECT_EVENTS`` counters since start and ``tracking`` (1 or 0, now)."""
        return {t.name: {**t.events, "tracking": int(t.status == TRACKING)} for t in self.tracks}

    def _reinit(self, t: _Track, reason: str | None) -> None:
        """Send a tracked subject back to booting (counted in ``reinits`` and in ``reason``)."""
        t.status = BOOTING
        t.bad_frames = 0
        t.root_lost_frames = 0
        t.stuck_frames = 0
        t.pose_frames = 0
        self._count(t, "reinits")
        if reason is not None:
            self._count(t, reason)

    def _start_tracking(self, t: _Track, lab: IntArray, fit: Any, *, boot: bool = True) -> None:
        """Track from this labeling and fit (``boot``: counted in ``boots``; a gap's warm boot is not)."""
        t.status = TRACKING
        t.bad_frames = 0
        t.root_lost_frames = 0
        t.stuck_frames = 0
        t.fit = fit
        lm = lab >= 0
        t.miss[:] = np.where(lm, 0, 10**6)
        t.seg_lost[:] = False
        t.pose_doubt[:] = False
        t.boot_fails = 0
        t.chain_next[:] = 0  # every incomplete limb chain is searched in the next frames
        t.chain_fail[:] = 0
        t.seen_frames[:] = lm
        t.vouched[:] = False
        t.any_vouched = False
        t.swap_period[:] = 0
        t.swap_next[:] = 0
        t.eager_until = self._frame_index + self.config.eager_frames
        t.predictor.reset(np.asarray(fit.q, dtype=np.float64), np.asarray(fit.model_markers, dtype=np.float64))
        rms = float(fit.rms_mm)
        t.rms_ema = min(rms, 20.0) if np.isfinite(rms) else 0.0
        if boot:
            self._count(t, "boots")
        t.booted_once = True
