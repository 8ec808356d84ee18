"""Scoring of ``process --unlabeled`` runs against a C3D file's own labels, shared by the tests of
real trials: per marker, the frames it is visible in, labeled right, labeled wrong, and the frames
in which a given pair of markers came out exchanged."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from vststream.commands.process import load_models, read_c3d_input
from vststream.labeling.processor import FrameProcessor

IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True, slots=True, kw_only=True)
class Score:
    marker_names: tuple[str, ...]
    visible: IntArray  # (M,) frames each marker is visible in
    correct: IntArray  # (M,) of those, labeled as the file labels it
    wrong: IntArray  # (M,) labeled with another point
    exchanged: int  # frames in which ``pair`` came out exchanged

    @property
    def pct_correct(self) -> float:
        return 100.0 * int(self.correct.sum()) / max(int(self.visible.sum()), 1)

    @property
    def pct_wrong(self) -> float:
        return 100.0 * int(self.wrong.sum()) / max(int(self.visible.sum()), 1)


def score_unlabeled(model: Path, trial: Path, pair: tuple[str, str] | None = None) -> Score:
    """Label ``trial`` unlabeled and shuffled (seed 0, as ``process --unlabeled``) with ``model``."""
    subjects = load_models([str(model)])
    inp = read_c3d_input(trial, subjects, unlabeled=True, sel=None, seed=0, rate=None)
    assert inp.truth is not None
    skel = subjects[0][1]
    m = skel.n_markers
    proc = FrameProcessor(subjects, rate_hz=inp.rate_hz)
    correct = np.zeros(m, dtype=np.int64)
    wrong = np.zeros(m, dtype=np.int64)
    visible = np.zeros(m, dtype=np.int64)
    ab = [skel.marker_names.index(n) for n in pair] if pair else []
    exchanged = 0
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
        if ab:
            a, b = ab
            exchanged += int(want[a] >= 0 and want[b] >= 0 and got[a] == want[b] and got[b] == want[a])
    return Score(marker_names=skel.marker_names, visible=visible, correct=correct, wrong=wrong, exchanged=exchanged)
