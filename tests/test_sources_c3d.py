"""read_c3d and the C3D replay source on the real trials of ../shared/data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.conftest import shared_data
from vststream.errors import SourceError
from vststream.frames import NO_ID
from vststream.sources.base import SourceUrl
from vststream.sources.c3d import C3DSource, classify_points, read_c3d

PIG_FULL_BODY = [
    "LFHD",
    "RFHD",
    "LBHD",
    "RBHD",
    "C7",
    "T10",
    "CLAV",
    "STRN",
    "RBAK",
    "LSHO",
    "LELB",
    "LWRA",
    "LWRB",
    "LFIN",
    "RSHO",
    "RELB",
    "RWRA",
    "RWRB",
    "RFIN",
    "LASI",
    "RASI",
    "LPSI",
    "RPSI",
    "LTHI",
    "LKNE",
    "LTIB",
    "LANK",
    "LHEE",
    "LTOE",
    "RTHI",
    "RKNE",
    "RTIB",
    "RANK",
    "RHEE",
    "RTOE",
]


def test_plug_in_gait_walk_markers_and_model_outputs() -> None:
    trial = read_c3d(shared_data("c3d/BTKData/PiG_Motion-FlatFoot-One.c3d"))
    assert trial.rate_hz == 100.0
    assert trial.first_frame == 341
    assert trial.n_frames == 255
    assert list(trial.marker_labels) == PIG_FULL_BODY
    for output in ("PELO", "LHipAngles", "CentreOfMass", "CentreOfMassFloor", "LGroundReactionForce", "TRXP"):
        assert not trial.is_marker[trial.index(output)], output
    assert trial.points.shape == (255, len(trial.labels), 3)
    # gap-free trial: every marker sample is finite and in mm (a walking trial spans metres)
    markers = trial.marker_points()
    assert np.isfinite(markers).all()
    assert 500.0 < np.ptp(markers[:, :, 0]) < 10_000.0 or 500.0 < np.ptp(markers[:, :, 1]) < 10_000.0


def test_subject_prefixes_are_split_and_a_lone_lcla_is_a_marker() -> None:
    trial = read_c3d(shared_data("c3d/BTKData/sub_labels.c3d"))
    i = trial.index("C7")
    assert trial.prefixes[i] == "Matt:"
    assert trial.is_marker[trial.index("LCLA")]
    assert not trial.is_marker[trial.index("PELO")]
    assert not trial.is_marker[trial.index("LHipAngles")]
    assert trial.subjects == ("Matt",)
    # gaps (negative residual) are NaN in points and residuals alike
    gaps = np.isnan(trial.points[..., 0])
    assert gaps.any()
    assert np.array_equal(gaps, np.isnan(trial.residuals))


def test_unlabeled_reconstructions_are_markers_flagged_unlabeled() -> None:
    trial = read_c3d(shared_data("c3d/BTKData/PiG_Motion3_FF.c3d"))
    star = [lab for lab, u in zip(trial.labels, trial.is_unlabeled) if u]
    assert "*1" in star and "*10" in star
    assert all(trial.is_marker[trial.index(s)] for s in star)
    assert not trial.is_unlabeled[trial.index("LASI")]


def test_hip_centre_estimates_are_not_markers() -> None:
    trial = read_c3d(shared_data("c3d/BTKData/FunctionalWalk.c3d"))
    assert not trial.is_marker[trial.index("LeftHipCenter")]
    assert not trial.is_marker[trial.index("RightHipCenterScore")]
    assert not trial.is_marker[trial.index("#")]
    assert trial.is_marker[trial.index("LKNEin")]


def test_classify_rule_on_hand_made_labels() -> None:
    labels = ("LCLA", "LFEO", "LFEA", "RTIO", "Foo", "LKneeAngles")
    got = classify_points(labels, {"LKneeAngles"})
    assert got.tolist() == [True, False, False, True, True, False]


def test_a_file_that_is_not_c3d_is_a_source_error(tmp_path: Path) -> None:
    bad = tmp_path / "notes.c3d"
    bad.write_bytes(b"this is not a c3d file\n" * 40)
    with pytest.raises(SourceError, match=r"notes\.c3d"):
        read_c3d(bad)
    with pytest.raises(SourceError, match="does not exist"):
        read_c3d(tmp_path / "missing.c3d")


async def test_replay_keeps_labels_as_ids() -> None:
    path = shared_data("c3d/BTKData/PiG_Motion-FlatFoot-One.c3d")
    trial = read_c3d(path)
    src = C3DSource(SourceUrl.parse(f"file://{path}?fast=1"))
    frames = []
    async with src:
        async for f in src:
            frames.append(f)
    assert len(frames) == 255
    assert [f.frame for f in frames] == list(range(341, 341 + 255))
    f0 = frames[10]
    assert f0.labels == tuple(PIG_FULL_BODY)
    assert f0.ids is not None and f0.ids.tolist() == list(range(35))
    np.testing.assert_array_equal(f0.points, trial.marker_points()[10])
    # capture times advance by one period
    assert frames[1].t_capture_us - frames[0].t_capture_us == 10_000


async def test_replay_strip_and_loop_and_gaps() -> None:
    path = shared_data("c3d/BTKData/PiG_Motion3_FF.c3d")
    trial = read_c3d(path)
    src = C3DSource(SourceUrl.parse(f"file://{path}?fast=1&loop=1&labels=strip"))
    got = []
    async with src:
        async for f in src:
            got.append(f)
            if len(got) == trial.n_frames + 3:
                break
    assert got[0].ids is None and got[0].labels is None
    assert got[-1].frame == trial.first_frame + trial.n_frames + 2
    for k in (0, 100, trial.n_frames + 1):
        expect = trial.marker_points()[k % trial.n_frames]
        expect = expect[np.isfinite(expect).all(axis=1)]
        np.testing.assert_array_equal(got[k].points, expect)
        assert np.isfinite(got[k].points).all()


async def test_unlabeled_points_get_no_id_in_keep_mode() -> None:
    path = shared_data("c3d/BTKData/PiG_Motion3_FF.c3d")
    src = C3DSource(SourceUrl.parse(f"file://{path}?fast=1"))
    async with src:
        frames = [f async for f in src]
    assert frames[0].labels is not None
    star_ids = [i for i, lab in enumerate(frames[0].labels) if lab.startswith("*")]
    ids = np.concatenate([f.ids for f in frames if f.ids is not None])
    assert (ids == NO_ID).any()
    assert not set(star_ids) & set(ids.tolist())


def test_bad_labels_mode_is_a_source_error() -> None:
    with pytest.raises(SourceError, match="labels"):
        C3DSource(SourceUrl.parse("file://x.c3d?labels=maybe"))
