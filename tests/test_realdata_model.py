"""Proof of the joint composition on real data (docs/conventions.md).

For each calibrated subject file ``vst/cadop-pyCGM/*.vsk`` and the first frame of its static trial
in ``c3d/cadop-pyCGM``: (1) a rigid fit of the root (Pelvis) markers alone, (2) a full pose fit of
every free joint state with ``scipy.optimize.least_squares`` on our forward kinematics (a model
check, not the product solver), and (3) the same full fit with plausible *wrong* compositions,
which must fit clearly worse. ``python -m tests.test_realdata_model`` prints the figures.

The irreducible floor: the Thorax markers of these files are not rigidly consistent with their
own static trials (Sample_SM: model C7–CLAV 174.4 mm, trial 158.9 mm), so a rigid fit of the
Thorax alone leaves 10–30 mm on CLAV/STRN whatever the composition; the figures say so.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
from scipy.optimize import least_squares

from tests.conftest import SHARED_DATA, shared_data
from vststream.geometry.rigid_fit import rigid_fit
from vststream.geometry.rotations import helical_to_matrix, matrix_to_helical
from vststream.kinematics import JointType, Skeleton, compile, forward
from vststream.template import load

FloatArray = npt.NDArray[np.float64]
PAIRS = [("RoboSM", "RoboStatic"), ("Sample_SM", "Sample_Static"), ("59993_Frame_SM", "59993_Frame_Static")]

Fk = Callable[[Skeleton, FloatArray], FloatArray]  # (B, D) -> markers (B, M, 3)


def _motion(skel: Skeleton, s: int, qs: FloatArray, hs_reversed: bool) -> tuple[FloatArray, FloatArray]:
    jt = int(skel.joint_type[s])
    b = qs.shape[0]
    t = np.zeros((b, 3))
    if jt == JointType.HARDYSPICER and hs_reversed:
        r = helical_to_matrix(skel.axes[s, 1][None, :] * qs[:, 1:2]) @ helical_to_matrix(skel.axes[s, 0][None, :] * qs[:, 0:1])
        return r, t
    if jt == JointType.DUMMY:
        return np.broadcast_to(np.eye(3), (b, 3, 3)).copy(), t
    if jt == JointType.HINGE:
        return helical_to_matrix(skel.axes[s, 0][None, :] * qs[:, 0:1]), t
    if jt == JointType.HARDYSPICER:
        return helical_to_matrix(skel.axes[s, 0][None, :] * qs[:, 0:1]) @ helical_to_matrix(skel.axes[s, 1][None, :] * qs[:, 1:2]), t
    if jt == JointType.BALL:
        return helical_to_matrix(qs[:, 0:3]), t
    return helical_to_matrix(qs[:, 0:3]), qs[:, 3:6].copy()


def variant_fk(*, motion_about_parent_origin: bool = False, hs_reversed: bool = False) -> Fk:
    """Forward kinematics with one composition choice changed (for the 'wrong ones fit worse' test)."""

    def fk(skel: Skeleton, q: FloatArray) -> FloatArray:
        b, n = q.shape[0], skel.n_segments
        r_w = np.empty((b, n, 3, 3))
        t_w = np.empty((b, n, 3))
        for s in range(n):
            p = int(skel.parent[s])
            pr = np.broadcast_to(np.eye(3), (b, 3, 3)) if p < 0 else r_w[:, p]
            pt = np.zeros((b, 3)) if p < 0 else t_w[:, p]
            d0 = int(skel.dof_start[s])
            mr, mt = _motion(skel, s, q[:, d0 : d0 + int(skel.dof_count[s])], hs_reversed)
            if motion_about_parent_origin:  # seg = parent · J · Pre (wrong: turns about the parent origin)
                r1 = pr @ mr
                t1 = pt + np.einsum("bij,bj->bi", pr, mt)
                r_w[:, s] = r1 @ skel.pre_R[s]
                t_w[:, s] = t1 + np.einsum("bij,j->bi", r1, skel.pre_t[s])
            else:  # seg = parent · Pre · J · Post (ours)
                jr = pr @ skel.pre_R[s]
                jt = pt + np.einsum("bij,j->bi", pr, skel.pre_t[s])
                r1 = jr @ mr
                t1 = jt + np.einsum("bij,bj->bi", jr, mt)
                r_w[:, s] = r1 @ skel.post_R[s]
                t_w[:, s] = t1 + np.einsum("bij,j->bi", r1, skel.post_t[s])
        ms = skel.marker_segment
        out: FloatArray = t_w[:, ms] + np.einsum("bmij,mj->bmi", r_w[:, ms], skel.marker_local)
        return out

    return fk


def product_fk(skel: Skeleton, q: FloatArray) -> FloatArray:
    return forward(skel, q).markers


@dataclass(frozen=True, slots=True)
class Figures:
    root_median_mm: float
    root_max_mm: float
    median_mm: float
    p80_mm: float
    max_mm: float
    worst: tuple[str, ...]


def first_frame(path: Path) -> dict[str, FloatArray]:
    ezc3d = pytest.importorskip("ezc3d")
    c = ezc3d.c3d(str(path))
    labels = [str(lb).split(":")[-1] for lb in c["parameters"]["POINT"]["LABELS"]["value"]]
    pts = np.asarray(c["data"]["points"][:3, :, 0], dtype=np.float64).T
    return {lb: pts[i] for i, lb in enumerate(labels)}


def fit_pair(vsk: Path, c3d: Path, fk: Fk = product_fk, *, unlock: bool = False, starts: int = 3) -> Figures:
    skel = compile(load(vsk))
    if unlock:
        skel = dataclasses.replace(skel, dof_locked=np.zeros_like(skel.dof_locked))
    frame = first_frame(c3d)
    world = np.array([frame.get(n, np.full(3, np.nan)) for n in skel.marker_names])
    ok = np.isfinite(world).all(axis=1) & ~np.all(world == 0.0, axis=1)
    root = (skel.marker_segment == 0) & ok
    rf = rigid_fit(skel.marker_local[root], world[root])
    assert rf.ok
    q0 = skel.zero_state()
    q0[0:3] = matrix_to_helical(rf.local2world_R)
    q0[3:6] = rf.local2world_t
    free = np.flatnonzero(~skel.dof_locked)
    target = world[ok].ravel()

    def resid(x: FloatArray) -> FloatArray:
        q = q0.copy()
        q[free] = x
        out: FloatArray = fk(skel, q[None])[0][ok].ravel() - target
        return out

    def jac(x: FloatArray) -> FloatArray:
        h = 1e-6
        q = np.tile(q0, (len(free) + 1, 1))
        q[:, free] = x
        q[np.arange(1, len(free) + 1), free] += h
        m = fk(skel, q)[:, ok].reshape(len(free) + 1, -1)
        out: FloatArray = ((m[1:] - m[0]) / h).T
        return out

    rng = np.random.default_rng(1)
    best = None
    for k in range(starts):
        x0 = q0[free].copy()
        if k:
            x0[6:] += rng.normal(0.0, 0.4, x0.shape[0] - 6)
        sol = least_squares(resid, x0, jac=jac, max_nfev=200, x_scale="jac")
        if best is None or sol.cost < best.cost:
            best = sol
    assert best is not None
    r = np.linalg.norm(best.fun.reshape(-1, 3), axis=1)
    names = np.array(skel.marker_names)[ok]
    return Figures(
        root_median_mm=float(np.nanmedian(rf.residuals)),
        root_max_mm=float(np.nanmax(rf.residuals)),
        median_mm=float(np.median(r)),
        p80_mm=float(np.percentile(r, 80)),
        max_mm=float(np.max(r)),
        worst=tuple(str(n) for n in names[np.argsort(-r)[:3]]),
    )


def _paths(vsk: str, trial: str) -> tuple[Path, Path]:
    return shared_data(f"vst/cadop-pyCGM/{vsk}.vsk"), shared_data(f"c3d/cadop-pyCGM/{trial}.c3d")


@pytest.mark.parametrize(("vsk", "trial"), PAIRS, ids=[p[0] for p in PAIRS])
def test_composition_fits_real_static_trial(vsk: str, trial: str) -> None:
    f = fit_pair(*_paths(vsk, trial))
    assert f.root_median_mm < 6.0 and f.root_max_mm < 8.0, f
    assert f.median_mm < 6.0, f
    assert f.p80_mm < 15.0, f


@pytest.mark.parametrize(("vsk", "trial"), PAIRS, ids=[p[0] for p in PAIRS])
def test_wrong_compositions_fit_worse(vsk: str, trial: str) -> None:
    ours = fit_pair(*_paths(vsk, trial), variant_fk())
    about_parent = fit_pair(*_paths(vsk, trial), variant_fk(motion_about_parent_origin=True))
    assert about_parent.max_mm > ours.max_mm + 20.0, (ours, about_parent)
    assert about_parent.p80_mm > ours.p80_mm, (ours, about_parent)


def test_our_variant_fk_matches_the_product_forward() -> None:
    vsk, _ = _paths(*PAIRS[1])
    skel = compile(load(vsk))
    q = np.random.default_rng(3).normal(0.0, 0.3, (4, skel.n_dof))
    np.testing.assert_allclose(variant_fk()(skel, q), forward(skel, q).markers, atol=1e-9)


def main() -> None:  # pragma: no cover - prints the figures for docs/conventions.md
    if not SHARED_DATA.exists():
        raise SystemExit(f"no real data at {SHARED_DATA}")
    variants: list[tuple[str, Fk, bool]] = [
        ("ours: parent·Pre·J·Post, HardySpicer exp(a0 q0)·exp(a1 q1), T numbers lock", product_fk, False),
        ("T numbers not locked", product_fk, True),
        ("HardySpicer reversed exp(a1 q1)·exp(a0 q0)", variant_fk(hs_reversed=True), False),
        ("joint motion about the parent origin (parent·J·Pre)", variant_fk(motion_about_parent_origin=True), False),
    ]
    for vsk, trial in PAIRS:
        v = SHARED_DATA / f"vst/cadop-pyCGM/{vsk}.vsk"
        c = SHARED_DATA / f"c3d/cadop-pyCGM/{trial}.c3d"
        for label, fk, unlock in variants:
            f = fit_pair(v, c, fk, unlock=unlock, starts=4)
            print(f"{vsk:16s} root rigid fit median {f.root_median_mm:5.2f} max {f.root_max_mm:5.2f} mm | full fit "
                  f"median {f.median_mm:5.2f} p80 {f.p80_mm:6.2f} max {f.max_mm:6.2f} mm  worst {','.join(f.worst)} | {label}",
                  flush=True)


if __name__ == "__main__":  # pragma: no cover
    main()


NEXUS2 = sorted(p.name for p in (SHARED_DATA / "vst" / "pyCGM2").glob("*.vst")) if SHARED_DATA.exists() else []


@pytest.mark.parametrize("rel", [*(f"pyCGM2/{n}" for n in NEXUS2), "pyCGM2-official/PlugInGait_LowerBody_Ai.vst"])
def test_nexus2_templates_stand_upright_at_zero_state(rel: str) -> None:
    """No calibrated trial matches these templates: check plausibility. The root PRE-ORIENTATION
    (-0, 2.221441, 2.221441) read as a helical vector turns the segments' Y-up frames to world Z up
    (read as Euler XYZ angles it would tilt the subject by ~50°)."""
    skel = compile(load(shared_data(f"vst/{rel}")))
    q = np.zeros(skel.n_dof)
    poses = forward(skel, q)
    up = poses.seg2world_R[0, 0] @ np.array([0.0, 1.0, 0.0])
    np.testing.assert_allclose(up, [0.0, 0.0, 1.0], atol=1e-5)
    z = {n: poses.markers[0, i, 2] for i, n in enumerate(skel.marker_names)}
    for side in "LR":
        assert z[f"{side}ASI"] > z[f"{side}KNE"] > z[f"{side}ANK"] > min(z[f"{side}HEE"], z[f"{side}TOE"]), z
    floor = min(z.values())
    assert 700.0 < z["LASI"] - floor < 1200.0
    if "LFHD" in z:
        assert 1400.0 < z["LFHD"] - floor < 2000.0
        assert max(z, key=lambda n: z[n]) in {"LFHD", "RFHD", "LBHD", "RBHD"}
    lr = poses.markers[0, skel.marker_index("LASI")] - poses.markers[0, skel.marker_index("RASI")]
    assert abs(lr[2]) < 30.0 and np.hypot(lr[0], lr[1]) > 150.0  # ASIS side by side, level
    # every marker sits near its segment (within 0.6 m of the segment origin)
    seg_origin = poses.seg2world_t[0, skel.marker_segment]
    assert np.all(np.linalg.norm(poses.markers[0] - seg_origin, axis=1) < 600.0)
