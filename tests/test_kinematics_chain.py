"""Forward kinematics of a three-segment chain per joint type, against poses computed by hand.

Chain: Root (Free, q = rotation (0, 0, π/2), translation (100, 200, 300)) -> A (the joint under
test, PRE-POSITION (10, 0, 0)) -> B (Dummy, PRE-POSITION (0, 20, 0)) with one marker at (0, 0, 5)
on B. Rz90 maps x->y, y->-x; Rx90 maps y->z, z->-y; Ry90 maps z->x, x->-z.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vststream.kinematics import JointType, SkeletonBuilder, compile, forward
from vststream.template import parse_bytes

H = math.pi / 2
ROOT_Q = [0.0, 0.0, H, 100.0, 200.0, 300.0]


def _chain(joint: JointType, **kw: object) -> SkeletonBuilder:
    b = SkeletonBuilder("Chain")
    b.add_segment("Root", None, JointType.FREE)
    b.add_segment("A", "Root", joint, pre_position=[10, 0, 0], **kw)  # type: ignore[arg-type]
    b.add_segment("B", "A", JointType.DUMMY, pre_position=[0, 20, 0])
    b.add_marker("M", "B", [0, 0, 5])
    return b


# joint, extra builder args, joint state of A, expected B origin, expected marker (all by hand)
CASES = [
    (JointType.DUMMY, {}, [], (80, 210, 300), (80, 210, 305)),
    (JointType.HINGE, {"axis": [1, 0, 0]}, [H], (100, 210, 320), (105, 210, 320)),
    (JointType.HARDYSPICER, {"axis_pair": [1, 0, 0, 0, 1, 0]}, [H, H], (100, 210, 320), (100, 215, 320)),
    (JointType.BALL, {}, [0, H, 0], (80, 210, 300), (80, 215, 300)),
    (JointType.FREE, {}, [0, 0, H, 1, 2, 3], (98, 191, 303), (98, 191, 308)),
]


@pytest.mark.parametrize(("joint", "kw", "qa", "b_origin", "marker"), CASES, ids=[c[0].name for c in CASES])
def test_three_segment_chain(joint: JointType, kw: dict[str, object], qa: list[float],
                             b_origin: tuple[float, ...], marker: tuple[float, ...]) -> None:
    skel = _chain(joint, **kw).build()
    assert skel.n_dof == 6 + joint.dof
    poses = forward(skel, np.array(ROOT_Q + qa))
    np.testing.assert_allclose(poses.joint2world_t[0, 1], [100, 210, 300], atol=1e-9)  # joint A centre
    if joint != JointType.FREE:  # only a Free joint moves the segment origin off the joint centre
        np.testing.assert_allclose(poses.seg2world_t[0, 1], [100, 210, 300], atol=1e-9)
    np.testing.assert_allclose(poses.seg2world_t[0, 2], b_origin, atol=1e-9)
    np.testing.assert_allclose(poses.markers[0, 0], marker, atol=1e-9)


def test_batch_matches_single_states() -> None:
    skel = _chain(JointType.HARDYSPICER, axis_pair=[1, 0, 0, 0, 1, 0]).build()
    qs = np.random.default_rng(2).normal(0, 1, (5, skel.n_dof))
    batch = forward(skel, qs).markers
    for i in range(5):
        np.testing.assert_allclose(forward(skel, qs[i]).markers[0], batch[i], atol=1e-12)


@pytest.mark.parametrize("model", ["demo", "vst/cadop-pyCGM/RoboSM.vsk"])
def test_compiled_batch_markers_equal_forward(model: str) -> None:
    """``forward_markers`` (calibration's residuals) is ``forward(...).markers``, compiled."""
    from vststream.kinematics.jacobian import forward_markers
    from vststream.template import load, load_demo

    if model == "demo":
        skel = compile(load_demo())
    else:
        from tests.conftest import shared_data

        skel = compile(load(shared_data(model)))
    qs = skel.zero_state()[None, :] + np.random.default_rng(3).normal(0, 0.6, (7, skel.n_dof))
    np.testing.assert_allclose(forward_markers(skel, qs), forward(skel, qs).markers, rtol=0, atol=1e-9)
    np.testing.assert_allclose(forward_markers(skel, qs[2]), forward(skel, qs[2]).markers, rtol=0, atol=1e-9)


def _file(post: str, pre_o: str = "0 0 0") -> bytes:
    return f"""<?xml version="1.0"?>
<KinematicModel VERSION="{'3.2' if 'INVERSE' in post else '2.5'}">
  <Skeleton>
    <Segment NAME="Root"><JointFree NAME="W_Root" PRE-POSITION="0 0 0" PRE-ORIENTATION="0 0 0" T="* * * * * *"/>
      <Segment NAME="A"><JointHinge NAME="Root_A" AXIS="0 0 2" PRE-POSITION="10 0 0" PRE-ORIENTATION="{pre_o}" {post}/>
      </Segment>
    </Segment>
  </Skeleton>
  <MarkerSet><Markers><Marker NAME="M" SEGMENT="A" POSITION="0 0 5"/></Markers></MarkerSet>
</KinematicModel>
""".encode()


def test_post_offsets_per_layout() -> None:
    """Nexus 1 POST- is taken as written, Nexus 2 INVERSE-POST- is inverted."""
    q = np.zeros(7)
    n1 = compile(parse_bytes(_file('POST-POSITION="0 30 0" POST-ORIENTATION="0 0 0"'), "n1.vsk"))
    np.testing.assert_allclose(forward(n1, q).markers[0, 0], [10, 30, 5], atol=1e-9)
    n2 = compile(parse_bytes(_file('INVERSE-POST-POSITION="0 30 0" INVERSE-POST-ORIENTATION="0 0 0"'), "n2.vst"))
    np.testing.assert_allclose(forward(n2, q).markers[0, 0], [10, -30, 5], atol=1e-9)
    # with a rotation: INVERSE-POST (R, t) maps segment -> joint (x_j = R x_s + t), so Post = (Rᵀ, -Rᵀ t).
    # R = Rz90, t = (0, 30, 0): Rᵀ (0, 30, 0) = (30, 0, 0), so the segment origin is (10, 0, 0) - (30, 0, 0).
    n2r = compile(parse_bytes(_file(f'INVERSE-POST-POSITION="0 30 0" INVERSE-POST-ORIENTATION="0 0 {H!r}"'), "r.vst"))
    poses = forward(n2r, q)
    np.testing.assert_allclose(poses.seg2world_t[0, 1], [-20, 0, 0], atol=1e-9)
    np.testing.assert_allclose(poses.seg2world_R[0, 1] @ [0, 1, 0], [1, 0, 0], atol=1e-12)  # Rᵀ = Rz(-90)
    np.testing.assert_allclose(poses.markers[0, 0], [-20, 0, 5], atol=1e-9)


def test_pre_orientation_is_a_helical_vector_in_the_parent_frame() -> None:
    """PRE-ORIENTATION (0, 0, π/2) turns the joint frame: the hinge axis (0, 0, 1) stays, a marker at
    (0, 0, 5) stays on the axis, and the hinge turns the segment x axis from the parent's y."""
    skel = compile(parse_bytes(_file('POST-POSITION="0 0 0" POST-ORIENTATION="0 0 0"', f"0 0 {H!r}"), "o.vsk"))
    np.testing.assert_allclose(skel.axes[1, 0], [0, 0, 1])  # normalised from "0 0 2"
    poses = forward(skel, np.zeros(7))
    np.testing.assert_allclose(poses.seg2world_R[0, 1] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    poses = forward(skel, np.array([0, 0, 0, 0, 0, 0, H]))
    np.testing.assert_allclose(poses.seg2world_R[0, 1] @ [1, 0, 0], [-1, 0, 0], atol=1e-12)


def test_free_state_is_rotation_first() -> None:
    skel = _chain(JointType.DUMMY).build()
    poses = forward(skel, np.array([0.0, 0.0, 0.0, 1.0, 2.0, 3.0]))
    np.testing.assert_allclose(poses.seg2world_t[0, 0], [1, 2, 3])
    np.testing.assert_allclose(poses.seg2world_R[0, 0], np.eye(3))
