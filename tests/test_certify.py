"""Certified lower bounds (cmba_opt.certify): soundness against brute force on hundreds of random small
networks, tightness where the optimum is known, and validity on the shipped teams and models.

A bound is checked against the true function at many points: it must never exceed the true minimum
(over a dense grid or all vertices, each a feasible point, so ``grid min >= true min >= bound``). The
bounds are float64 arithmetic on float64 weights here, so the checks allow only float64 rounding
(``ROUND``); on the shipped float32 networks the float32 objective is compared with ``F32_OBJECTIVE``.
"""

from __future__ import annotations

import itertools
import json

import cvxpy as cp
import numpy as np
import pytest
import torch

from cmba_opt.certify.bab import branch_and_bound, certified_gap
from cmba_opt.certify.bounds import (
    interval_bounds,
    interval_objective_bound,
    linear_bounds,
    objective_lower_bound,
    relaxation,
)
from cmba_opt.certify.chain import Activation, Affine, Chain, InputSet, composite_chain, embed
from cmba_opt.certify.milp import output_range

ROUND = 1e-9  # float64 rounding of these small networks, relative to the scale of the values
F32_OBJECTIVE = 1e-5  # float32 objective of the 3 x 1000 model against its float64 value, relative


def random_chain(rng, d, B, kinds=None, widths=None):
    kinds = kinds or [rng.choice(["relu", "tanh"]) for _ in range(rng.integers(1, 4))]
    widths = widths or [int(rng.integers(3, 10)) for _ in kinds]
    dims = [d, *widths, int(rng.integers(1, 3))]
    ops = []
    for k, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        W = torch.as_tensor(rng.normal(size=(b, a)) * rng.uniform(0.5, 2.0) / np.sqrt(a))
        ops.append(Affine(W, torch.as_tensor(rng.normal(size=(B, b)) * 0.5)))
        if k < len(kinds):
            ops.append(Activation(str(kinds[k])))
    return Chain(tuple(ops))


def random_box(rng, B, d):
    c = rng.normal(size=(B, d))
    r = rng.uniform(0.01, 1.5, size=(B, d))
    lo, hi = torch.as_tensor(c - r), torch.as_tensor(c + r)
    return InputSet(lo, hi, torch.full((B,), np.inf), "inf", ((0, d),))


def grid(iset: InputSet, n: int) -> torch.Tensor:
    """``(B, n^d, d)`` points of a regular grid of each row's box (vertices included)."""
    B, d = iset.lo.shape
    u = torch.as_tensor(np.array(list(itertools.product(np.linspace(0, 1, n), repeat=d))))
    return iset.lo[:, None] + (iset.hi - iset.lo)[:, None] * u[None]


def values(chain: Chain, pts: torch.Tensor) -> torch.Tensor:
    """``g`` at ``pts`` ``(B, P, d)`` -> ``(B, P, k)``."""
    B, P, d = pts.shape
    return chain.rows(torch.arange(B).repeat_interleave(P)).forward(pts.reshape(B * P, d)).reshape(B, P, -1)


def test_relaxations_enclose_the_activation():
    rng = np.random.default_rng(0)
    lo = torch.as_tensor(rng.normal(size=400) * 3)
    u = lo + torch.as_tensor(np.concatenate([rng.exponential(2.0, 380), np.zeros(10), np.full(10, 1e-12)]))
    z = lo[:, None] + (u - lo)[:, None] * torch.linspace(0, 1, 2001, dtype=torch.float64)[None]
    for kind in ("relu", "tanh"):
        al, bl, au, bu = relaxation(kind, lo, u)
        phi = torch.relu(z) if kind == "relu" else torch.tanh(z)
        assert (al[:, None] * z + bl[:, None] <= phi + ROUND).all(), kind
        assert (au[:, None] * z + bu[:, None] >= phi - ROUND).all(), kind
        assert (al >= 0).all() and (au >= 0).all()


def test_a_broken_relaxation_is_caught(monkeypatch):
    """The brute-force check below fails on an unsound relaxation (so passing it means something)."""
    import cmba_opt.certify.bounds as bounds

    honest = bounds.relaxation

    def broken(kind, lo, u):
        al, bl, au, bu = honest(kind, lo, u)
        return al, bl, au, bu - 0.05  # the upper line moved below the function

    monkeypatch.setattr(bounds, "relaxation", broken)
    assert _violations(seed=1, cases=40) > 0


def _violations(seed: int, cases: int) -> int:
    """Points where the linear or interval bounds fail to enclose ``g``, over random cases."""
    rng = np.random.default_rng(seed)
    bad = 0
    for _ in range(cases):
        d, B = int(rng.integers(1, 4)), 3
        chain, iset = random_chain(rng, d, B), random_box(rng, B, d)
        pts = torch.cat([grid(iset, 5 if d == 3 else 9), iset.lo[:, None] + (iset.hi - iset.lo)[:, None]
                         * torch.rand(B, 200, d, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))], 1)  # fmt: skip
        g = values(chain, pts)
        lo_i, hi_i, _ = interval_bounds(chain, iset)
        lb = linear_bounds(chain, iset)
        tol = ROUND * (1 + g.abs())
        bad += int((g < lo_i[:, None] - tol).sum() + (g > hi_i[:, None] + tol).sum())
        bad += int((g < lb.lower[:, None] - tol).sum() + (g > lb.upper[:, None] + tol).sum())
        low = torch.einsum("bkd,bpd->bpk", lb.A_l, pts) + lb.c_l[:, None]
        up = torch.einsum("bkd,bpd->bpk", lb.A_u, pts) + lb.c_u[:, None]
        bad += int((g < low - tol).sum() + (g > up + tol).sum())
    return bad


def test_bounds_enclose_random_networks():
    """300 random relu/tanh chains of 1-3 layers on 1-3 inputs: interval, linear output intervals and
    the linear functions themselves hold at every grid and random point."""
    assert _violations(seed=2, cases=300) == 0


def test_objective_bound_never_exceeds_the_brute_force_minimum():
    """100 random cases of 4 rows on 1-2 inputs: the interval bound, the dual bound and branch and bound are
    <= the grid minimum; the dual bound is >= the interval bound; branch and bound closes the gap to
    the grid minimum (used as the upper bound) on most rows within 256 leaves (a leaf budget, not a
    time limit, so the count does not depend on the machine)."""
    rng = np.random.default_rng(3)
    closed = total = 0
    for _ in range(100):
        d, B = int(rng.integers(1, 3)), 4
        chain, iset = random_chain(rng, d, B), random_box(rng, B, d)
        k = chain.out_dim
        w = torch.as_tensor(rng.uniform(0.5, 2.0, size=k))
        g = values(chain, grid(iset, 201 if d == 1 else 41))
        t = g.mean(1) + torch.as_tensor(rng.normal(size=(B, k)))  # a target near the reachable values
        f = (w * (g - t[:, None]) ** 2).sum(-1)
        fmin = f.min(1).values
        lb = linear_bounds(chain, iset)
        ib = interval_objective_bound(lb.lower, lb.upper, t, w)
        db, _ = objective_lower_bound(lb, iset, t, w)
        f0 = f[:, 0]
        res = branch_and_bound(chain, iset, t, w, fmin, f0, tol=1e-3, time_limit=np.inf, max_leaves=256)
        tol = ROUND * (1 + fmin.abs())
        assert (ib <= fmin + tol).all() and (db <= fmin + tol).all() and (res["lower_bound"] <= fmin + tol).all()
        assert (db >= ib - tol).all()
        closed += int(res["converged"].sum())
        total += B
    assert closed >= 0.8 * total, f"branch and bound closed {closed} of {total} rows"


def test_dual_bound_reaches_the_qp_optimum():
    """On random linear bounds with two outputs, the closed-form dual (with the output interval) reaches
    the optimum of the convex QP over the same constraints (cvxpy + Clarabel) within 1e-3 relative and
    never exceeds it."""
    rng = np.random.default_rng(4)
    for _ in range(20):
        d, B = 3, 2
        chain, iset = random_chain(rng, d, B, kinds=["relu"], widths=[6]), random_box(rng, B, d)
        chain = Chain(chain.ops[:-1] + (Affine(torch.as_tensor(rng.normal(size=(2, 6))), torch.zeros(B, 2, dtype=torch.float64)),))
        lb = linear_bounds(chain, iset)
        t = torch.as_tensor(rng.normal(size=(B, 2)) * 2)
        w = torch.tensor([1.0, 0.7], dtype=torch.float64)
        db, _ = objective_lower_bound(lb, iset, t, w, steps=400)
        for r in range(B):
            x, y = cp.Variable(d), cp.Variable(2)
            cons = [x >= iset.lo[r].numpy(), x <= iset.hi[r].numpy(),
                    y >= lb.A_l[r].numpy() @ x + lb.c_l[r].numpy(), y <= lb.A_u[r].numpy() @ x + lb.c_u[r].numpy(),
                    y >= lb.lower[r].numpy(), y <= lb.upper[r].numpy()]  # fmt: skip
            qp = cp.Problem(cp.Minimize(cp.sum(cp.multiply(w.numpy(), cp.square(y - t[r].numpy())))), cons)
            qp.solve(solver=cp.CLARABEL)
            assert db[r] <= qp.value + 1e-7 * (1 + abs(qp.value))
            assert db[r] >= qp.value - 1e-3 * (1 + abs(qp.value))


def test_milp_range_is_exact_on_random_relu_networks():
    """The MILP range of a relu chain contains every grid value and is within the grid's resolution of
    the grid's extremes (1-D inputs, 4001 points)."""
    rng = np.random.default_rng(5)
    for _ in range(30):
        B = 2
        chain = random_chain(rng, 1, B, kinds=["relu", "relu"], widths=[8, 8])
        iset = random_box(rng, B, 1)
        g = values(chain, grid(iset, 4001))
        lb = linear_bounds(chain, iset)
        lo, hi, stats = output_range(chain, iset, list(lb.pre))
        assert stats["time_limit"] == 0
        gmin, gmax = g.min(1).values, g.max(1).values
        scale = 1e-5 * (1 + g.abs().amax(1))
        assert (lo <= gmin + scale).all() and (hi >= gmax - scale).all()
        step = (gmax - gmin).clamp_min(1.0) * 1e-2
        assert (lo >= gmin - step).all() and (hi <= gmax + step).all()
        assert (lo >= lb.lower - scale).all() and (hi <= lb.upper + scale).all()


def test_certified_gap_definition():
    ub, lb, f0 = torch.tensor([1.0, 2.0, 3.0]), torch.tensor([1.0, 1.0, 0.0]), torch.tensor([2.0, 2.0, 3.0])
    assert torch.allclose(certified_gap(ub, lb, f0), torch.tensor([0.0, 1.0, 1.0]))


# ---------------------------------------------------------------- the engine's problems


def test_tight_on_the_known_optima_linf():
    """On the shared known-optima suite (linear team and model), linf: the bound equals the optimum."""
    from cmba_opt.certify import certify_fixed
    from tests.known_optima import box_qp, linear_over_ball

    for known in (linear_over_ball("inf"), box_qp("inf")):
        p = known.problem
        V = tuple(int(i) for i in np.flatnonzero(p.cset.victims[0].numpy()))
        cert = certify_fixed(p, V, np.zeros_like(p.obs), methods=("linear",))
        opt = known.optimum
        assert np.all(cert.lower_bound <= opt + 1e-6 * (1 + np.abs(opt))), known.name
        assert np.all(cert.lower_bound >= opt - 1e-4 * (1 + np.abs(opt))), known.name


def test_valid_on_the_known_optima_l1_l2():
    """l1 and l2: valid (the box and the ball are concretised separately, so only linear_over_ball,
    where the box does not bind, is tight)."""
    from cmba_opt.certify import certify_fixed
    from tests.known_optima import box_qp, linear_over_ball

    for norm in (1, 2):
        for known, tight in ((linear_over_ball(norm), True), (box_qp(norm), False)):
            p = known.problem
            V = tuple(int(i) for i in np.flatnonzero(p.cset.victims[0].numpy()))
            cert = certify_fixed(p, V, np.zeros_like(p.obs), methods=("linear",))
            opt = known.optimum
            assert np.all(cert.lower_bound <= opt + 1e-6 * (1 + np.abs(opt))), known.name
            if tight:
                assert np.all(cert.lower_bound >= opt - 1e-4 * (1 + np.abs(opt))), known.name


@pytest.fixture(scope="module")
def cheetah6():
    from cmba_opt.agents import load_agents
    from cmba_opt.dynamics.model import load_dynamics
    from cmba_opt.experiments.gap import sample_states
    from cmba_opt.tasks import get_task

    task = get_task("HalfCheetah-6x1")
    team, dyn = load_agents("zoo", task), load_dynamics("zoo", task)
    obs, st = sample_states(task, team, 6, seed=3, episodes=1)
    return task, team, dyn, obs, st


def test_bounds_hold_on_the_shipped_networks(cheetah6):
    """HalfCheetah-6x1, victim 2, linf eps 0.05: every method's bound is <= the objective (float64)
    at the attack's answer and at 500 random feasible points per row (100 of them vertices), and
    <= the float32 objective at 100 of them within ``F32_OBJECTIVE``; the best bound is the largest."""
    from cmba_opt.certify import certify_fixed, objective64
    from cmba_opt.formulations.problems import FixedVictimProblem
    from cmba_opt.solvers import get_solver
    from cmba_opt.solvers.presets import pgd_options

    task, team, dyn, obs, st = cheetah6
    p = FixedVictimProblem.build(task, team, dyn, obs, st, eps=0.05, victims=(2,))
    sol = get_solver("pgd").solve(p, **pgd_options({"preset": "default"}))
    cert = certify_fixed(p, (2,), sol.dx, time_limit=10.0)
    assert set(cert.bounds) == {"interval", "linear", "split", "milp"} or set(cert.bounds) == {"interval", "linear", "split"}
    chain, iset = composite_chain(p, (2,))
    t, w = torch.as_tensor(p.objective.target_value), torch.as_tensor(p.objective.target_weight)
    g = torch.Generator().manual_seed(0)
    u = torch.rand(p.batch, 500, iset.lo.shape[1], dtype=torch.float64, generator=g)
    u[:, :100] = u[:, :100].round()  # vertices too
    pts = iset.lo[:, None] + (iset.hi - iset.lo)[:, None] * u
    f = (w * (values(chain, pts) - t[:, None]) ** 2).sum(-1)
    f_min = np.minimum(objective64(p, (2,), sol.dx), f.min(1).values.numpy())
    f32_min = sol.objective.copy()
    for k in range(0, 500, 5):
        f32_min = np.minimum(f32_min, p.value(embed(p, (2,), pts[:, k])))
    for name, b in cert.bounds.items():
        assert np.all(b <= f_min + ROUND * (1 + np.abs(f_min))), name
        assert np.all(b <= f32_min + F32_OBJECTIVE * (1 + np.abs(f32_min))), name
    assert np.allclose(cert.lower_bound, np.minimum(np.max(np.stack(list(cert.bounds.values())), 0), cert.upper_bound))
    assert np.all(cert.certified_gap >= 0)


def test_victim_selection_intervals(cheetah6):
    """Problem (5) on HalfCheetah-6x1: each set's interval holds its best point; where a set is
    certified optimal its upper bound is below every other set's lower bound."""
    from cmba_opt.certify import certify_selection
    from cmba_opt.formulations.problems import VictimSelectionProblem
    from cmba_opt.solvers import get_solver
    from cmba_opt.solvers.presets import pgd_options

    task, team, dyn, obs, st = cheetah6
    p = VictimSelectionProblem.build(task, team, dyn, obs[:2], st[:2], eps=0.05, n_victims=1)
    best = {S: get_solver("pgd").solve(p.restricted(S), **pgd_options({"preset": "default"})).dx for S in p.subsets()}
    res = certify_selection(p, best, time_limit=2.0, methods=("linear", "split"))
    lb = np.stack([res["certificates"][S].lower_bound for S in p.subsets()])
    ub = np.stack([res["certificates"][S].upper_bound for S in p.subsets()])
    assert np.all(lb <= ub + ROUND * (1 + np.abs(ub)))
    for r in range(p.batch):
        if res["best_set_certified"][r]:
            k = res["best_set"][r]
            assert np.all(np.delete(lb[:, r], k) >= ub[k, r])
    assert np.all(res["lower_bound"] == lb.min(0))


def test_cli_certify_json_and_bad_input(tmp_path):
    """``cmba gap --certify --json``: per-row bounds, the summary and zero validity violations; for
    problem (5) each victim set's interval and the best set (JSON-serialisable); a bad
    --certify-time or method is one line and exit 2."""
    import subprocess
    import sys

    def run(*extra):
        return subprocess.run([sys.executable, "-m", "cmba_opt.cli", "gap", "--task", "HalfCheetah-6x1", "--states", "4",
                               "--eps", "0.05", "--victims", "1", "--backends", "pgd", "--no-reference", *extra],
                              capture_output=True, text=True)  # fmt: skip

    out = run("--certify", "--certify-time", "5", "--json")
    assert out.returncode == 0, out.stderr
    c = json.loads(out.stdout)["certificate"]
    assert c["valid"]["violations"] == 0 and c["valid"]["points_checked"] == 4
    assert len(c["rows"]) == 4 and all(r["lower_bound"] <= r["upper_bound"] + 1e-9 for r in c["rows"])
    assert 0.0 <= c["share_within_1pct"] <= c["share_within_10pct"] <= 1.0
    sel = subprocess.run([sys.executable, "-m", "cmba_opt.cli", "gap", "--task", "HalfCheetah-6x1", "--states", "2",
                          "--eps", "0.05", "--victims", "choose:1", "--backends", "pgd", "--no-reference", "--certify",
                          "--certify-time", "1", "--certify-methods", "linear,split", "--json"],
                         capture_output=True, text=True)  # fmt: skip
    assert sel.returncode == 0, sel.stderr
    row = json.loads(sel.stdout)["certificate"]["first_rows"][0]
    assert len(row["intervals"]) == 6 and all(lo <= hi + 1e-9 for lo, hi in row["intervals"].values())
    assert row["best_set"] in ([i] for i in range(6))
    for extra in (("--certify", "--certify-time", "0"), ("--certify", "--certify-methods", "crown9")):
        bad = run(*extra)
        assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr


def test_certification_refuses_teams_it_cannot_bound_before_solving(cheetah6):
    """A team of plain nn.Sequential actors (not the engine's MLPs) gets the one-line reason, raised
    by run_gap before any backend runs."""
    from unittest import mock

    import examples.sequential_team as st
    from cmba_opt.agents import load_agents
    from cmba_opt.errors import CmbaError
    from cmba_opt.experiments import gap

    task, _, dyn, _, _ = cheetah6
    team = load_agents("examples.sequential_team:make_team", task)
    assert st is not None and not team.exportable
    with mock.patch.object(gap, "get_solver", side_effect=AssertionError("a backend ran")):
        with pytest.raises(CmbaError, match="engine's MLP"):
            gap.run_gap(task, team, dyn, states=2, eps=0.05, norm="inf", victims="0", backends=["pgd"], certify={})
