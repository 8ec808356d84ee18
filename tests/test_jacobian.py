"""Analytic marker Jacobians against central finite differences of the forward kinematics."""

from __future__ import annotations

import numpy as np
import pytest

from tests.skeletons import chain, full_body
from vststream.geometry.rotations import helical_to_matrix
from vststream.kinematics import JointType, Skeleton, SkeletonBuilder, forward
from vststream.kinematics.jacobian import (
    ROT_ADD,
    ROT_EXP,
    canonical_state,
    left_jacobian,
    left_jacobian_inv,
    marker_jacobian,
    marker_jacobian_numba,
    retract,
    state_jacobian,
    tangent_layout,
)


def _fd_jacobian(skel: Skeleton, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    lay = tangent_layout(skel)
    out = np.zeros((skel.n_markers, 3, skel.n_dof))
    for i in range(skel.n_dof):
        e = np.zeros(skel.n_dof)
        e[i] = h
        xp = forward(skel, retract(skel, q, e, lay)).markers[0]
        xm = forward(skel, retract(skel, q, -e, lay)).markers[0]
        out[:, :, i] = (xp - xm) / (2 * h)
    return out


def _partly_locked() -> Skeleton:
    """Free root with a locked height, Ball with one locked entry, HardySpicer with a post offset."""
    b = SkeletonBuilder("Locked")
    b.add_segment("Root", None, JointType.FREE, t=[None, None, None, None, None, 900.0])
    b.add_segment("A", "Root", JointType.BALL, pre_position=[100, 0, 0], pre_orientation=[0.1, 0.2, 0.3],
                  t=[0.2, None, None])
    b.add_segment("B", "A", JointType.HARDYSPICER, pre_position=[120, 10, 0], axis_pair=[0, 0, 1, 0, 1, 0],
                  post_position=[5, 5, 5], post_orientation=[0.0, 0.3, 0.0])
    b.add_segment("C", "B", JointType.DUMMY, pre_position=[50, 0, 0])
    for name, seg, p in (("R1", "Root", (0, 10, 0)), ("R2", "Root", (10, 0, 5)), ("R3", "Root", (0, 0, 30)),
                         ("A1", "A", (50, 20, 0)), ("A2", "A", (60, 0, 15)), ("B1", "B", (40, 0, 10)),
                         ("C1", "C", (20, 5, 0))):
        b.add_marker(name, seg, p)
    return b.build()


SKELETONS = {
    "hinge": lambda: chain(JointType.HINGE),
    "hardyspicer": lambda: chain(JointType.HARDYSPICER),
    "ball": lambda: chain(JointType.BALL),
    "free": lambda: chain(JointType.FREE),
    "dummy": lambda: chain(JointType.DUMMY),
    "partly_locked": _partly_locked,
    "full_body": full_body,
}


@pytest.mark.parametrize("name", sorted(SKELETONS))
def test_jacobian_matches_finite_differences(name: str) -> None:
    skel = SKELETONS[name]()
    rng = np.random.default_rng(7)
    for _ in range(3):
        q = skel.zero_state() + rng.normal(0.0, 0.6, skel.n_dof)
        jac = marker_jacobian(skel, q)
        fd = _fd_jacobian(skel, q)
        scale = max(1.0, float(np.abs(jac).max()))
        assert np.abs(jac - fd).max() < 1e-6 * scale
        # DOFs that do not move a marker give exact zeros
        lay = tangent_layout(skel)
        for i in range(skel.n_dof):
            outside = ~lay.marker_in_subtree[lay.dof_segment[i]]
            assert np.all(jac[outside, :, i] == 0.0)


@pytest.mark.parametrize("name", sorted(SKELETONS))
def test_numba_jacobian_equals_numpy(name: str) -> None:
    skel = SKELETONS[name]()
    rng = np.random.default_rng(3)
    q = skel.zero_state() + rng.normal(0.0, 0.8, skel.n_dof)
    np.testing.assert_allclose(marker_jacobian_numba(skel, q), marker_jacobian(skel, q), rtol=0, atol=1e-10)


def test_jacobian_near_identity_and_near_pi() -> None:
    skel = chain(JointType.BALL)
    for q_rot in ([0.0, 0.0, 0.0], [1e-9, -2e-9, 0.0], [0.0, 0.0, np.pi - 1e-4], [2.0, -1.5, 1.0]):
        q = skel.zero_state()
        q[6:9] = q_rot
        q[9:12] = q_rot
        jac = marker_jacobian(skel, q)
        fd = _fd_jacobian(skel, q, h=1e-7)
        assert np.abs(jac - fd).max() < 1e-5 * np.abs(jac).max()


def test_layout_modes() -> None:
    lay = tangent_layout(_partly_locked())
    assert list(lay.rot_mode) == [ROT_EXP, ROT_ADD, 0, 0]
    full = tangent_layout(full_body())
    assert full.chain_len[full_body().segment_index("LHand")] == 6 + 3 + 3 + 1 + 2


def _two_roots() -> Skeleton:
    """Two trees in one skeleton, the second root listed between the first tree's segments."""
    b = SkeletonBuilder("TwoRoots")
    b.add_segment("R", None, JointType.FREE)
    b.add_segment("S", None, JointType.FREE)
    b.add_segment("A", "R", JointType.BALL, pre_position=[100, 0, 0])
    b.add_segment("B", "S", JointType.HINGE, pre_position=[0, 100, 0])
    b.add_segment("C", "A", JointType.HARDYSPICER, pre_position=[100, 0, 0])
    b.add_segment("D", "R", JointType.HINGE, pre_position=[0, 0, 100])
    for seg in ("R", "S", "A", "B", "C", "D"):
        b.add_marker(seg + "1", seg, (10, 0, 0))
    return b.build()


@pytest.mark.parametrize("make", [full_body, _partly_locked, _two_roots, lambda: chain(JointType.BALL)])
def test_elim_order_puts_every_subtree_before_its_segment(make: object) -> None:
    """elim_order is a permutation of the DOFs, each segment's after all of its descendants', and
    every subtree's DOFs contiguous: the solver's Cholesky then keeps the normal equations' zeros."""
    skel = make()  # type: ignore[operator]
    lay = tangent_layout(skel)
    order = [int(i) for i in lay.elim_order]
    assert sorted(order) == list(range(skel.n_dof))
    pos = {dof: k for k, dof in enumerate(order)}
    sub = skel.subtree_mask()
    for s in range(skel.n_segments):
        own = [pos[i] for i in range(int(skel.dof_start[s]), int(skel.dof_start[s] + skel.dof_count[s]))]
        below = [pos[i] for t in np.flatnonzero(sub[s]) if t != s
                 for i in range(int(skel.dof_start[t]), int(skel.dof_start[t] + skel.dof_count[t]))]
        if own and below:
            assert max(below) < min(own)
        span = sorted(below + own)
        if span:
            assert span == list(range(span[0], span[0] + len(span)))


def test_elim_order_keeps_the_normal_equations_sparse() -> None:
    """In elim_order the envelope of a tree's coupling pattern (DOFs couple when one's segment is
    an ancestor of the other's) is much smaller than root first: less Cholesky work per step."""
    skel = full_body()
    lay = tangent_layout(skel)
    sub = skel.subtree_mask()
    seg = lay.dof_segment
    coupled = sub[seg][:, seg] | sub[seg][:, seg].T

    def envelope(order: np.ndarray) -> int:
        c = coupled[np.ix_(order, order)]
        return sum(i - int(np.argmax(c[i, : i + 1])) for i in range(len(order)))

    natural = envelope(np.arange(skel.n_dof))
    post = envelope(lay.elim_order)
    assert natural == skel.n_dof * (skel.n_dof - 1) // 2  # the root couples with everything
    assert post < 0.6 * natural


def test_retract_composes_rotations_on_the_left() -> None:
    skel = chain(JointType.BALL)
    rng = np.random.default_rng(5)
    for _ in range(20):
        q = rng.normal(0.0, 1.0, skel.n_dof)
        delta = rng.normal(0.0, 0.5, skel.n_dof)
        qn = retract(skel, q, delta)
        for d0 in (0, 6, 9):  # Free rotation, Ball A, Ball B
            expect = helical_to_matrix(delta[d0 : d0 + 3]) @ helical_to_matrix(q[d0 : d0 + 3])
            np.testing.assert_allclose(helical_to_matrix(qn[d0 : d0 + 3]), expect, atol=1e-12)
            # of the vectors of that rotation (v + 2πk v/|v|), the one nearest to q
            v = qn[d0 : d0 + 3]
            th = np.linalg.norm(v)
            for k in (-1.0, 1.0):
                assert np.linalg.norm(v - q[d0 : d0 + 3]) <= np.linalg.norm(v * (1 + 2 * np.pi * k / th) - q[d0 : d0 + 3])
        np.testing.assert_allclose(qn[3:6], q[3:6] + delta[3:6])


def test_retract_is_continuous_across_half_a_turn() -> None:
    """A small step across |q_rot| = π is a small change of q, not a jump of almost 2π: the
    solver's hold towards the warm start is measured in q, and a subject facing backwards
    (heading near π) was otherwise held as if it had turned round (fits stalled for frames)."""
    skel = chain(JointType.BALL)
    q = np.zeros(skel.n_dof)
    q[0:3] = [0.0, 0.0, np.pi - 0.02]
    delta = np.zeros(skel.n_dof)
    delta[0:3] = [0.0, 0.0, 0.05]
    qn = retract(skel, q, delta)
    np.testing.assert_allclose(qn[0:3], [0.0, 0.0, np.pi + 0.03], atol=1e-12)
    canon = canonical_state(skel, qn)
    np.testing.assert_allclose(canon[0:3], [0.0, 0.0, -(np.pi - 0.03)], atol=1e-12)
    np.testing.assert_allclose(helical_to_matrix(canon[0:3]), helical_to_matrix(qn[0:3]), atol=1e-12)
    np.testing.assert_array_equal(canonical_state(skel, q), q)  # norms <= π: unchanged, bit for bit


def test_state_jacobian_matches_finite_differences() -> None:
    skel = full_body()
    rng = np.random.default_rng(11)
    q = skel.zero_state() + rng.normal(0.0, 0.7, skel.n_dof)
    p = state_jacobian(skel, q)
    h = 1e-6
    fd = np.zeros_like(p)
    for i in range(skel.n_dof):
        e = np.zeros(skel.n_dof)
        e[i] = h
        fd[:, i] = (retract(skel, q, e) - retract(skel, q, -e)) / (2 * h)
    np.testing.assert_allclose(p, fd, atol=1e-7)


def test_left_jacobian_inverse() -> None:
    rng = np.random.default_rng(2)
    for v in [np.zeros(3), np.array([1e-8, 0, 0]), *rng.normal(0, 1.2, (10, 3))]:
        np.testing.assert_allclose(left_jacobian(v) @ left_jacobian_inv(v), np.eye(3), atol=1e-10)
