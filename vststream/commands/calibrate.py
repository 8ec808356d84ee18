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
from vststream.template import TemplateModel, load

NAME = "calibrate"
HELP = "calibrate a subject from a static trial: template (.vst/.vsk) + static trial -> subject .vsk"

FloatArray = npt.NDArray[np.float64]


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
    try:
        from vststream.labeling.processor import FrameProcessor
    except ImportError as exc:  # pragma: no cover - the labeler is part of the package
        raise CalibrationError(f"--unlabeled needs the labeler: {exc}") from None
    from vststream.frames import MarkerFrame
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
    skel = kcompile(model)
    proc = FrameProcessor([(model.name, skel)], rate_hz=rate)
    frames: list[FloatArray] = []
    for i, cloud in enumerate(clouds[sl]):
        pf = proc.process(MarkerFrame.create(cloud, frame=i))
        sp = pf.subjects[0]
        if sp.quality > 0 and np.isfinite(sp.markers).any():
            frames.append(np.asarray(sp.markers, dtype=np.float64))
    if not frames:
        raise CalibrationError(f"{path}: the labeler never tracked {model.name!r} in the selected frames")
    return frames, list(skel.marker_names), rate


def run(args: argparse.Namespace) -> int:
    model = load(args.model)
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
    opts = CalibrationOptions(noise_mm=args.noise_mm, fit_static_parameters=args.fit_static_parameters)
    result = calibrate_from_frames(model, frames, marker_names=labels, subject=subject, options=opts)
    print(result.report.format())
    try:
        out.write_bytes(result.vsk_bytes)
    except OSError as exc:
        raise VstStreamError(f"{out}: cannot write: {exc.strerror or exc}") from None
    print(f"wrote {out} ({len(result.vsk_bytes)} bytes)", file=sys.stderr)
    return 0
