"""C3D trials: a synchronous loader (``read_c3d``) and a replay source (``file://trial.c3d``).

``read_c3d(path) -> C3DTrial`` is what offline commands (``process``, ``calibrate``) use; the
replay source wraps it. ezc3d is imported lazily (extra ``vststream[c3d]``).

Which points are markers. A C3D trial written by Nexus holds, besides the markers, the outputs of
the model that ran over them, stored as 3D "points" too. A point is a **model output** (not a marker)
when any of these holds, checked in this order:

1. its label is listed in one of the point-type groups ``POINT:ANGLES``, ``POINT:FORCES``,
   ``POINT:MOMENTS``, ``POINT:POWERS``, ``POINT:SCALARS``, ``POINT:REACTIONS`` (or any other group
   that ``POINT:TYPE_GROUPS`` names);
2. it is a Plug-in Gait segment axis point: a known PiG segment code (``PEL``, ``LFE``, ``HED``, ...)
   followed by ``O`` / ``A`` / ``L`` / ``P``, *and* at least two of that code's four axis points are
   in the file (so a lone marker called ``LCLA``, the left clavicle, stays a marker);
3. its name is a centre of mass or a computed joint centre: it contains ``Centre`` or ``Center``
   (``CentreOfMass``, ``CentreOfMassFloor``, ``LeftHipCenter``, ``RightHipCenterScore``);
4. its label has no letter or digit at all (Nexus writes a ``#`` separator point).

Everything else is a marker, including the ``*N`` unlabeled reconstructions (``is_unlabeled``).
Subject prefixes (``Matt:C7``) are split off: ``labels`` holds ``C7``, ``prefixes`` holds ``Matt:``.
A sample is a gap when its residual is negative, its three coordinates are all exactly zero, or any
coordinate is not finite; gaps are NaN in ``points``.
"""

from __future__ import annotations

import asyncio
import logging
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt

from vststream.errors import MissingExtraError, SourceError
from vststream.frames import NO_ID, FloatArray, MarkerFrame, now_us
from vststream.sources.base import Source, SourceInfo, SourceUrl

log = logging.getLogger(__name__)

#: Point-type groups of the POINT parameter group that hold model outputs, not markers.
MODEL_OUTPUT_GROUPS = ("ANGLES", "FORCES", "MOMENTS", "POWERS", "SCALARS", "REACTIONS")
#: Plug-in Gait segment codes whose ``<code>O/A/L/P`` points are segment axes (model outputs).
PIG_SEGMENT_CODES = frozenset(
    {
        "HED",
        "TRX",
        "PEL",
        "LCL",
        "RCL",
        "LHU",
        "RHU",
        "LRA",
        "RRA",
        "LHN",
        "RHN",
        "LFE",
        "RFE",
        "LTI",
        "RTI",
        "LFO",
        "RFO",
        "LTO",
        "RTO",
    }
)
_AXIS_SUFFIXES = ("O", "A", "L", "P")
_UNLABELED_RE = re.compile(r"^\*\d+$")
_CENTRE_RE = re.compile(r"Cent(re|er)")
_UNIT_TO_MM = {"mm": 1.0, "m": 1000.0, "cm": 10.0, "": 1.0}


@dataclass(frozen=True, slots=True, kw_only=True)
class C3DTrial:
    """A C3D trial's points.

    labels: (P,) point labels with the subject prefix removed.
    prefixes: (P,) the removed prefix (``"Matt:"``) or ``""``.
    points: (F, P, 3) float64 mm, world of the capture volume, NaN for gaps.
    residuals: (F, P) float64 mm, NaN for gaps.
    rate_hz: point rate.
    first_frame: number of the first frame (C3D header).
    is_marker: (P,) bool, False for model outputs (see the module docstring for the rule).
    is_unlabeled: (P,) bool, True for ``*N`` unlabeled reconstructions (these are markers).
    subjects: subject names from ``SUBJECTS:NAMES`` (may be empty).
    """

    path: str
    labels: tuple[str, ...]
    prefixes: tuple[str, ...]
    points: FloatArray
    residuals: FloatArray
    rate_hz: float
    first_frame: int
    is_marker: npt.NDArray[np.bool_]
    is_unlabeled: npt.NDArray[np.bool_]
    subjects: tuple[str, ...] = ()

    @property
    def n_frames(self) -> int:
        return int(self.points.shape[0])

    @property
    def marker_indices(self) -> npt.NDArray[np.int64]:
        """Indices of the points that are markers (labeled and ``*N``)."""
        return np.flatnonzero(self.is_marker).astype(np.int64)

    @property
    def marker_labels(self) -> tuple[str, ...]:
        """Labels of the markers, in ``marker_indices`` order."""
        return tuple(self.labels[i] for i in self.marker_indices)

    def marker_points(self) -> FloatArray:
        """(F, M, 3) mm, the markers only, NaN for gaps."""
        return self.points[:, self.marker_indices, :]

    def index(self, label: str) -> int:
        """Index of the point with this (prefix-free) label; ``KeyError`` when absent."""
        try:
            return self.labels.index(label)
        except ValueError:
            raise KeyError(f"{self.path}: no point labeled {label!r}") from None


def _param(group: dict[str, Any], name: str) -> list[Any]:
    entry = group.get(name)
    if not isinstance(entry, dict) or "value" not in entry:
        return []
    value = entry["value"]
    if isinstance(value, str):
        return [value]
    return list(value)


def _split_prefix(label: str) -> tuple[str, str]:
    prefix, sep, name = label.rpartition(":")
    if not sep:
        return "", label
    return prefix + sep, name


def classify_points(labels: tuple[str, ...], output_labels: set[str]) -> npt.NDArray[np.bool_]:
    """``is_marker`` for prefix-free labels, given the labels listed in model-output groups."""
    present = set(labels)
    is_marker = np.ones(len(labels), dtype=bool)
    for i, name in enumerate(labels):
        if name in output_labels:
            is_marker[i] = False
        elif len(name) == 4 and name[:3] in PIG_SEGMENT_CODES and name[3] in _AXIS_SUFFIXES:
            n_axis = sum((name[:3] + s) in present for s in _AXIS_SUFFIXES)
            if n_axis >= 2:
                is_marker[i] = False
        elif _CENTRE_RE.search(name) or not any(ch.isalnum() for ch in name):
            is_marker[i] = False
    return is_marker


def read_c3d(path: str | Path) -> C3DTrial:
    """Load a C3D trial; ``SourceError`` when the file is missing or is not C3D."""
    p = Path(path)
    if not p.is_file():
        raise SourceError(f"C3D file {str(p)!r} does not exist")
    try:
        import ezc3d
    except ImportError as exc:
        raise MissingExtraError("c3d", "ezc3d") from exc
    try:
        c = ezc3d.c3d(str(p), extract_forceplat_data=False)
    except Exception as exc:  # ezc3d raises OSError / RuntimeError for anything it can't parse
        raise SourceError(f"{p}: not a readable C3D file ({exc})") from exc
    try:
        params = c["parameters"]
        point_group: dict[str, Any] = params["POINT"]
        raw_labels = [str(s).strip() for s in _param(point_group, "LABELS")]
        raw_labels += [str(s).strip() for s in _param(point_group, "LABELS2")]
        data = np.asarray(c["data"]["points"], dtype=np.float64)  # (4, P, F)
        res = np.asarray(c["data"]["meta_points"]["residuals"], dtype=np.float64)  # (1, P, F)
        rate = float(c["header"]["points"]["frame_rate"])
        first_frame = int(c["header"]["points"]["first_frame"])
        units = [str(u).strip().lower() for u in _param(point_group, "UNITS")]
        groups = list(MODEL_OUTPUT_GROUPS)
        tg = [str(s).strip().upper() for s in _param(point_group, "TYPE_GROUPS")]
        groups += [g for g in tg[0::2] if g not in groups]  # pairs (GROUP, UNIT-NAME)
        output_raw: set[str] = set()
        for g in groups:
            output_raw.update(str(s).strip() for s in _param(point_group, g))
        subjects_group = params.get("SUBJECTS", {})
        subjects = tuple(str(s).strip() for s in _param(subjects_group, "NAMES") if str(s).strip())
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise SourceError(f"{p}: C3D file without a usable POINT section ({exc})") from exc

    n_points = data.shape[1]
    if len(raw_labels) < n_points:
        raw_labels += [f"POINT{i + 1}" for i in range(len(raw_labels), n_points)]
    raw_labels = raw_labels[:n_points]
    split = [_split_prefix(s) for s in raw_labels]
    prefixes = tuple(s[0] for s in split)
    labels = tuple(s[1] for s in split)
    output_labels = {_split_prefix(s)[1] for s in output_raw}

    scale = _UNIT_TO_MM.get(units[0] if units else "mm", 1.0)
    xyz = np.transpose(data[:3], (2, 1, 0)) * scale  # (F, P, 3)
    residuals = np.transpose(res[0], (1, 0)) * scale if res.size else np.zeros(xyz.shape[:2])
    gap = (residuals < 0) | np.all(xyz == 0.0, axis=2) | ~np.isfinite(xyz).all(axis=2)
    xyz = np.ascontiguousarray(xyz)
    xyz[gap] = np.nan
    residuals = np.where(gap, np.nan, residuals)

    return C3DTrial(
        path=str(p),
        labels=labels,
        prefixes=prefixes,
        points=xyz,
        residuals=np.ascontiguousarray(residuals),
        rate_hz=rate if rate > 0 else 100.0,
        first_frame=first_frame,
        is_marker=classify_points(labels, output_labels),
        is_unlabeled=np.array([bool(_UNLABELED_RE.match(s)) for s in labels], dtype=bool),
        subjects=subjects,
    )


class C3DSource(Source):
    """Replay of a C3D trial's markers: ``file://trial.c3d?rate=120&loop=1&labels=keep|strip&fast=1``.

    ``labels=keep`` (default) sets ``MarkerFrame.ids`` to the index of the marker in
    ``MarkerFrame.labels`` (the trial's marker labels, prefix-free; ``*N`` points get ``NO_ID``);
    ``labels=strip`` gives unlabeled points in file order. Model outputs and gaps are left out.
    Frames are paced at ``rate`` (default: the file's rate) unless ``fast=1``; ``loop=1`` repeats,
    with frame numbers that keep counting up.
    """

    URL_FORMS: ClassVar[tuple[str, ...]] = (
        "file:///path/trial.c3d?rate=120&loop=1&labels=keep|strip&fast=1",
    )
    DESCRIPTION: ClassVar[str] = "replay the markers of a C3D trial (ezc3d), labeled or stripped"

    def __init__(self, url: SourceUrl) -> None:
        super().__init__(url)
        self.path = url_path(url)
        self.loop = url.get_bool("loop", False)
        self.fast = url.get_bool("fast", False)
        mode = url.query.get("labels", "keep").strip().lower()
        if mode not in {"keep", "strip"}:
            raise SourceError(f"source URL {url.raw!r}: labels={mode!r} must be keep or strip")
        self.keep_labels = mode == "keep"
        self._rate_override = url.get_float("rate", 0.0)
        if self._rate_override < 0:
            raise SourceError(f"source URL {url.raw!r}: rate must be positive")
        self._trial: C3DTrial | None = None
        self._i = 0
        self._t0_mono = 0.0
        self._t0_us = 0

    @property
    def rate_hz(self) -> float:
        if self._rate_override > 0:
            return self._rate_override
        return self._trial.rate_hz if self._trial is not None else 0.0

    @property
    def info(self) -> SourceInfo:
        extra: dict[str, str] = {"path": self.path, "labels": "keep" if self.keep_labels else "strip"}
        if self._trial is not None:
            extra["frames"] = str(self._trial.n_frames)
            extra["markers"] = str(int(self._trial.is_marker.sum()))
        return SourceInfo(
            url=self.url.raw,
            kind="c3d",
            description=f"C3D replay of {self.path}",
            rate_hz=self.rate_hz,
            extra=extra,
        )

    async def open(self) -> None:
        trial = await asyncio.to_thread(read_c3d, self.path)
        self._trial = trial
        idx = trial.marker_indices
        self._pts = np.ascontiguousarray(trial.points[:, idx, :])
        self._res = np.ascontiguousarray(trial.residuals[:, idx])
        names = tuple(trial.labels[i] for i in idx)
        unl = trial.is_unlabeled[idx]
        self._labels = names
        self._ids = np.where(unl, NO_ID, np.arange(len(idx))).astype(np.int64)
        self._i = 0
        self._t0_mono = time.monotonic()
        self._t0_us = now_us()
        log.info(
            "C3D replay of %s: %d frames, %d markers at %.1f Hz",
            self.path,
            trial.n_frames,
            len(idx),
            self.rate_hz,
        )

    async def read(self) -> MarkerFrame | None:
        trial = self._trial
        if trial is None or self._closed:
            return None
        n = trial.n_frames
        if n == 0 or (self._i >= n and not self.loop):
            return None
        k = self._i % n
        dt_s = self._i / self.rate_hz
        if not self.fast:
            delay = self._t0_mono + dt_s - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
        else:
            await asyncio.sleep(0)
        pts = self._pts[k]
        keep = np.isfinite(pts).all(axis=1)
        frame = MarkerFrame(
            points=np.ascontiguousarray(pts[keep]),
            ids=self._ids[keep] if self.keep_labels else None,
            residuals=self._res[k][keep],
            frame=trial.first_frame + self._i,
            t_capture_us=self._t0_us + round(dt_s * 1e6),
            t_receive_us=now_us(),
            source_id=self.url.raw,
            labels=self._labels if self.keep_labels else None,
        )
        self._i += 1
        return frame

    async def close(self) -> None:
        self._trial = None


def url_path(url: SourceUrl) -> str:
    """The file path of a ``file://`` URL: ``file:///abs/x.c3d``, ``file://rel/x.c3d`` or ``file:x.c3d``."""
    path = url.netloc + url.path if url.netloc not in ("", "localhost") else url.path
    if not path:
        raise SourceError(f"source URL {url.raw!r} names no file")
    return path
