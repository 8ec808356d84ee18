"""Round trips of vststream.geometry.rotations: helical ⇄ matrix ⇄ quaternion (x, y, z, w)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vststream.geometry.rotations import (
    helical_to_matrix,
    helical_to_quat,
    matrix_to_helical,
    matrix_to_quat,
    orthonormalize,
    quat_to_helical,
    quat_to_matrix,
    skew,
)

RNG = np.random.default_rng(20261215)


def _random_helical(n: int) -> np.ndarray:
    axis = RNG.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = RNG.uniform(0.0, np.pi, size=n)
    return axis * angle[:, None]


def _near_pi(n: int) -> np.ndarray:
    axis = RNG.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.pi - RNG.uniform(0.0, 1e-6, size=n)
    return axis * angle[:, None]


def _same_rotation_helical(a: np.ndarray, b: np.ndarray) -> None:
    """Helical vectors of the same rotation (at π, v and -v are the same rotation)."""
    np.testing.assert_allclose(helical_to_matrix(a), helical_to_matrix(b), atol=1e-9)


def test_helical_matrix_helical_random() -> None:
    v = _random_helical(2000)
    back = matrix_to_helical(helical_to_matrix(v))
    np.testing.assert_allclose(back, v, atol=1e-9)


def test_helical_matrix_helical_near_pi() -> None:
    v = _near_pi(500)
    back = matrix_to_helical(helical_to_matrix(v))
    # within 1e-6 of π the vector is recovered (sign ambiguity only exactly at π)
    _same_rotation_helical(back, v)
    assert np.all(np.linalg.norm(back, axis=1) <= np.pi + 1e-12)
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", back, v)), np.pi**2, rtol=1e-6)


def test_exactly_pi_and_zero() -> None:
    for axis in np.eye(3):
        v = axis * np.pi
        _same_rotation_helical(matrix_to_helical(helical_to_matrix(v)), v)
    np.testing.assert_allclose(matrix_to_helical(np.eye(3)), np.zeros(3), atol=1e-15)
    tiny = np.array([1e-9, -2e-9, 3e-10])
    np.testing.assert_allclose(matrix_to_helical(helical_to_matrix(tiny)), tiny, atol=1e-15)


def test_quaternion_paths_agree_with_matrix_paths() -> None:
    v = np.concatenate([_random_helical(1000), _near_pi(200), np.zeros((1, 3))])
    m = helical_to_matrix(v)
    q = helical_to_quat(v)
    np.testing.assert_allclose(quat_to_matrix(q), m, atol=1e-9)
    q2 = matrix_to_quat(m)
    # same rotation: q and -q; both canonicalised to w >= 0 except at w == 0
    dots = np.abs(np.einsum("ij,ij->i", q, q2))
    np.testing.assert_allclose(dots, 1.0, atol=1e-9)
    _same_rotation_helical(quat_to_helical(q2), v)
    np.testing.assert_allclose(quat_to_helical(q[:1000]), v[:1000], atol=1e-9)


def test_quaternion_order_is_xyzw_like_scipy() -> None:
    v = _random_helical(300)
    ours = helical_to_quat(v)
    ref = Rotation.from_rotvec(v).as_quat()  # scipy: (x, y, z, w)
    ref[ref[:, 3] < 0] *= -1
    np.testing.assert_allclose(ours, ref, atol=1e-12)
    np.testing.assert_allclose(helical_to_matrix(v), Rotation.from_rotvec(v).as_matrix(), atol=1e-12)


def test_matrix_to_quat_every_shepperd_branch() -> None:
    # rotations where each of w, x, y, z is the largest component
    for v in ([0.1, 0.2, 0.3], [3.0, 0.1, 0.1], [0.1, 3.0, 0.1], [0.1, 0.1, 3.0]):
        q = matrix_to_quat(helical_to_matrix(np.array(v)))
        np.testing.assert_allclose(quat_to_matrix(q), helical_to_matrix(np.array(v)), atol=1e-12)
        assert q[3] >= 0


def test_batch_shapes() -> None:
    v = _random_helical(24).reshape(2, 3, 4, 3)
    assert helical_to_matrix(v).shape == (2, 3, 4, 3, 3)
    assert matrix_to_quat(helical_to_matrix(v)).shape == (2, 3, 4, 4)
    assert matrix_to_helical(helical_to_matrix(v)).shape == (2, 3, 4, 3)
    np.testing.assert_allclose(matrix_to_helical(helical_to_matrix(v)), v, atol=1e-9)


def test_one_vector_gives_the_batch_result() -> None:
    rng = np.random.default_rng(4)
    vs = np.concatenate([rng.normal(0, 2, (300, 3)), rng.normal(0, 1e-7, (30, 3)), rng.normal(0, 1e-5, (30, 3)),
                         np.zeros((1, 3)), [[np.pi, 0, 0], [0, 0, -np.pi]]])
    batch = helical_to_matrix(vs)
    for v, r in zip(vs, batch, strict=True):
        one = helical_to_matrix(v)
        assert one.shape == (3, 3)
        np.testing.assert_allclose(one, r, rtol=0, atol=1e-14)


def test_skew_is_cross_product() -> None:
    a, b = RNG.normal(size=(2, 10, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", skew(a), b), np.cross(a, b), atol=1e-12)


@pytest.mark.parametrize("noise", [1e-6, 1e-3])
def test_orthonormalize_returns_nearest_rotation(noise: float) -> None:
    m = helical_to_matrix(_random_helical(50))
    drift = m + RNG.normal(scale=noise, size=m.shape)
    r = orthonormalize(drift)
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    assert np.max(np.abs(r - m)) < 10 * noise


def test_compiled_matrix_to_quat_matches_the_numpy_reference_on_every_branch() -> None:
    """The compiled Shepperd kernel (what every pose encoder calls) gives the numpy reference's
    quaternions bit for bit: random turns, the identity, turns within 1e-9 of π about each axis
    (each of the four branches), batches of any shape; non-finite input falls back to numpy."""
    from vststream.geometry.rotations import matrix_to_quat_numpy

    rng = np.random.default_rng(7)
    v = rng.normal(size=(5000, 3))
    v = v / np.linalg.norm(v, axis=1, keepdims=True) * rng.uniform(0.0, np.pi, (5000, 1))
    near_pi = np.eye(3) * (np.pi - 1e-9)
    v = np.vstack([v, np.zeros((1, 3)), near_pi, -near_pi])
    r = helical_to_matrix(v)
    np.testing.assert_array_equal(matrix_to_quat(r), matrix_to_quat_numpy(r))
    assert matrix_to_quat(r[0]).shape == (4,)
    assert matrix_to_quat(r[:12].reshape(3, 4, 3, 3)).shape == (3, 4, 4)
    bad = r[:3].copy()
    bad[1, 0, 0] = np.nan
    np.testing.assert_array_equal(matrix_to_quat(bad), matrix_to_quat_numpy(bad))
