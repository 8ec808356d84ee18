from __future__ import annotations

import numpy as np
import pytest

from tests.skeletons import chain, full_body
from vststream.kinematics import JointType, SkeletonBuilder, forward


def test_full_body_stands_upright_with_feet_on_the_floor() -> None:
    sk = full_body()
    assert sk.n_segments == 15 and sk.n_markers == 41
    poses = forward(sk, sk.zero_state())
    z = poses.markers[0, :, 2]
    head = [sk.marker_index(m) for m in ("LFHD", "RFHD")]
    feet = [sk.marker_index(m) for m in ("LHEE", "RHEE", "LTOE", "RTOE")]
    assert z[head].min() > 1500
    assert 0 < z[feet].max() < 80


def test_hinge_chain_matches_hand_computation() -> None:
    sk = chain(JointType.HINGE)
    q = np.zeros(sk.n_dof)
    q[sk.dof_start[1]] = np.pi / 2  # A turns 90° about z
    m = forward(sk, q).markers[0]
    # A's frame at (100,0,0) turned 90°: its marker (50,0,0) lands at (100,50,0); B at (100,100,0)+(0,50,0)
    np.testing.assert_allclose(m[sk.marker_index("A1")], [100, 50, 0], atol=1e-9)
    np.testing.assert_allclose(m[sk.marker_index("B1")], [100, 150, 0], atol=1e-9)


def test_builder_rejects_bad_input() -> None:
    b = SkeletonBuilder("X")
    with pytest.raises(ValueError, match="parent 'Nope'"):
        b.add_segment("S", "Nope", JointType.BALL)
    b.add_segment("S", None, JointType.BALL)
    with pytest.raises(ValueError, match="COVARIANCE needs 9"):
        b.add_segment("T", "S", JointType.BALL, covariance=[1, 2, 3, 4, 5])
    with pytest.raises(ValueError, match="unknown segment"):
        b.add_marker("M", "Pelvs", (0, 0, 0))
