"""Labeling: unlabeled marker clouds -> template markers per subject, around the kinematic fit.

``FrameProcessor`` (processor.py) is what the daemon and ``vststream process`` call: MarkerFrame in,
PoseFrame out, any number of subjects. Stages: ``predict`` (damped constant velocity from the
skeleton), ``assign`` (Mahalanobis-gated ``linear_sum_assignment`` with missing/ghost options),
``labeler`` (two rounds around the fit, rejection, loss detection, re-initialisation), ``reacquire``
(lost-segment search about joint centres, rigid-cluster matching), ``boot`` (from nothing: any
position, any heading), ``score`` (metrics against ground truth).
"""

from __future__ import annotations

from vststream.labeling.labeler import Labeler, LabelerConfig, LabelResult, SubjectResult
from vststream.labeling.processor import FrameProcessor

__all__ = ["FrameProcessor", "LabelResult", "Labeler", "LabelerConfig", "SubjectResult"]
