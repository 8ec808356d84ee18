"""Labeling of the cadop-pyCGM static trials from unlabeled, shuffled clouds (``process --unlabeled``).

Issue 4 asks for >= 99.5 % of visible markers correct on these trials; that is NOT reached. The
figures pinned here are the ones the labeler reaches now (seed 0, every frame), so that a change
that loses them fails. What is still missed or wrong (``process --report`` prints it per marker):
the wrist pairs (WRA/WRB) and hands of most arms (the forearm's joint centre, set by a one-marker
upper arm, is 20-50 mm off, so the shell search about it fails; and on Sample's right arm the
model fits the two wrist markers better swapped than as the file labels them), the right arm of
59993 (its elbow label sits on the shoulder's point from the boot on), the Robo thorax's CLAV
(20-30 mm from the model's layout). The 59993 head, labeled back to front before, is checked.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.conftest import shared_data
from vststream.commands.process import load_models, read_c3d_input
from vststream.labeling.processor import FrameProcessor

# (model, trial, correct >= %, wrong <= %, markers that must be correct on >= 90 % of the frames)
CASES = [
    ("59993_Frame_SM.vsk", "59993_Frame_Static.c3d", 76.0, 6.5, ("LFHD", "RFHD", "LBHD", "RBHD", "CLAV", "LSHO")),
    ("RoboSM.vsk", "RoboStatic.c3d", 78.5, 3.0, ("STRN", "LSHO", "RSHO", "LELB", "RELB")),
    ("Sample_SM.vsk", "Sample_Static.c3d", 76.5, 0.1, ("LFHD", "RFHD", "CLAV", "STRN", "RSHO", "RELB")),
]


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("vsk", "c3d", "min_correct", "max_wrong", "must"), CASES, ids=[c[1] for c in CASES])
def test_static_trial_unlabeled(vsk: str, c3d: str, min_correct: float, max_wrong: float,
                                must: tuple[str, ...]) -> None:
    model = shared_data(f"vst/cadop-pyCGM/{vsk}")
    trial = shared_data(f"c3d/cadop-pyCGM/{c3d}")
    subjects = load_models([str(model)])
    inp = read_c3d_input(Path(trial), subjects, unlabeled=True, sel=None, seed=0, rate=None)
    assert inp.truth is not None
    skel = subjects[0][1]
    proc = FrameProcessor(subjects, rate_hz=inp.rate_hz)
    m = skel.n_markers
    correct = np.zeros(m, dtype=np.int64)
    wrong = np.zeros(m, dtype=np.int64)
    visible = np.zeros(m, dtype=np.int64)
    for mf, truth in zip(inp.frames, inp.truth, strict=True):
        proc.process(mf)
        got = proc.last_labels[0]
        want = np.full(m, -1, dtype=np.int64)
        mine = np.flatnonzero(truth[:, 0] == 0)
        want[truth[mine, 1]] = mine
        vis = want >= 0
        visible += vis
        correct += vis & (got == want)
        wrong += vis & (got >= 0) & (got != want)
    n_vis = int(visible.sum())
    pct_correct = 100.0 * int(correct.sum()) / n_vis
    pct_wrong = 100.0 * int(wrong.sum()) / n_vis
    assert pct_correct >= min_correct, f"{c3d}: {pct_correct:.2f} % correct"
    assert pct_wrong <= max_wrong, f"{c3d}: {pct_wrong:.2f} % wrong"
    for name in must:
        k = skel.marker_names.index(name)
        assert correct[k] >= 0.9 * visible[k], f"{c3d}: {name} correct on {correct[k]} of {visible[k]} frames"
