"""Property test: whatever arrives as 'observed', a warm start or weights, the fit returns finite
poses, quality in [0, 1], and never raises the objective above the warm start's."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.skeletons import full_body
from vststream.kinematics import forward
from vststream.solving import Solver

BODY = full_body()
SOLVER = Solver(BODY, max_iterations=3)
TRUTH = forward(BODY, BODY.zero_state()).markers[0]

coord = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.sampled_from([0.0, 1e12, -1e12, 9.9e5, np.nan, np.inf]),
    st.floats(min_value=-3000, max_value=3000),
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    values=st.lists(coord, min_size=3, max_size=3 * BODY.n_markers),
    keep_truth=st.floats(min_value=0.0, max_value=1.0),
    weight=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.just(1.0)),
    seed=st.integers(0, 2**16),
)
def test_garbage_never_breaks_the_fit(values: list[float], keep_truth: float, weight: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    obs = TRUTH.copy()
    garbage = rng.random(BODY.n_markers) >= keep_truth
    flat = np.resize(np.asarray(values, dtype=np.float64), (BODY.n_markers, 3))
    obs[garbage] = flat[garbage]
    w = np.ones(BODY.n_markers)
    w[rng.integers(0, BODY.n_markers)] = weight
    q0 = BODY.zero_state() + rng.normal(0, 0.3, BODY.n_dof)
    with np.errstate(all="ignore"):
        start = SOLVER.fit(obs, q0, weights=w, iterations=0)
        res = SOLVER.fit(obs, q0, weights=w)
    for a in (res.q, res.seg2world_R, res.seg2world_t, res.seg2parent_R, res.seg2parent_t, res.model_markers):
        assert np.all(np.isfinite(a))
    assert 0.0 <= res.quality <= 1.0
    assert res.cost <= start.cost or not np.isfinite(start.cost)
    np.testing.assert_allclose(np.einsum("sij,skj->sik", res.seg2world_R, res.seg2world_R),
                               np.broadcast_to(np.eye(3), res.seg2world_R.shape), atol=1e-9)
