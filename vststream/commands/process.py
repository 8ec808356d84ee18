"""``vststream process``: the daemon's labeler and solver over a recording, offline.

    vststream process --model Subject.vsk --input trial.c3d --output out.jsonl
    vststream process --model A.vsk --model B.vsk --input session.vstm --output out.jsonl
    vststream process --model RoboSM.vsk --input RoboStatic.c3d --unlabeled --report --output out.jsonl

Writes one JSON line per frame in exactly the WebSocket frame schema (PROTOCOLS.md section 2:
``markers`` = the labels it assigned, ``segments`` p/q/occluded, ``unlabeled``, ``latency_us``
with ``label`` and ``solve``), then prints a summary: frames, mean and p99 solve time, residual
RMS, occluded-segment frames, and the labeler's counters.

Inputs: a labeled ``.c3d`` (its marker points arrive with ids named by the file's labels, so
the labeler gates them instead of assigning them; ``*N`` unlabeled reconstructions come without
ids), or a ``.vstm`` recording (unlabeled points; ids without names are not used).
``--unlabeled`` (C3D only) keeps the points labeled as model markers plus the file's ``*N``
reconstructions (real ghosts), strips the labels and shuffles the points of every frame (seeded),
so the labeling can be checked against the file's own labels: ``--report`` prints correct /
wrong / missed % of the visible model markers.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np
import numpy.typing as npt

from vststream.errors import VstStreamError
from vststream.frames import NO_ID, MarkerFrame, PoseFrame, now_us
from vststream.kinematics.tree import Skeleton

NAME = "process"
HELP = "label and solve a recording (.c3d or .vstm) offline; one WebSocket-schema JSON line per frame"

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: Largest number of models one run may name.
MAX_MODELS = 16


class ProcessError(VstStreamError):
    """A bad input or model for ``vststream process``."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", action="append", required=True, metavar="MODEL",
                        help="subject model (.vsk/.vst); repeat for several subjects (the same file twice works)")
    parser.add_argument("--input", required=True, metavar="FILE", help="recording: .c3d or .vstm")
    parser.add_argument("--output", required=True, metavar="OUT.jsonl", help="where to write the frames ('-' = stdout)")
    parser.add_argument("--unlabeled", action="store_true",
                        help="C3D: keep model markers and *N reconstructions, strip labels, shuffle (checks labeling)")
    parser.add_argument("--report", action="store_true", help="with --unlabeled: labeling correct/wrong/missed %% against the file")
    parser.add_argument("--frames", metavar="A:B", help="frames to process, 0-based, half open (default: all)")
    parser.add_argument("--rate", type=float, default=None, help="capture rate in Hz (default: from the file, else 100)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the --unlabeled shuffle")


@dataclass(slots=True)
class _Input:
    frames: list[MarkerFrame]
    rate_hz: float
    #: per frame, per point: (subject index, marker index) truth from the file's labels, or (-1, -1)
    truth: list[IntArray] | None = None
    labels: tuple[str, ...] = ()
    notes: list[str] = field(default_factory=list)


def _frames_slice(text: str | None, n: int) -> slice:
    if not text:
        return slice(0, n)
    a, sep, b = text.partition(":")
    try:
        start = int(a) if a.strip() else 0
        stop = int(b) if sep and b.strip() else (n if sep else start + 1)
    except ValueError:
        raise ProcessError(f"--frames {text!r}: expected A:B with integers") from None
    start = max(0, start + n if start < 0 else start)
    stop = min(n, stop + n if stop < 0 else stop)
    if stop <= start:
        raise ProcessError(f"--frames {text!r} selects no frame of the {n} in the input")
    return slice(start, stop)


def load_models(paths: list[str]) -> list[tuple[str, Skeleton]]:
    from vststream.kinematics import compile as compile_model
    from vststream.template import DEMO_SPEC, load_spec
    from vststream.template.symmetry import model_pair_warnings

    if len(paths) > MAX_MODELS:
        raise ProcessError(f"{len(paths)} models is over the limit of {MAX_MODELS}")
    out: list[tuple[str, Skeleton]] = []
    names: set[str] = set()
    for p in paths:
        path = Path(p)
        if p.strip().lower() != DEMO_SPEC and not path.is_file():
            what = "is a directory, not a model file" if path.is_dir() else "does not exist"
            raise ProcessError(f"model {p!r} {what}")
        model = load_spec(p)
        skel = compile_model(model)
        for msg in model_pair_warnings(model):  # what makes its labels disagree with a trial: said once
            print(f"vststream process: model {p}: {msg}", file=sys.stderr)
        base = skel.name or path.stem
        name = base
        k = 2
        while name in names:  # the same model twice: Demo, Demo2 (as serve and the simulator name them)
            name = f"{base}{k}"
            k += 1
        names.add(name)
        out.append((name, skel))
    return out


def _marker_owner(subjects: list[tuple[str, Skeleton]], label: str, prefix: str) -> tuple[int, int]:
    pre = prefix.rstrip(":")
    for k, (name, skel) in enumerate(subjects):
        if pre and len(subjects) > 1 and pre != name and pre != skel.name:
            continue
        if label in skel.marker_names:
            return k, skel.marker_names.index(label)
    return -1, -1


def read_c3d_input(path: Path, subjects: list[tuple[str, Skeleton]], *, unlabeled: bool, sel: str | None,
                   seed: int, rate: float | None) -> _Input:
    from vststream.sources.c3d import read_c3d

    trial = read_c3d(path)
    rate_hz = float(rate or trial.rate_hz or 100.0)
    idx = [int(i) for i in trial.marker_indices]
    owner = [_marker_owner(subjects, trial.labels[i], trial.prefixes[i]) for i in idx]
    notes: list[str] = []
    for k, (name, skel) in enumerate(subjects):
        have = {o[1] for o in owner if o[0] == k}
        absent = [skel.marker_names[m] for m in range(skel.n_markers) if m not in have]
        if absent:
            notes.append(f"model {name!r}: {len(absent)} of its {skel.n_markers} markers are not in the input: "
                         + ", ".join(absent))
    if unlabeled:
        keep = [j for j, i in enumerate(idx) if owner[j][0] >= 0 or trial.is_unlabeled[i]]
    else:
        keep = list(range(len(idx)))
    cols = [idx[j] for j in keep]
    own = np.array([owner[j] for j in keep], dtype=np.int64).reshape(-1, 2)
    names = tuple(f"{trial.prefixes[i]}{trial.labels[i]}" for i in cols)
    ids_all = np.array([j if own[j, 0] >= 0 else NO_ID for j in range(len(cols))], dtype=np.int64)
    sl = _frames_slice(sel, trial.n_frames)
    rng = np.random.default_rng(seed)
    frames: list[MarkerFrame] = []
    truth: list[IntArray] = []
    pts_all = trial.points[sl][:, cols, :] if cols else np.zeros((sl.stop - sl.start, 0, 3))
    for f in range(pts_all.shape[0]):
        p = pts_all[f]
        ok = np.isfinite(p).all(axis=1)
        sel_i = np.flatnonzero(ok)
        if unlabeled:
            sel_i = rng.permutation(sel_i)
        fno = trial.first_frame + sl.start + f
        t_us = round((sl.start + f) * 1e6 / rate_hz)
        if unlabeled:
            frames.append(MarkerFrame(points=np.ascontiguousarray(p[sel_i]), frame=fno, t_capture_us=t_us,
                                      t_receive_us=t_us, source_id=str(path)))
        else:
            frames.append(MarkerFrame(points=np.ascontiguousarray(p[sel_i]), ids=ids_all[sel_i], labels=names,
                                      frame=fno, t_capture_us=t_us, t_receive_us=t_us, source_id=str(path)))
        truth.append(own[sel_i])
    return _Input(frames=frames, rate_hz=rate_hz, truth=truth, labels=names, notes=notes)


def read_vstm_input(path: Path, *, sel: str | None, rate: float | None) -> _Input:
    from vststream.wire import vstm
    from vststream.wire.recording import RecordingFormatError, iter_recording

    frames: list[MarkerFrame] = []
    notes: list[str] = []
    ids_seen = False
    try:
        for msg in iter_recording(path):
            d = vstm.decode(msg)
            if not isinstance(d, vstm.Decoded):
                continue
            ids_seen |= d.ids is not None
            frames.append(MarkerFrame(points=d.points, frame=d.frame, t_capture_us=d.t_capture_us,
                                      t_receive_us=d.t_capture_us, source_id=str(path)))
    except (OSError, RecordingFormatError) as exc:
        raise ProcessError(f"{path}: {exc}") from None
    if ids_seen:
        notes.append("the recording's point ids carry no marker names: they are not used, every frame is labeled")
    sl = _frames_slice(sel, len(frames))
    frames = frames[sl]
    rate_hz = rate
    if rate_hz is None:
        t = np.array([f.t_capture_us for f in frames[:1000]], dtype=np.float64)
        dt = np.diff(t)
        dt = dt[dt > 0]
        rate_hz = float(1e6 / np.median(dt)) if dt.size else 100.0
    return _Input(frames=frames, rate_hz=float(rate_hz), notes=notes)


def _encode(pf: PoseFrame) -> bytes:
    from vststream.wire.pose_json import FrameEncoder

    return FrameEncoder(pf, t_publish_us=now_us()).json()


@dataclass(slots=True)
class _Tally:
    correct: int = 0
    wrong: int = 0
    missed: int = 0
    visible: int = 0
    ghosts_taken: int = 0
    #: per (subject, marker): frames labeled wrong and frames missed while visible
    marker_wrong: dict[tuple[int, int], int] = field(default_factory=dict)
    marker_missed: dict[tuple[int, int], int] = field(default_factory=dict)


def _score(pf: PoseFrame, frame: MarkerFrame, truth: IntArray, tally: _Tally) -> None:
    pts = frame.points
    for k, sp in enumerate(pf.subjects):
        vis_pts = np.flatnonzero(truth[:, 0] == k)
        want = np.full(len(sp.marker_names), -1, dtype=np.int64)
        want[truth[vis_pts, 1]] = vis_pts
        got = np.full(len(sp.marker_names), -1, dtype=np.int64)
        lm = np.isfinite(sp.markers).all(axis=1)
        if lm.any() and pts.shape[0]:
            eq = np.all(sp.markers[lm][:, None, :] == pts[None, :, :], axis=2)
            has = eq.any(axis=1)
            got_l = np.where(has, eq.argmax(axis=1), -1)
            got[np.flatnonzero(lm)] = got_l
        vis = want >= 0
        tally.visible += int(vis.sum())
        tally.correct += int(np.sum(vis & (got == want)))
        tally.wrong += int(np.sum(vis & (got >= 0) & (got != want)))
        tally.missed += int(np.sum(vis & (got < 0)))
        for m in np.flatnonzero(vis & (got >= 0) & (got != want)):
            tally.marker_wrong[(k, int(m))] = tally.marker_wrong.get((k, int(m)), 0) + 1
        for m in np.flatnonzero(vis & (got < 0)):
            tally.marker_missed[(k, int(m))] = tally.marker_missed.get((k, int(m)), 0) + 1
        tally.ghosts_taken += int(np.sum((got >= 0) & ~vis))


def _marker_breakdown(tally: _Tally, subjects: list[tuple[str, Skeleton]]) -> str:
    """One line: each marker labeled wrong or missed in some frame, worst first, as
    ``[subject:]NAME wrong W missed M`` (frames), so a report says where labeling fails."""
    keys = set(tally.marker_wrong) | set(tally.marker_missed)
    if not keys:
        return "labeling per marker: every visible marker correct in every frame"
    rows = sorted(keys, key=lambda km: -(tally.marker_wrong.get(km, 0) + tally.marker_missed.get(km, 0)))
    parts = []
    for k, m in rows:
        name = subjects[k][1].marker_names[m]
        if len(subjects) > 1:
            name = f"{subjects[k][0]}:{name}"
        parts.append(f"{name} wrong {tally.marker_wrong.get((k, m), 0)} missed {tally.marker_missed.get((k, m), 0)}")
    return "labeling per marker (frames): " + ", ".join(parts)


def run(args: argparse.Namespace, *, out_stream: TextIO | None = None) -> int:
    from vststream.labeling.processor import FrameProcessor

    stdout = out_stream or sys.stdout
    subjects = load_models(list(args.model))
    path = Path(args.input)
    if not path.is_file():
        what = "is a directory, not a recording" if path.is_dir() else "does not exist"
        raise ProcessError(f"input {args.input!r} {what}")
    if args.rate is not None and not args.rate > 0:
        raise ProcessError(f"--rate {args.rate:g}: the capture rate must be a positive number of Hz")
    suffix = path.suffix.lower()
    if suffix == ".c3d":
        inp = read_c3d_input(path, subjects, unlabeled=bool(args.unlabeled), sel=args.frames, seed=int(args.seed),
                             rate=args.rate)
    elif suffix == ".vstm":
        if args.unlabeled or args.report:
            raise ProcessError("--unlabeled and --report need a labeled .c3d input (a .vstm is unlabeled already)")
        inp = read_vstm_input(path, sel=args.frames, rate=args.rate)
    else:
        raise ProcessError(f"input {args.input!r}: expected a .c3d or .vstm file")
    for note in inp.notes:
        print(f"vststream process: {note}", file=sys.stderr)
    if args.report and not args.unlabeled:
        print("vststream process: --report scores the labeling of --unlabeled runs; ids were given here", file=sys.stderr)
    proc = FrameProcessor(subjects, rate_hz=inp.rate_hz)
    solve_us: list[int] = []
    label_us: list[int] = []
    sq_sum = 0.0
    sq_n = 0
    occluded_frames = 0
    tally = _Tally()
    t0 = time.perf_counter()
    out: TextIO
    close = False
    if args.output == "-":
        out = stdout
    else:
        try:
            out = open(args.output, "w", encoding="utf-8")  # noqa: SIM115 - closed below
        except OSError as exc:
            raise ProcessError(f"cannot write {args.output!r}: {exc.strerror}") from None
        close = True
    try:
        for i, mf in enumerate(inp.frames):
            pf = proc.process(mf)
            out.write(_encode(pf).decode("utf-8"))
            out.write("\n")
            solve_us.append(int(pf.latency_us.get("solve", 0)))
            label_us.append(int(pf.latency_us.get("label", 0)))
            for sp in pf.subjects:
                r = sp.residuals[np.isfinite(sp.residuals)]
                sq_sum += float(np.sum(r * r))
                sq_n += int(r.size)
                occluded_frames += int(np.sum(sp.occluded))
            if args.report and args.unlabeled and inp.truth is not None:
                _score(pf, mf, inp.truth[i], tally)
    finally:
        if close:
            out.close()
    wall = time.perf_counter() - t0
    n = len(inp.frames)
    sv = np.array(solve_us or [0], dtype=np.float64)
    lv = np.array(label_us or [0], dtype=np.float64)
    rms = float(np.sqrt(sq_sum / sq_n)) if sq_n else float("nan")
    st = proc.stats
    print(f"frames: {n} ({n / wall if wall > 0 else 0.0:.0f} frames/s, {len(subjects)} subject(s), {inp.rate_hz:g} Hz)",
          file=stdout)
    print(f"solve: mean {sv.mean():.0f} us, p99 {np.percentile(sv, 99):.0f} us; "
          f"label: mean {lv.mean():.0f} us, p99 {np.percentile(lv, 99):.0f} us", file=stdout)
    print(f"residual RMS: {rms:.2f} mm", file=stdout)
    print(f"occluded-segment frames: {occluded_frames}", file=stdout)
    print("labeler: " + ", ".join(f"{k} {v}" for k, v in st.items()), file=stdout)
    if args.report and args.unlabeled:
        v = max(tally.visible, 1)
        print(f"labeling vs file labels: correct {100.0 * tally.correct / v:.2f} %, wrong {100.0 * tally.wrong / v:.2f} %, "
              f"missed {100.0 * tally.missed / v:.2f} % of {tally.visible} visible markers; "
              f"{tally.ghosts_taken} unlabeled points taken as markers", file=stdout)
        print(_marker_breakdown(tally, subjects), file=stdout)
    return 0
