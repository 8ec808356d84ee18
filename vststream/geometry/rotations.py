"""Rotation conversions: helical vector ⇄ matrix ⇄ quaternion (x, y, z, w).

A helical (rotation) vector ``v`` has the rotation axis as its direction and the angle in
radians as its norm (the Vicon VST convention for ORIENTATION). Every function accepts a
batch: shapes ``(..., 3)``, ``(..., 3, 3)`` and ``(..., 4)``. Conversions are stable near 0
(series expansions) and near π (matrix → quaternion by Shepperd's method, then quaternion →
helical via ``atan2``). Quaternions are returned with ``w >= 0``; helical vectors from
``matrix_to_helical`` have norm in [0, π].
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

_SMALL = 1e-6


def skew(v: npt.ArrayLike) -> FloatArray:
    """(..., 3) -> (..., 3, 3) cross-product matrices: ``skew(a) @ b == cross(a, b)``."""
    a = np.asarray(v, dtype=np.float64)
    out = np.zeros((*a.shape[:-1], 3, 3))
    out[..., 0, 1] = -a[..., 2]
    out[..., 0, 2] = a[..., 1]
    out[..., 1, 0] = a[..., 2]
    out[..., 1, 2] = -a[..., 0]
    out[..., 2, 0] = -a[..., 1]
    out[..., 2, 1] = a[..., 0]
    return out


def helical_to_matrix(v: npt.ArrayLike) -> FloatArray:
    """Rodrigues' formula. (..., 3) -> (..., 3, 3)."""
    a = np.asarray(v, dtype=np.float64)
    theta2 = np.einsum("...i,...i->...", a, a)
    theta = np.sqrt(theta2)
    small = theta < _SMALL
    safe = np.where(small, 1.0, theta)
    # sin(t)/t and (1 - cos t)/t^2, with Taylor series near 0
    s = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    c = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    k = skew(a)
    eye = np.broadcast_to(np.eye(3), k.shape)
    out: FloatArray = eye + s[..., None, None] * k + c[..., None, None] * (k @ k)
    return out


def quat_to_matrix(q: npt.ArrayLike) -> FloatArray:
    """(..., 4) (x, y, z, w) -> (..., 3, 3). The quaternion is normalised first."""
    qq = np.asarray(q, dtype=np.float64)
    qq = qq / np.linalg.norm(qq, axis=-1, keepdims=True)
    x, y, z, w = qq[..., 0], qq[..., 1], qq[..., 2], qq[..., 3]
    out = np.empty((*qq.shape[:-1], 3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - z * w)
    out[..., 0, 2] = 2 * (x * z + y * w)
    out[..., 1, 0] = 2 * (x * y + z * w)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - x * w)
    out[..., 2, 0] = 2 * (x * z - y * w)
    out[..., 2, 1] = 2 * (y * z + x * w)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def matrix_to_quat(m: npt.ArrayLike) -> FloatArray:
    """(..., 3, 3) -> (..., 4) (x, y, z, w), w >= 0. Shepperd's method (stable everywhere)."""
    r = np.asarray(m, dtype=np.float64)
    shape = r.shape[:-2]
    r = r.reshape(-1, 3, 3)
    n = r.shape[0]
    tr = r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2]
    diag = np.stack([r[:, 0, 0], r[:, 1, 1], r[:, 2, 2], tr], axis=1)
    choice = np.argmax(diag, axis=1)
    q = np.empty((n, 4))
    # case w largest
    i = choice == 3
    if i.any():
        s = np.sqrt(1.0 + tr[i]) * 2.0
        q[i, 3] = 0.25 * s
        q[i, 0] = (r[i, 2, 1] - r[i, 1, 2]) / s
        q[i, 1] = (r[i, 0, 2] - r[i, 2, 0]) / s
        q[i, 2] = (r[i, 1, 0] - r[i, 0, 1]) / s
    i = choice == 0
    if i.any():
        s = np.sqrt(1.0 + r[i, 0, 0] - r[i, 1, 1] - r[i, 2, 2]) * 2.0
        q[i, 3] = (r[i, 2, 1] - r[i, 1, 2]) / s
        q[i, 0] = 0.25 * s
        q[i, 1] = (r[i, 0, 1] + r[i, 1, 0]) / s
        q[i, 2] = (r[i, 0, 2] + r[i, 2, 0]) / s
    i = choice == 1
    if i.any():
        s = np.sqrt(1.0 + r[i, 1, 1] - r[i, 0, 0] - r[i, 2, 2]) * 2.0
        q[i, 3] = (r[i, 0, 2] - r[i, 2, 0]) / s
        q[i, 0] = (r[i, 0, 1] + r[i, 1, 0]) / s
        q[i, 1] = 0.25 * s
        q[i, 2] = (r[i, 1, 2] + r[i, 2, 1]) / s
    i = choice == 2
    if i.any():
        s = np.sqrt(1.0 + r[i, 2, 2] - r[i, 0, 0] - r[i, 1, 1]) * 2.0
        q[i, 3] = (r[i, 1, 0] - r[i, 0, 1]) / s
        q[i, 0] = (r[i, 0, 2] + r[i, 2, 0]) / s
        q[i, 1] = (r[i, 1, 2] + r[i, 2, 1]) / s
        q[i, 2] = 0.25 * s
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    out: FloatArray = q.reshape(*shape, 4)
    return out


def quat_to_helical(q: npt.ArrayLike) -> FloatArray:
    """(..., 4) (x, y, z, w) -> (..., 3) helical vector with norm in [0, π]."""
    qq = np.asarray(q, dtype=np.float64)
    qq = qq / np.linalg.norm(qq, axis=-1, keepdims=True)
    qq = np.where(qq[..., 3:4] < 0, -qq, qq)
    v = qq[..., :3]
    w = qq[..., 3]
    n = np.linalg.norm(v, axis=-1)
    small = n < _SMALL
    safe_n = np.where(small, 1.0, n)
    # angle = 2 atan2(n, w); factor = angle / n, with series 2/w (1 - n^2/(3 w^2)) near 0
    safe_w = np.where(small, w, 1.0)
    factor = np.where(
        small,
        2.0 / safe_w * (1.0 - (n * n) / (3.0 * safe_w * safe_w)),
        2.0 * np.arctan2(n, w) / safe_n,
    )
    out: FloatArray = v * factor[..., None]
    return out


def helical_to_quat(v: npt.ArrayLike) -> FloatArray:
    """(..., 3) -> (..., 4) (x, y, z, w), w >= 0 after canonicalisation."""
    a = np.asarray(v, dtype=np.float64)
    theta = np.linalg.norm(a, axis=-1)
    small = theta < _SMALL
    safe = np.where(small, 1.0, theta)
    half = 0.5 * theta
    s = np.where(small, 0.5 - theta * theta / 48.0, np.sin(half) / safe)
    q = np.concatenate([a * s[..., None], np.cos(half)[..., None]], axis=-1)
    out: FloatArray = np.where(q[..., 3:4] < 0, -q, q)
    return out


def matrix_to_helical(m: npt.ArrayLike) -> FloatArray:
    """(..., 3, 3) -> (..., 3) helical vector with norm in [0, π]."""
    return quat_to_helical(matrix_to_quat(m))


def orthonormalize(m: npt.ArrayLike) -> FloatArray:
    """Nearest rotation matrix (SVD), for matrices that drifted through composition."""
    r = np.asarray(m, dtype=np.float64)
    u, _, vt = np.linalg.svd(r)
    d = np.sign(np.linalg.det(u @ vt))
    u[..., :, -1] *= d[..., None]
    out: FloatArray = u @ vt
    return out
