"""``vststream calibrate``: a template and a static trial become a subject file (.vsk).

    vststream calibrate --model RoboSM.vsk --static Static.c3d --output Subject.vsk
    vststream calibrate --model T.vst --static static.vstm --unlabeled --frames 0:240 --output S.vsk

Labeled C3D: markers are matched to the model by label (subject prefixes removed; ``--name``
picks one subject of a multi-subject trial). Unlabeled (``--unlabeled``, a .c3d or .vstm): the
labeler (``vststream.labeling.processor.FrameProcessor``) labels the frames against the template
first, and the frames in which it tracks the subject are used. The report (residual before and
after, fitted and held parameters) goes to stdout; the subject file to ``--output``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import numpy.typing as npt

from vststream.calibration.calibrate import CalibrationOptions, calibrate_from_frames
from vststream.errors import CalibrationError, VstStreamError
from vststream.kinematics.forward import forward
from vststream.kinematics.tree import Skeleton
from vststream.template import TemplateModel, load_spec

NAME = "calibrate"
HELP = "calibrate a subject from a static trial: template (.vst/.vsk) + static trial -> subject .vsk"

FloatArray = npt.NDArray[np.float64]

#: Label-then-calibrate passes of --unlabeled before giving up on unlabeled required markers.
UNLABELED_PASSES = 3
#: How far from its predicted position a free point may be to complete a missing marker (mm).
COMPLETE_GATE_MM = 60.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, metavar="TEMPLATE", help="template .vst or another subject's .vsk")
    parser.add_argument("--static", required=True, metavar="STATIC", help="static trial: .c3d (labeled) or .c3d/.vstm with --unlabeled")
    parser.add_argument("--unlabeled", action="store_true", help="the trial's points are not labeled: label them first")
    parser.add_argument("--frames", metavar="A:B", help="frames to use, 0-based, half open (default: all)")
    parser.add_argument("--name", metavar="SUBJECT", help="subject name (default: the output file's stem); picks the subject of a multi-subject C3D")
    parser.add_argument("--output", required=True, metavar="SUBJECT.vsk", help="where to write the subject file")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="give a parameter a value before calibrating (e.g. a measured LeftLegLength); repeatable",
    )
    parser.add_argument("--fit-static-parameters", action="store_true", help="also fit StaticParameters (subject measurements)")
    parser.add_argument("--noise-mm", type=float, default=1.0, help="nominal marker noise used to judge determinability (mm)")
    parser.add_argument(
        "--max-se-mm",
        type=float,
        default=CalibrationOptions().max_se_mm,
        help="hold a length or marker coordinate the trial determines worse than this (mm, at --noise-mm)",
    )


def parse_frames(text: str | None, n: int) -> slice:
    if not text:
        return slice(0, n)
    a, sep, b = text.partition(":")
    try:
        start = int(a) if a.strip() else 0
        stop = int(b) if sep and b.strip() else (start + 1 if not sep else n)
    except ValueError:
        raise CalibrationError(f"--frames {text!r}: expected A:B with integers") from None
    if start < 0:
        start += n
    if stop < 0:
        stop += n
    start, stop = max(0, start), min(n, stop)
    if stop <= start:
        raise CalibrationError(f"--frames {text!r} selects no frame of the {n} in the trial")
    return slice(start, stop)


def _with_values(model: TemplateModel, settings: list[str]) -> TemplateModel:
    """The model with parameters set from NAME=VALUE (written as the parameter's VALUE)."""
    if not settings:
        return model
    from dataclasses import replace

    vals: dict[str, float] = {}
    names = {p.name for p in model.parameters}
    for s in settings:
        k, sep, v = s.partition("=")
        k = k.strip()
        if not sep or k not in names:
            raise CalibrationError(f"--set {s!r}: expected NAME=VALUE with a parameter of {model.name!r}")
        try:
            vals[k] = float(v)
        except ValueError:
            raise CalibrationError(f"--set {s!r}: {v!r} is not a number") from None
    params = []
    for p in model.parameters:
        if p.name in vals:
            if p.expression is not None:
                raise CalibrationError(f"--set {p.name}: the parameter is an EXPRESSION, set its inputs instead")
            p = replace(p, value=vals[p.name])
        params.append(p)
    return replace(model, parameters=tuple(params))


def _labeled_frames(path: Path, sel: str | None, subject: str | None) -> tuple[list[FloatArray], list[str], float]:
    from vststream.sources.c3d import read_c3d

    trial = read_c3d(path)
    idx = trial.marker_indices
    keep = [int(i) for i in idx if not trial.is_unlabeled[i]]
    if subject is not None and any(trial.prefixes[i] for i in keep):
        chosen = [i for i in keep if trial.prefixes[i].rstrip(":") == subject]
        if chosen:
            keep = chosen
    labels = [trial.labels[i] for i in keep]
    sl = parse_frames(sel, trial.n_frames)
    pts = trial.points[sl][:, keep, :]
    return [pts[f] for f in range(pts.shape[0])], labels, trial.rate_hz


def _unlabeled_frames(path: Path, sel: str | None, model: TemplateModel) -> tuple[list[FloatArray], list[str], float]:
    """Label the points with the project's labeler, then return the tracked frames."""
    from vststream.kinematics import compile as kcompile

    clouds: list[FloatArray] = []
    rate = 100.0
    if path.suffix.lower() == ".c3d":
        from vststream.sources.c3d import read_c3d

        trial = read_c3d(path)
        rate = trial.rate_hz
        pts = trial.marker_points()
        for f in range(pts.shape[0]):
            p = pts[f]
            clouds.append(p[np.isfinite(p).all(axis=1)])
    elif path.suffix.lower() == ".vstm":
        from vststream.wire import vstm
        from vststream.wire.recording import iter_recording

        try:
            for msg in iter_recording(path):
                d = vstm.decode(msg)
                if isinstance(d, vstm.Decoded):
                    clouds.append(d.points)
        except (OSError, ValueError) as exc:
            raise CalibrationError(f"{path}: cannot read the recording: {exc}") from None
    else:
        raise CalibrationError(f"{path}: --unlabeled reads .c3d or .vstm files")
    if not clouds:
        raise CalibrationError(f"{path}: no frames")
    sl = parse_frames(sel, len(clouds))
    chosen = clouds[sl]
    skel = kcompile(model)
    names = list(skel.marker_names)
    required = [m.name for m in model.markers if m.status in ("required", "")]
    # label with the template (the project's labeler); while required markers stay unlabeled
    # (the template is too far from this person for the labeler's gates), calibrate on what was
    # labeled, predict the missing markers from that and take the nearest free points
    frames, used = _label(chosen, model.name, skel, rate)
    if not frames:
        raise CalibrationError(f"{path}: the labeler never tracked {model.name!r} in the selected frames")
    for _pass in range(UNLABELED_PASSES):
        seen = np.asarray(np.isfinite(np.stack(frames)).all(axis=2).any(axis=0), dtype=bool).reshape(-1)
        if all(seen[names.index(n)] for n in required):
            break
        interim = calibrate_from_frames(model, frames, marker_names=names, write_vsk=False, require_markers=False)
        q_static = np.median(interim.poses, axis=0)
        predicted = forward(interim.skeleton, q_static).markers[0]
        frames = [_complete(f, used[i], predicted) for i, f in enumerate(frames)]
    return frames, list(skel.marker_names), rate


def _complete(frame: FloatArray, cloud: FloatArray, predicted: FloatArray) -> FloatArray:
    """Give the unlabeled markers of ``frame`` the free points of ``cloud`` nearest to where the
    interim calibration predicts them (one point per marker, within ``COMPLETE_GATE_MM``)."""
    from scipy.optimize import linear_sum_assignment

    out = frame.copy()
    missing = np.flatnonzero(~np.isfinite(frame).all(axis=1))
    labeled = frame[np.isfinite(frame).all(axis=1)]
    if missing.size == 0 or cloud.shape[0] == 0:
        return out
    taken = (np.abs(cloud[:, None, :] - labeled[None, :, :]).max(axis=2) == 0.0).any(axis=1) if labeled.size else np.zeros(cloud.shape[0], dtype=bool)
    free = np.flatnonzero(~taken)
    if free.size == 0:
        return out
    d = np.linalg.norm(predicted[missing][:, None, :] - cloud[free][None, :, :], axis=2)
    cost = np.where(d <= COMPLETE_GATE_MM, d, 1e9)
    rows, cols = linear_sum_assignment(cost)
    for r, c in zip(rows, cols, strict=True):
        if cost[r, c] < 1e9:
            out[missing[r]] = cloud[free[c]]
    return out


def _label(clouds: list[FloatArray], name: str, skel: Skeleton, rate: float) -> tuple[list[FloatArray], list[FloatArray]]:
    """The labeled (M, 3) frames in which the labeler tracks the subject, and their clouds."""
    from vststream.frames import MarkerFrame
    from vststream.labeling.processor import FrameProcessor

    proc = FrameProcessor([(name, skel)], rate_hz=rate)
    frames: list[FloatArray] = []
    used: list[FloatArray] = []
    for i, cloud in enumerate(clouds):
        mf = MarkerFrame.create(cloud, frame=i)
        pf = proc.process(mf)
        sp = pf.subjects[0]
        if sp.quality > 0 and np.isfinite(sp.markers).any():
            frames.append(np.asarray(sp.markers, dtype=np.float64))
            used.append(np.asarray(mf.points, dtype=np.float64))
    return frames, used


def run(args: argparse.Namespace) -> int:
    model = load_spec(args.model)
    model = _with_values(model, list(args.set))
    out = Path(args.output)
    subject = args.name or out.stem
    static = Path(args.static)
    if not static.exists():
        raise CalibrationError(f"{static}: no such file")
    if args.unlabeled:
        frames, labels, _ = _unlabeled_frames(static, args.frames, model)
    else:
        if static.suffix.lower() != ".c3d":
            raise CalibrationError(f"{static}: a labeled static trial is a .c3d file (use --unlabeled for .vstm)")
        frames, labels, _ = _labeled_frames(static, args.frames, args.name)
    if not (args.noise_mm > 0 and args.max_se_mm > 0):
        raise CalibrationError("--noise-mm and --max-se-mm must be positive")
    opts = CalibrationOptions(
        noise_mm=args.noise_mm, max_se_mm=args.max_se_mm, fit_static_parameters=args.fit_static_parameters
    )
    result = calibrate_from_frames(model, frames, marker_names=labels, subject=subject, options=opts)
    print(result.report.format())
    try:
        out.write_bytes(result.vsk_bytes)
    except OSError as exc:
        raise VstStreamError(f"{out}: cannot write: {exc.strerror or exc}") from None
    print(f"wrote {out} ({len(result.vsk_bytes)} bytes)", file=sys.stderr)
    return 0
