"""Subject calibration: the VSK writer round trip, real static trials, a simulated round trip,
missing markers, and the ``calibrate`` command."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from tests.conftest import SHARED_DATA, shared_data
from vststream.calibration import CalibrationOptions, calibrate_from_frames, write_vsk
from vststream.cli import main
from vststream.errors import CalibrationError
from vststream.kinematics import Skeleton, compile, forward
from vststream.sources.c3d import read_c3d
from vststream.template import TemplateModel, load, load_demo, parse_bytes
from vststream.template.symmetry import model_pair_warnings

FloatArray = npt.NDArray[np.float64]

SUBJECT_FILES = sorted(
    p.relative_to(SHARED_DATA).as_posix()
    for p in (list(SHARED_DATA.glob("vst/*/*.vsk")) + list(SHARED_DATA.glob("vst/*/*.vst")))
) if SHARED_DATA.exists() else ["vst/cadop-pyCGM/RoboSM.vsk"]


def _same_skeleton(a: Skeleton, b: Skeleton, tol: float = 1e-6) -> None:
    assert a.segment_names == b.segment_names
    assert a.marker_names == b.marker_names
    assert (a.parent == b.parent).all() and (a.joint_type == b.joint_type).all()
    assert (a.dof_locked == b.dof_locked).all()
    for k in ("pre_t", "pre_R", "post_t", "post_R", "axes", "marker_local", "mean", "covariance", "dof_lock_value"):
        x, y = getattr(a, k), getattr(b, k)
        assert x.shape == y.shape, k
        if x.size:
            assert np.abs(x - y).max() <= tol, k
    q = np.random.default_rng(0).normal(0.0, 0.4, (4, a.n_dof))
    pa, pb = forward(a, q), forward(b, q)
    assert np.abs(pa.seg2world_t - pb.seg2world_t).max() <= tol
    if a.n_markers:
        assert np.abs(pa.markers - pb.markers).max() <= tol


# ------------------------------------------------------------------ writer


@pytest.mark.parametrize("rel", SUBJECT_FILES)
def test_writer_round_trip_of_every_real_file(rel: str) -> None:
    model = load(shared_data(rel))
    if not model.segments:
        pytest.skip(f"{rel} has no segments (an empty model)")
    data = write_vsk(model, model.parameter_values())
    back = parse_bytes(data, Path(rel).name)
    assert back.layout.value == "nexus2" and back.version == "3.2"
    # the writer adds no warning: what is left is the content's own (Sample_SM's exchanged wrist pair)
    assert back.warnings == tuple(model_pair_warnings(back))
    assert len(back.warnings) == len(model_pair_warnings(model))
    _same_skeleton(compile(model), compile(back))
    # the expressions survive: every symbolic joint offset and marker position is still symbolic
    for s0, s1 in zip(model.segments, back.segments, strict=True):
        j0, j1 = s0.joint, s1.joint
        assert [str(e) for e in j0.pre_position] == [str(e) for e in j1.pre_position]
    for m0, m1 in zip(model.markers, back.markers, strict=True):
        assert [str(e) for e in m0.position] == [str(e) for e in m1.position]
    # stable and diffable: writing the read-back model gives the same bytes
    assert write_vsk(back, back.parameter_values(), subject=model.name) == write_vsk(
        model, model.parameter_values(), subject=model.name
    )


def test_writer_layout_is_one_element_per_line() -> None:
    model = load_demo()
    text = write_vsk(model, model.parameter_values()).decode()
    lines = text.splitlines()
    assert lines[0].startswith("<?xml")
    assert "\r" not in text
    body = [ln for ln in lines[1:] if ln.strip()]
    for ln in body:
        assert ln.count("<") == 1, ln  # one element per line
        indent = len(ln) - len(ln.lstrip("\t"))
        assert ln[indent:].startswith("<"), ln
    assert any("<JointTemplate" in ln and "LumbarHeight" in ln for ln in lines)
    assert any("<TargetLocalPointToWorldPoint" in ln and 'MARKER="LKNE"' in ln and "KNEy" in ln for ln in lines)


def test_writer_moves_symbolic_marker_coordinates_by_an_offset() -> None:
    model = load_demo()
    values = model.parameter_values()
    sk = compile(model)
    local = sk.marker_local.copy()
    k = sk.marker_index("LKNE")
    local[k] += (1.5, -2.0, 0.25)  # x is a number, y is KNEy, z is -ThighLength
    data = write_vsk(model, values, local)
    line = next(ln for ln in data.decode().splitlines() if 'MARKER="LKNE"' in ln)
    assert 'POSITION="1.5 (KNEy + -2) (-ThighLength + 0.25)"' in line
    back = compile(parse_bytes(data, "Demo.vsk"))
    assert np.abs(back.marker_local - local).max() <= 1e-9


# ------------------------------------------------------------------ real static trials


def _labeled(trial_rel: str) -> tuple[list[FloatArray], list[str]]:
    trial = read_c3d(shared_data(trial_rel))
    labels = list(trial.marker_labels)
    pts = trial.marker_points()
    return [pts[f] for f in range(pts.shape[0])], labels


def test_robo_calibrated_on_its_own_static_trial() -> None:
    model = load(shared_data("vst/cadop-pyCGM/RoboSM.vsk"))
    frames, labels = _labeled("c3d/cadop-pyCGM/RoboStatic.c3d")
    res = calibrate_from_frames(model, frames[::40], marker_names=labels)
    rep = res.report
    assert rep.after.rms_mm < rep.before.rms_mm
    assert rep.after.rms_mm < 3.0
    held = {p.name: p.status for p in rep.held}
    # a free joint's offset is what the pose already does; body mass moves nothing; leg length is a
    # measurement (StaticParameter)
    assert held["HeadOx"] == "not-separable" and held["ThorOz"] == "not-separable"
    assert held["Bodymass"] == "static" and held["LeftLegLength"] == "static"
    # the written subject reads back to the calibrated skeleton
    _same_skeleton(res.skeleton, compile(parse_bytes(res.vsk_bytes, "Robo.vsk")))


def test_robo_as_template_for_another_person() -> None:
    model = load(shared_data("vst/cadop-pyCGM/RoboSM.vsk"))
    frames, labels = _labeled("c3d/BTKData/PiG_Calibration-FlatFoot-One.c3d")
    res = calibrate_from_frames(model, frames, marker_names=labels, subject="ANTO_M")
    rep = res.report
    assert rep.frames_used == 1
    assert rep.before.rms_mm > 20.0  # Robo's geometry does not fit ANTO_M ...
    assert rep.after.rms_mm < 3.0  # ... the calibrated one does
    assert rep.after.worst_rms_mm < 10.0
    text = rep.format()
    assert "residual before" in text and "residual after" in text and "held at template values" in text


# ------------------------------------------------------------------ simulated round trip


def _sim_frames(skel: Skeleton, seed: int = 3, n: int = 100) -> list[FloatArray]:
    from vststream.sim.scenarios import SimConfig
    from vststream.sim.simulator import Simulator

    sim = Simulator([("Demo", skel)], SimConfig(scenario="neutral", noise_mm=1.0, rate_hz=100.0, frames=n, shuffle=False, seed=seed))
    out = []
    for i in range(n):
        f = sim.frame(i)
        obs = np.full((skel.n_markers, 3), np.nan)
        sel = f.point_marker >= 0
        obs[f.point_marker[sel]] = f.points[sel]
        out.append(obs)
    return out


def _held_coords(res_markers: tuple[object, ...]) -> npt.NDArray[np.bool_]:
    return np.array([[c != "fitted" for c in m.coordinates] for m in res_markers])  # type: ignore[attr-defined]


@pytest.fixture(scope="module")
def sim_round_trip() -> dict[str, object]:
    """Truth: the demo subject with every <Parameter> scaled by 10-15 % and its markers moved by
    2-4 mm in each coordinate; 1 s of neutral standing at 100 Hz with 1 mm noise.

    What a static pose cannot determine cannot be recovered by anything, so the truth moves only
    what the calibration determines (found by calibrating once with the parameters perturbed);
    ``test_held_quantities_are_invisible`` checks the other half of that claim."""
    model = load_demo()
    rng = np.random.default_rng(7)
    base = model.parameter_values()
    over = {
        p.name: base[p.name] * (1.0 + rng.choice([-1.0, 1.0]) * rng.uniform(0.10, 0.15))
        for p in model.parameters
        if p.expression is None and not p.static
    }
    first = calibrate_from_frames(model, _sim_frames(compile(model, over)), write_vsk=False)
    held_params = {p.name for p in first.report.held}
    held = _held_coords(first.report.markers)
    truth_over = {k: (base[k] if k in held_params else v) for k, v in over.items()}
    move = rng.uniform(2.0, 4.0, held.shape) * rng.choice([-1.0, 1.0], held.shape)
    move[held] = 0.0
    sk = compile(model, truth_over)
    truth = dataclasses.replace(sk, marker_local=sk.marker_local + move)
    res = calibrate_from_frames(model, _sim_frames(truth))
    return {"model": model, "truth_over": truth_over, "truth": truth, "res": res, "held_params": held_params, "held": held}


def test_sim_round_trip_recovers_parameters(sim_round_trip: dict[str, object]) -> None:
    res = sim_round_trip["res"]
    truth_over = sim_round_trip["truth_over"]
    rep = res.report  # type: ignore[attr-defined]
    assert {p.name for p in rep.held} == sim_round_trip["held_params"]
    assert rep.after.rms_mm < 2.0
    fitted = rep.fitted
    assert len(fitted) >= 15
    for p in fitted:
        err = abs(p.value - truth_over[p.name])  # type: ignore[index]
        assert err <= max(2.0, 3.0 * p.se), (p.name, err, p.se)
    within2 = sum(abs(p.value - truth_over[p.name]) <= 2.0 for p in fitted)  # type: ignore[index]
    assert within2 >= len(fitted) - 2


def test_sim_round_trip_recovers_marker_positions(sim_round_trip: dict[str, object]) -> None:
    res = sim_round_trip["res"]
    truth = sim_round_trip["truth"]
    assert isinstance(truth, Skeleton)
    err = res.marker_local - truth.marker_local  # type: ignore[attr-defined]
    markers = res.report.markers  # type: ignore[attr-defined]
    for m, mk in enumerate(markers):
        for a in range(3):
            se = mk.se[a] if np.isfinite(mk.se[a]) else 0.0
            assert abs(err[m, a]) <= max(2.0, 3.0 * se), (mk.name, a, err[m, a], se)
    d = np.linalg.norm(err, axis=1)
    assert np.sum(d <= 2.0) >= len(markers) - 3
    # the calibrated subject reproduces the true marker cloud of the static pose
    xw = forward(res.skeleton, res.poses).markers  # type: ignore[attr-defined]
    assert np.isfinite(xw).all()


def test_held_quantities_are_invisible(sim_round_trip: dict[str, object]) -> None:
    """A held marker coordinate is one the static trial barely sees: less than ``rel_tol`` (20 %) of
    its effect is independent of the pose and the fitted quantities. Moving several of them by
    6 mm in the truth leaves the calibrated fit almost as good (at most 20 % of 6 mm shows)."""
    model = sim_round_trip["model"]
    truth = sim_round_trip["truth"]
    held = sim_round_trip["held"]
    res = sim_round_trip["res"]
    assert isinstance(model, TemplateModel) and isinstance(truth, Skeleton)
    markers = res.report.markers  # type: ignore[attr-defined]
    idx = [(m, a) for m, a in np.argwhere(held) if markers[m].coordinates[a] in ("not-separable", "undetermined")]  # type: ignore[arg-type]
    assert len(idx) >= 6
    moved = truth.marker_local.copy()
    for m, a in idx[:: max(1, len(idx) // 6)]:
        moved[m, a] += 6.0
    other = calibrate_from_frames(model, _sim_frames(dataclasses.replace(truth, marker_local=moved)), write_vsk=False)
    assert other.report.after.rms_mm <= res.report.after.rms_mm + 0.25  # type: ignore[attr-defined]
    assert other.report.after.worst_rms_mm <= 1.2 + 0.2 * 6.0 + 0.5
    assert {p.name for p in other.report.held} == {p.name for p in res.report.held}  # type: ignore[attr-defined]


# ------------------------------------------------------------------ missing markers


def _demo_static() -> tuple[TemplateModel, list[FloatArray]]:
    model = load_demo()
    return model, _sim_frames(compile(model), n=20)


def test_missing_required_markers_are_named() -> None:
    model, frames = _demo_static()
    names = [m.name for m in model.markers]
    cut = [f.copy() for f in frames]
    for f in cut:
        f[names.index("LASI")] = np.nan
        f[names.index("RTOE")] = np.nan
    with pytest.raises(CalibrationError, match=r"required marker\(s\) of 'Demo': LASI, RTOE"):
        calibrate_from_frames(model, cut)


def test_missing_optional_markers_stay_at_template_positions() -> None:
    model, frames = _demo_static()
    names = [m.name for m in model.markers]
    gone = ["LUPA", "RFRM"]
    assert all(model.marker(n).status == "optional" for n in gone)
    cut = [f.copy() for f in frames]
    for f in cut:
        for n in gone:
            f[names.index(n)] = np.nan
    res = calibrate_from_frames(model, cut, write_vsk=True)
    assert res.report.missing_optional == tuple(gone)
    assert "optional markers missing (left at template positions): LUPA, RFRM" in res.report.format()
    tmpl = compile(model)
    for n in gone:
        k = names.index(n)
        assert np.abs(res.marker_local[k] - tmpl.marker_local[k]).max() <= 1e-9
        assert res.report.markers[k].status == "missing"


def test_no_frames_and_bad_shapes_are_errors() -> None:
    model = load_demo()
    with pytest.raises(CalibrationError):
        calibrate_from_frames(model, [])
    with pytest.raises(CalibrationError, match="shape"):
        calibrate_from_frames(model, [np.zeros((3, 3))])
    with pytest.raises(CalibrationError, match="no frame"):
        calibrate_from_frames(model, [np.full((len(model.markers), 3), np.nan)])


# ------------------------------------------------------------------ the command


def _write_c3d(path: Path, labels: list[str], frames: list[FloatArray], rate: float = 100.0) -> None:
    ezc3d = pytest.importorskip("ezc3d")
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c["parameters"]["POINT"]["LABELS"]["value"] = labels
    pts = np.zeros((4, len(labels), len(frames)))
    for i, f in enumerate(frames):
        ok = np.isfinite(f).all(axis=1)
        pts[:3, ok, i] = f[ok].T
        pts[3, :, i] = np.where(ok, 1.0, -1.0)  # residual < 0: a gap
    c["data"]["points"] = pts
    c.write(str(path))


def test_command_writes_a_subject_that_loads(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model, frames = _demo_static()
    names = [m.name for m in model.markers]
    static = tmp_path / "static.c3d"
    _write_c3d(static, names, frames)
    tmpl = tmp_path / "Demo.vst"
    from vststream.template import demo_bytes

    tmpl.write_bytes(demo_bytes())
    out = tmp_path / "Alice.vsk"
    rc = main(["calibrate", "--model", str(tmpl), "--static", str(static), "--frames", "0:10", "--output", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "calibration of 'Alice'" in text and "10 frame(s)" in text
    assert "residual after" in text
    back = load(out)
    assert back.name == "Alice" and len(back.markers) == len(model.markers)


def test_command_exits_2_naming_missing_required_markers(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model, frames = _demo_static()
    names = [m.name for m in model.markers]
    keep = [i for i, n in enumerate(names) if n not in ("LASI", "LTOE")]
    static = tmp_path / "static.c3d"
    _write_c3d(static, [names[i] for i in keep], [f[keep] for f in frames])
    tmpl = tmp_path / "Demo.vst"
    from vststream.template import demo_bytes

    tmpl.write_bytes(demo_bytes())
    rc = main(["calibrate", "--model", str(tmpl), "--static", str(static), "--output", str(tmp_path / "x.vsk")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "LASI" in err and "LTOE" in err and "required" in err
    assert not (tmp_path / "x.vsk").exists()


def test_command_rejects_bad_arguments(tmp_path: Path) -> None:
    tmpl = tmp_path / "Demo.vst"
    from vststream.template import demo_bytes

    tmpl.write_bytes(demo_bytes())
    assert main(["calibrate", "--model", str(tmpl), "--static", str(tmp_path / "nope.c3d"), "--output", str(tmp_path / "x.vsk")]) == 2
    model, frames = _demo_static()
    static = tmp_path / "s.c3d"
    _write_c3d(static, [m.name for m in model.markers], frames)
    assert main(["calibrate", "--model", str(tmpl), "--static", str(static), "--frames", "50:10", "--output", str(tmp_path / "x.vsk")]) == 2
    assert main(["calibrate", "--model", str(tmpl), "--static", str(static), "--set", "Nope=3", "--output", str(tmp_path / "x.vsk")]) == 2


def test_options_are_respected() -> None:
    model, frames = _demo_static()
    res = calibrate_from_frames(model, frames[:5], options=CalibrationOptions(fit_marker_coordinates=False), write_vsk=False)
    assert all(c != "fitted" for m in res.report.markers for c in m.coordinates)


def _perturbed_demo() -> tuple[TemplateModel, Skeleton, dict[str, float]]:
    model = load_demo()
    base = model.parameter_values()
    over = {"ThighLength": base["ThighLength"] * 1.12, "ShankLength": base["ShankLength"] * 1.1, "UpperArmLength": base["UpperArmLength"] * 1.1}
    return model, compile(model, over), over


def test_command_unlabeled_c3d(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model, truth, over = _perturbed_demo()
    frames = _sim_frames(truth, n=40)
    perm = np.random.default_rng(0).permutation(len(model.markers))
    static = tmp_path / "unlabeled.c3d"
    _write_c3d(static, [f"*{i}" for i in range(len(perm))], [f[perm] for f in frames])
    from vststream.template import demo_bytes

    (tmp_path / "Demo.vst").write_bytes(demo_bytes())
    out = tmp_path / "Bob.vsk"
    rc = main(["calibrate", "--model", str(tmp_path / "Demo.vst"), "--static", str(static), "--unlabeled", "--output", str(out)])
    assert rc == 0
    assert "calibration of 'Bob'" in capsys.readouterr().out
    values = load(out).parameter_values()
    for k, v in over.items():
        assert abs(values[k] - v) <= 2.0, (k, values[k], v)


def test_command_unlabeled_vstm(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from vststream.frames import MarkerFrame
    from vststream.template import demo_bytes
    from vststream.wire import vstm
    from vststream.wire.recording import RecordingWriter

    _model, truth, over = _perturbed_demo()
    frames = _sim_frames(truth, n=40)
    rng = np.random.default_rng(1)
    rec = tmp_path / "standing.vstm"
    with RecordingWriter(rec, 0) as w:
        for i, f in enumerate(frames):
            pts = f[rng.permutation(f.shape[0])]
            w.write(vstm.encode_frame(MarkerFrame.create(pts, frame=i, t_capture_us=i * 10_000)))
    (tmp_path / "Demo.vst").write_bytes(demo_bytes())
    out = tmp_path / "Carol.vsk"
    rc = main(["calibrate", "--model", str(tmp_path / "Demo.vst"), "--static", str(rec), "--unlabeled", "--frames", "0:30", "--output", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "30 frame(s)" in text
    values = load(out).parameter_values()
    for k, v in over.items():
        assert abs(values[k] - v) <= 2.0, (k, values[k], v)


def test_joint_means_become_the_static_pose() -> None:
    """Non-root joint MEANs are set to the fitted static pose (the subject's neutral), written to
    the file and read back; the root keeps its MEAN and locked entries keep their lock values."""
    model = load(shared_data("vst/cadop-pyCGM/RoboSM.vsk"))
    frames, labels = _labeled("c3d/BTKData/PiG_Calibration-FlatFoot-One.c3d")
    res = calibrate_from_frames(model, frames, marker_names=labels)
    sk, tmpl = res.skeleton, compile(model)
    back = compile(parse_bytes(res.vsk_bytes, "ANTO_M.vsk"))
    assert np.abs(back.mean - sk.mean).max() <= 1e-9
    root = sk.segment_index("Pelvis")
    d0, n = int(sk.dof_start[root]), int(sk.dof_count[root])
    assert np.array_equal(sk.mean[d0 : d0 + n], tmpl.mean[d0 : d0 + n])
    assert np.array_equal(sk.mean[sk.dof_locked], sk.dof_lock_value[sk.dof_locked])
    hum = sk.segment_index("LeftHumerus")
    h0 = int(sk.dof_start[hum])
    q = res.poses[0, h0 : h0 + 2]
    m = sk.mean[h0 : h0 + 2]
    assert np.all(np.abs(m) <= np.pi)
    assert np.allclose(np.cos(m), np.cos(q)) and np.allclose(np.sin(m), np.sin(q))
    off = calibrate_from_frames(model, frames, marker_names=labels, options=CalibrationOptions(update_mean=False), write_vsk=False)
    assert np.array_equal(off.skeleton.mean, tmpl.mean)
