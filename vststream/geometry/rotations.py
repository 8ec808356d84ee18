"""Rotation conversions: helical vector ⇄ matrix ⇄ quaternion (x, y, z, w).

A helical (rotation) vector ``v`` has the rotation axis as its direction and the angle in
radians as its norm (the Vicon VST convention for ORIENTATION). Every function accepts a
batch: shapes ``(..., 3)``, ``(..., 3, 3)`` and ``(..., 4)``. Conversions are stable near 0
(series expansions) and near π (matrix → quaternion by Shepperd's method, then quaternion →
helical via ``atan2``). Quaternions are returned with ``w >= 0``; helical vectors from
``matrix_to_helical`` have norm in [0, π].
"""

from __future__ import annotations

import numba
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
    if a.shape == (3,) and not a.any():
        # the zero rotation, exactly what the formula gives: skeleton compilation asks for ~40 a
        # compile (the files' zero PRE-/POST-ORIENTATIONs), where numpy's per-call cost dominated
        return np.eye(3)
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


@numba.njit(cache=True, nogil=True)
def _nb_matrix_to_quat(r: FloatArray) -> FloatArray:  # pragma: no cover - compiled
    """``matrix_to_quat`` of (N, 3, 3), compiled: the same Shepperd branches, row by row."""
    n = r.shape[0]
    q = np.empty((n, 4))
    for k in range(n):
        m00 = r[k, 0, 0]
        m11 = r[k, 1, 1]
        m22 = r[k, 2, 2]
        tr = m00 + m11 + m22
        # the same choice as the numpy path: argmax of (m00, m11, m22, tr), first on ties
        c = 0
        best = m00
        if m11 > best:
            c = 1
            best = m11
        if m22 > best:
            c = 2
            best = m22
        if tr > best:
            c = 3
        if c == 3:
            s = np.sqrt(1.0 + tr) * 2.0
            x, y, z, w = (r[k, 2, 1] - r[k, 1, 2]) / s, (r[k, 0, 2] - r[k, 2, 0]) / s, (r[k, 1, 0] - r[k, 0, 1]) / s, 0.25 * s
        elif c == 0:
            s = np.sqrt(1.0 + m00 - m11 - m22) * 2.0
            x, y, z, w = 0.25 * s, (r[k, 0, 1] + r[k, 1, 0]) / s, (r[k, 0, 2] + r[k, 2, 0]) / s, (r[k, 2, 1] - r[k, 1, 2]) / s
        elif c == 1:
            s = np.sqrt(1.0 + m11 - m00 - m22) * 2.0
            x, y, z, w = (r[k, 0, 1] + r[k, 1, 0]) / s, 0.25 * s, (r[k, 1, 2] + r[k, 2, 1]) / s, (r[k, 0, 2] - r[k, 2, 0]) / s
        else:
            s = np.sqrt(1.0 + m22 - m00 - m11) * 2.0
            x, y, z, w = (r[k, 0, 2] + r[k, 2, 0]) / s, (r[k, 1, 2] + r[k, 2, 1]) / s, 0.25 * s, (r[k, 1, 0] - r[k, 0, 1]) / s
        nrm = np.sqrt(x * x + y * y + z * z + w * w)
        if w < 0.0:
            nrm = -nrm
        q[k, 0] = x / nrm
        q[k, 1] = y / nrm
        q[k, 2] = z / nrm
        q[k, 3] = w / nrm
    return q


def matrix_to_quat(m: npt.ArrayLike) -> FloatArray:
    """(..., 3, 3) -> (..., 4) (x, y, z, w), w >= 0. Shepperd's method (stable everywhere).

    Finite input runs the compiled kernel (≈ 1 µs for 17 matrices, against ≈ 60 µs for the numpy
    reference ``matrix_to_quat_numpy``, which the tests compare it with); it is what every pose
    encoder calls twice per subject and frame."""
    r = np.asarray(m, dtype=np.float64)
    shape = r.shape[:-2]
    flat = np.ascontiguousarray(r.reshape(-1, 3, 3))
    if flat.shape[0] and bool(np.isfinite(flat).all()):
        out: FloatArray = _nb_matrix_to_quat(flat).reshape(*shape, 4)
        return out
    return matrix_to_quat_numpy(r)


def matrix_to_quat_numpy(m: npt.ArrayLike) -> FloatArray:
    """The numpy reference of ``matrix_to_quat`` (also the path for non-finite input)."""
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
