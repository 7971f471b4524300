"""Exact projection onto C_t^p: feasibility, optimality against a cvxpy solve, and the edge cases."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cmba_opt.errors import CmbaError
from cmba_opt.formulations.sets import ConstraintSet, lp_norm, parse_norm

DIMS = (3, 2, 4)


def _set(rng, p, eps, budget="shared", victims=(True, False, True), box_scale=1.0):
    D = sum(DIMS)
    obs = rng.normal(size=(1, D))
    low = obs[0] - box_scale * rng.uniform(0.0, 1.0, D)
    high = obs[0] + box_scale * rng.uniform(0.0, 1.0, D)
    return ConstraintSet.build(obs, low, high, eps, p, np.array(victims), DIMS, budget)


def _cvxpy_projection(cs: ConstraintSet, y: np.ndarray) -> np.ndarray:
    x = cp.Variable(y.shape[0])
    lo, hi = cs.lo[0].numpy(), cs.hi[0].numpy()
    q = {1: 1, 2: 2, "inf": "inf"}[cs.norm]
    eps = float(cs.eps[0])
    cons = [x >= lo, x <= hi]
    if cs.budget == "shared" or cs.norm == "inf":
        cons.append(cp.norm(x, q) <= eps)
    else:
        cons += [cp.norm(x[a:b], q) <= eps for a, b in cs.groups]
    cp.Problem(cp.Minimize(cp.sum_squares(x - y)), cons).solve(solver=cp.CLARABEL)
    return x.value


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    p=st.sampled_from([1, 2, "inf"]),
    eps=st.floats(0.01, 3.0),
    scale=st.floats(0.05, 5.0),
    budget=st.sampled_from(["shared", "per_agent"]),
)
def test_projection_matches_cvxpy(seed, p, eps, scale, budget):
    rng = np.random.default_rng(seed)
    cs = _set(rng, p, eps, budget)
    y = scale * rng.normal(size=(1, sum(DIMS)))
    x = cs.project(torch.from_numpy(y))
    assert bool(cs.is_feasible(x).all())
    ref = _cvxpy_projection(cs, y[0])
    d_ours = float(((x[0].numpy() - y[0]) ** 2).sum())
    d_ref = float(((ref - y[0]) ** 2).sum())
    # ours is feasible, so it can't beat the optimum; it must reach it up to solver tolerance
    assert d_ours <= d_ref + 1e-6 * max(1.0, d_ref)
    np.testing.assert_allclose(x[0].numpy(), ref, atol=2e-4 * max(1.0, scale))


@pytest.mark.parametrize("p", [1, 2, "inf"])
def test_points_inside_are_unchanged_and_projection_is_idempotent(p):
    rng = np.random.default_rng(1)
    cs = _set(rng, p, 0.5)
    y = torch.from_numpy(rng.normal(size=(1, sum(DIMS))) * 3)
    x = cs.project(y)
    torch.testing.assert_close(cs.project(x), x, atol=1e-12, rtol=0)
    inside = x * 0.5
    torch.testing.assert_close(cs.project(inside), inside, atol=0, rtol=0)


@pytest.mark.parametrize("p", [1, 2])
def test_outside_points_land_on_the_sphere_when_the_box_allows(p):
    rng = np.random.default_rng(2)
    cs = _set(rng, p, 0.3, box_scale=100.0)
    y = torch.from_numpy(rng.normal(size=(1, sum(DIMS))) * 5)
    x = cs.project(y)
    assert float(lp_norm(x, p)[0]) == pytest.approx(0.3, rel=1e-9)


def test_l1_projection_is_not_radial_rescaling():
    cs = ConstraintSet.build(np.zeros((1, 2)), -10 * np.ones(2), 10 * np.ones(2), 1.0, 1, np.array([True]), (2,))
    x = cs.project(torch.tensor([[2.0, 0.5]], dtype=torch.float64))
    # soft-threshold by 0.75: (1.25, -0.25) clipped to 0 -> (1, 0); radial scaling would give (0.8, 0.2)
    torch.testing.assert_close(x, torch.tensor([[1.0, 0.0]], dtype=torch.float64))


def test_victim_mask_and_box_hold_and_clean_point_is_feasible():
    obs = np.array([[5.0, 0.0, 0.0]])  # first coordinate already outside the data box [-1, 1]
    cs = ConstraintSet.build(obs, -np.ones(3), np.ones(3), 0.5, "inf", np.array([True, False]), (2, 1))
    x = cs.project(torch.tensor([[3.0, -3.0, 3.0]], dtype=torch.float64))
    assert float(x[0, 2]) == 0.0  # agent 1 is not a victim
    assert float(x[0, 0]) == 0.0  # the box is widened to contain the clean observation, but not further
    assert float(x[0, 1]) == -0.5
    assert bool(cs.is_feasible(torch.zeros(1, 3, dtype=torch.float64)).all())


def test_batched_eps_per_row_and_zero_budget():
    obs = np.zeros((3, 4))
    cs = ConstraintSet.build(obs, -np.ones(4), np.ones(4), np.array([0.0, 0.5, 2.0]), 2, np.array([True]), (4,))
    x = cs.project(torch.ones(3, 4, dtype=torch.float64))
    np.testing.assert_allclose(lp_norm(x, 2).numpy(), [0.0, 0.5, 2.0], atol=1e-12)


def test_bad_inputs():
    obs = np.zeros((1, 3))
    with pytest.raises(CmbaError, match="norm"):
        parse_norm(3)
    with pytest.raises(CmbaError, match="eps"):
        ConstraintSet.build(obs, -np.ones(3), np.ones(3), -0.1, 2, np.array([True]), (3,))
    with pytest.raises(CmbaError, match="shape"):
        ConstraintSet.build(np.zeros((1, 4)), -np.ones(3), np.ones(3), 0.1, 2, np.array([True]), (3,))
    with pytest.raises(CmbaError, match="per batch row"):
        ConstraintSet.build(np.zeros((2, 3)), -np.ones(3), np.ones(3), np.ones(3), 2, np.array([True]), (3,))


def test_sorted_l1_projection_equals_bisection_and_cvxpy_with_ties_and_masked_columns():
    """The sorted l1 solve (exact threshold) against the bisection it replaced, on 400 rows whose
    magnitudes tie (integers), whose box caps tie with them, with a masked agent and per-row budgets;
    and against Clarabel on a few of them."""
    from cmba_opt.formulations.sets import bisect_projection

    rng = np.random.default_rng(7)
    dims, B = (5, 3, 6), 400
    obs = rng.integers(-2, 3, size=(B, sum(dims))).astype(float)
    room = rng.integers(0, 3, size=(2, sum(dims))).astype(float)  # caps of 0, 1, 2: ties with |y|
    eps = rng.uniform(0.0, 6.0, B)
    eps[:5] = 0.0
    cs = ConstraintSet.build(obs, obs.min(0) - room[0], obs.max(0) + room[1], eps, 1, np.array([True, False, True]), dims)
    y = torch.from_numpy(rng.integers(-3, 4, size=(B, sum(dims))).astype(float))
    x = cs.project(y)
    assert bool(cs.is_feasible(x).all())
    assert float(x[:, 5:8].abs().max()) == 0.0 and float(x[:5].abs().max()) == 0.0
    x0 = torch.minimum(torch.maximum(y, cs.lo), cs.hi)
    outside = lp_norm(x0, 1) > cs.eps
    want = torch.where(outside.unsqueeze(-1), bisect_projection(y, cs.lo, cs.hi, cs.eps, 1), x0)
    want[:5] = 0.0
    torch.testing.assert_close(x, want, atol=1e-12, rtol=0)
    for r in np.flatnonzero(outside.numpy())[:8]:
        ref = _cvxpy_projection(cs.subset(slice(int(r), int(r) + 1)), y[r].numpy())
        np.testing.assert_allclose(x[r].numpy(), ref, atol=1e-5)
