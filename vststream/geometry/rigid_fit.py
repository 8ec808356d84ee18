"""Weighted rigid fit of point sets (Kabsch / Horn): the rotation and translation that best map
``local`` points onto ``world`` points.

``rigid_fit(local, world, weights)`` minimises ``Σ w_i ‖R·local_i + t − world_i‖²`` over proper
rotations R (det +1) via the SVD of the weighted cross-covariance, with the reflection fix.
Rows whose world point holds a NaN are ignored. At least three non-collinear points with positive
weight are needed; fewer gives ``ok=False`` and the identity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

#: Relative size of the second singular value below which the points count as collinear.
COLLINEAR_RTOL = 1e-9


@dataclass(frozen=True, slots=True, kw_only=True)
class RigidFit:
    """local2world_R (3, 3), local2world_t (3,) mm; residuals (N,) mm (NaN where unused);
    rms_mm over the points used; n_used; ok False when the fit is underdetermined."""

    local2world_R: FloatArray
    local2world_t: FloatArray
    residuals: FloatArray
    rms_mm: float
    n_used: int
    ok: bool


def rigid_fit(local: npt.ArrayLike, world: npt.ArrayLike, weights: npt.ArrayLike | None = None) -> RigidFit:
    """Fit ``world ≈ R · local + t``. local, world: (N, 3); weights: (N,) ≥ 0 or None (all 1)."""
    p = np.asarray(local, dtype=np.float64).reshape(-1, 3)
    x = np.asarray(world, dtype=np.float64).reshape(-1, 3)
    if p.shape != x.shape:
        raise ValueError(f"local {p.shape} and world {x.shape} differ in shape")
    n = p.shape[0]
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64).reshape(n)
    use = np.isfinite(x).all(axis=1) & np.isfinite(p).all(axis=1) & (w > 0)
    residuals = np.full(n, np.nan)
    k = int(use.sum())
    if k < 3:
        return RigidFit(local2world_R=np.eye(3), local2world_t=np.zeros(3), residuals=residuals, rms_mm=float("nan"),
                        n_used=k, ok=False)
    pw, xw, ww = p[use], x[use], w[use]
    wsum = ww.sum()
    pc = (ww[:, None] * pw).sum(axis=0) / wsum
    xc = (ww[:, None] * xw).sum(axis=0) / wsum
    a = pw - pc
    b = xw - xc
    h = (ww[:, None] * a).T @ b  # 3x3 cross-covariance
    u, s, vt = np.linalg.svd(h)
    scale = max(float(s[0]), 1e-300)
    sv_p = np.linalg.svd(a * np.sqrt(ww)[:, None], compute_uv=False)
    if sv_p[1] <= COLLINEAR_RTOL * max(float(sv_p[0]), 1e-300) or scale <= 1e-300:
        return RigidFit(local2world_R=np.eye(3), local2world_t=xc - pc, residuals=residuals, rms_mm=float("nan"),
                        n_used=k, ok=False)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    if d == 0:
        d = 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    t = xc - r @ pc
    res = np.linalg.norm((p[use] @ r.T + t) - x[use], axis=1)
    residuals[use] = res
    return RigidFit(local2world_R=r, local2world_t=t, residuals=residuals, rms_mm=float(np.sqrt(np.mean(res**2))),
                    n_used=k, ok=True)
