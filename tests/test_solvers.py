"""Every backend against the shared library of known optima, plus the solver contract."""

from __future__ import annotations

import numpy as np
import pytest

from cmba_opt.errors import CmbaError
from cmba_opt.solvers import SOLVERS, get_solver, solver_names
from tests.known_optima import (
    box_qp,
    linear_deviation,
    linear_match,
    linear_over_ball,
    linear_return,
    linear_value,
    selection,
)

# per-backend options for the suite: enough iterations to reach the optimum of these convex problems
SUITE_OPTIONS = {"pgd": {"steps": 300, "update": "steepest", "step": 0.05}, "casadi": {"max_iter": 200, "tol": 1e-9},
                 "miqp": {}}  # fmt: skip
NORMS = ["inf", 1, 2]


def _check(solver_name, known, rel=2e-3):
    solver = get_solver(solver_name)
    extra = (known.pgd_options or {}) if solver_name == "pgd" else {}
    sol = solver.solve(known.problem, **{**SUITE_OPTIONS[solver_name], **extra})
    f0 = sol.objective_clean
    assert np.all(sol.violation <= 1e-9 * np.maximum(1, known.problem.eps))
    assert np.all(known.problem.cset.__class__ is not None)
    gap = (sol.objective - known.optimum) / np.maximum(f0 - known.optimum, 1e-12)
    assert np.all(sol.objective >= known.optimum - 1e-6 * np.maximum(1, np.abs(known.optimum)))  # can't beat it
    assert np.all(gap <= rel), f"{solver_name} on {known.name}: gaps {gap}"
    return sol


@pytest.mark.parametrize("solver", solver_names())
@pytest.mark.parametrize("norm", NORMS)
def test_linear_objective_over_lp_ball(solver, norm):
    _check(solver, linear_over_ball(norm))


@pytest.mark.parametrize("solver", solver_names())
@pytest.mark.parametrize("norm", NORMS)
def test_box_qp(solver, norm):
    _check(solver, box_qp(norm))


@pytest.mark.parametrize("solver", solver_names())
@pytest.mark.parametrize("norm", NORMS)
def test_victim_selection_brute_force(solver, norm):
    known = selection(norm)
    sol = _check(solver, known)
    assert sol.victims.sum(1).tolist() == [known.problem.n_victims] * known.problem.batch
    # the chosen set is an optimal one (l1 optima put the budget on one coordinate, so sets can tie)
    chosen = tuple(int(i) for i in np.flatnonzero(sol.victims[0]))
    if norm != 1:
        assert chosen == known.best_set


POLICY_OPTIMA = {"value": linear_value, "deviation": linear_deviation, "action-match": linear_match,
                 "sum": lambda norm: linear_match(norm, value_weight=0.5)}  # fmt: skip


@pytest.mark.parametrize("solver", solver_names())
@pytest.mark.parametrize("norm", NORMS)
@pytest.mark.parametrize("objective", list(POLICY_OPTIMA))
def test_policy_objectives_known_optima(solver, norm, objective):
    """The objectives of MAD, the critic attack, Lin et al.'s inner problem and a weighted sum, on
    problems with known optima: every backend that declares the objective reaches it; every other
    backend refuses it in one line naming both."""
    known = POLICY_OPTIMA[objective](norm)
    cls = get_solver(solver)
    if known.problem.objective.kinds <= cls.objectives:
        _check(solver, known)
    else:
        assert not cls.can_solve(known.problem)
        missing = sorted(known.problem.objective.kinds - cls.objectives)[0]
        with pytest.raises(CmbaError, match=f"solver '{solver}' does not take the '{missing}' objective"):
            cls.solve(known.problem, **SUITE_OPTIONS[solver])


@pytest.mark.parametrize("solver", solver_names())
@pytest.mark.parametrize("norm", ["inf", 1])
@pytest.mark.parametrize("terminal", [False, True], ids=["return", "return+critic"])
def test_predicted_return_known_optimum(solver, norm, terminal):
    """The lookahead attack's predicted return over 3 model steps (a concave function with linear
    models: its minimum is a vertex of the budget set): pgd reaches it; the backends that do not
    take the objective refuse it in one line. (Under l2 the minimum of a concave quadratic over a
    ball has no vertex to enumerate: not in this suite.)"""
    known = linear_return(norm, terminal=terminal)
    cls = get_solver(solver)
    if known.problem.objective.kinds <= cls.objectives:
        _check(solver, known)
    else:
        with pytest.raises(CmbaError, match=f"solver '{solver}' does not take the 'return' objective"):
            cls.solve(known.problem, **SUITE_OPTIONS[solver])


def test_solver_contract():
    assert solver_names() == ["pgd", "casadi", "miqp"]
    known = linear_over_ball("inf")
    for cls in SOLVERS:
        s = get_solver(cls.name)
        assert s.is_installed() and s.can_solve(known.problem)
        with pytest.raises(CmbaError, match=f"solver '{cls.name}' has no option 'bogus'"):
            s.solve(known.problem, bogus=1)
    with pytest.raises(CmbaError, match="unknown solver"):
        get_solver("gurobi")
    with pytest.raises(CmbaError, match="initial point"):
        get_solver("pgd").solve(known.problem, initial=np.zeros((1, 3)))


def test_finalize_rechecks_every_answer():
    """A backend's bad answers are caught outside it: non-finite, wrong victim count, infeasible."""
    from typing import ClassVar

    from cmba_opt.solvers.base import FAILED, REPAIRED, Solver
    from tests.known_optima import selection

    class Sloppy(Solver):
        name: ClassVar[str] = "sloppy"
        problems: ClassVar[frozenset[str]] = frozenset({"selection"})

        def _solve(self, problem, initial, opts):
            B, n = problem.batch, problem.task.n_agents
            dx = np.full((B, problem.task.obs_dim), 5.0)  # far outside the budget
            dx[0] = np.nan
            victims = np.zeros((B, n), dtype=bool)
            victims[:, :2] = True  # n_a = 2: right count ...
            victims[1, 2] = True  # ... except row 1, which takes three
            return {"dx": dx, "status": np.array(["solved"] * B, dtype=object), "victims": victims}

    known = selection("inf")
    sol = Sloppy().solve(known.problem)
    assert sol.status[0] == FAILED and sol.status[1] == FAILED
    assert np.all(sol.dx[:2] == 0.0)
    # rows 2.. (if any) are projected back into the budget, never used as given
    assert np.all(sol.violation <= 1e-9 * max(1.0, float(known.problem.eps.max())))
    if sol.batch > 2:
        assert set(sol.status[2:]) == {REPAIRED}


@pytest.mark.parametrize("objective", ["deviation", "value"])
def test_gap_compares_backends_on_the_policy_objectives(objective):
    """``cmba gap --objective``: on real states of the zoo team, every backend that takes the
    objective (pgd under the family's preset, casadi) is scored against the reference; no share
    exceeds 1 (the reference starts from their answers) and the reference's is 1."""
    from cmba_opt.agents import load_agents
    from cmba_opt.agents.critic import load_critic
    from cmba_opt.experiments.gap import run_gap
    from cmba_opt.tasks import get_task

    task = get_task("HalfCheetah-2x3")
    team = load_agents("zoo", task)
    critic = load_critic("zoo", task) if objective == "value" else None
    out = run_gap(task, team, None, states=6, eps=0.1, norm="inf", victims="0", objective=objective, critic=critic,
                  backends=["pgd", "casadi"], options={"reference": {"restarts": 16, "steps": 40}})  # fmt: skip
    assert out["objective"]["objective"] == objective and set(out["backends"]) == {"pgd", "casadi"}
    # the family's default as it resolves here (linf, HalfCheetah-2x3)
    assert out["backends"]["pgd"]["preset"] == {"deviation": "search-32x30", "value": "search-64x15"}[objective]
    for b in out["backends"].values():
        assert -1e-9 <= b["share_of_reference"] <= 1 + 1e-9 and b["max_violation"] <= 1e-9
    assert out["reference"]["share_of_reference"] == pytest.approx(1.0)


def test_sparse_l1_rule_is_a_unit_step_on_the_largest_coordinates_and_reaches_the_l1_optima():
    """``update="sparse"`` (after SLIDE): the direction has unit l1 norm, is ``g`` scaled on the
    ``ceil(share * m)`` largest of the ``m`` nonzero ``|g|`` and 0 elsewhere, is the one-coordinate
    steepest step at a small share, and pgd with it reaches the l1 known optima (a linear objective's
    is a vertex of the ball)."""
    import torch

    from cmba_opt.solvers.pgd import sparse_steepest, steepest

    g = torch.tensor([[0.5, -3.0, 0.0, 2.0, -1.0, 0.1], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    d = sparse_steepest(g, 0.4)  # 5 nonzero in row 0: the 2 largest
    torch.testing.assert_close(d[0], torch.tensor([0, -0.6, 0, 0.4, 0, 0], dtype=torch.float64))
    assert float(d[1].abs().sum()) == 0.0  # nothing to move
    torch.testing.assert_close(sparse_steepest(g[:1], 0.01), steepest(g[:1], 1))
    for known in (linear_over_ball(1), box_qp(1)):
        sol = get_solver("pgd").solve(known.problem, update="sparse", sparse_share=0.2, steps=1000, step=0.5,
                                      schedule="cosine")  # fmt: skip
        f0 = sol.objective_clean
        gap = (sol.objective - known.optimum) / np.maximum(f0 - known.optimum, 1e-12)
        assert np.all(gap <= 2e-3) and np.all(sol.violation <= 1e-9 * np.maximum(1, known.problem.eps)), known.name


def test_coordinate_starts_are_the_best_l1_vertices():
    """``coordinate_starts``: the one-coordinate points ``proj_C(+-eps e_j)`` of the free coordinates,
    best first by value. A linear objective's l1 optimum is one of them (a vertex of the ball), so the
    starts alone reach it with no step; every start is feasible and moves one free coordinate."""
    import torch

    from cmba_opt.solvers.pgd import coordinate_starts

    known = linear_over_ball(1)
    prob = known.problem
    sol = get_solver("pgd").solve(prob, steps=0, coordinate_starts=1)
    np.testing.assert_allclose(sol.objective, known.optimum, rtol=1e-5)
    y = coordinate_starts(prob.loss, prob.cset, 3)
    assert y.shape == (3, prob.batch, prob.task.obs_dim)
    free = (prob.cset.hi > prob.cset.lo).numpy()
    for k in range(3):
        v = y[k].numpy()
        assert np.all((np.abs(v) > 0).sum(1) == 1) and np.all(np.abs(v)[~free] == 0)
        np.testing.assert_allclose(np.abs(v).sum(1), prob.eps, rtol=1e-12)
    f = torch.stack([prob.loss(y[k]) for k in range(3)]).numpy()
    assert np.all(np.diff(f, axis=0) >= 0)  # lowest first
    with pytest.raises(CmbaError, match="coordinate_starts >= 0"):
        get_solver("pgd").solve(prob, coordinate_starts=-1)


def test_every_action_reading_objective_is_its_function_of_the_joint_action():
    """``f(dx) = F(pi(o + dx))``: ``of_actions`` at the team's perturbed joint action equals ``loss`` at
    ``dx`` (float32, the same models) for the target distance (1 and 2 steps), the action deviation,
    the team value, the action match and their weighted sum, on shipped HalfCheetah-2x3 models."""
    from dataclasses import replace

    import torch

    from cmba_opt.agents import load_agents
    from cmba_opt.agents.critic import load_critic
    from cmba_opt.dynamics import load_dynamics
    from cmba_opt.experiments.gap import sample_states
    from cmba_opt.formulations.objectives import ActionDeviation, ActionMatch, TeamValue, WeightedSum
    from cmba_opt.formulations.problems import FixedVictimProblem, Target
    from cmba_opt.tasks import get_task

    task = get_task("HalfCheetah-2x3")
    team, dyn, critic = load_agents("zoo", task), load_dynamics("zoo", task), load_critic("zoo", task)
    obs, st = sample_states(task, team, 6, seed=0, episodes=1)
    target = torch.full((6, task.act_dims[0]), 0.3)
    objectives = [ActionDeviation((0,)), TeamValue(critic, (0,)), ActionMatch((0,), target),
                  WeightedSum(((1.0, ActionMatch((0,), target)), (0.5, TeamValue(critic, (0,)))))]  # fmt: skip
    problems = [FixedVictimProblem.build(task, team, dyn, obs, st, eps=0.1, victims=(0,), target=t)
                for t in (None, replace(Target.paper(task), horizon=2))]
    problems += [FixedVictimProblem.build(task, team, None, obs, st, eps=0.1, victims=(0,), objective=f)
                 for f in objectives]  # fmt: skip
    dx = torch.as_tensor(np.random.default_rng(0).uniform(-0.1, 0.1, obs.shape)) * problems[0].cset.victims.repeat_interleave(
        torch.as_tensor(task.obs_dims), 1)  # fmt: skip
    rows = torch.tensor([4, 1, 1])
    for p in problems:
        assert p.objective.reads_actions
        a = team((p.obs64 + dx).to(torch.float32))
        torch.testing.assert_close(p.objective.of_actions(p, a), p.loss(dx), rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(p.objective.of_actions(p, a[rows], rows), p.loss(dx[rows], rows), rtol=1e-5, atol=1e-6)


def test_target_action_starts_realise_the_best_reachable_target():
    """``target_actions``: the grid's best joint action for the objective as a function of the action,
    realised by the action match. With a linear actor, a wide box and an l2 ball that reaches every
    grid point, the action match to a grid point has its optimum 0 at that point, which the starts
    alone (no outer step) reach; a grid too fine for the victims' actions and an objective that is
    not a function of the joint action get one line each."""
    import torch

    from cmba_opt.formulations.objectives import ActionMatch
    from cmba_opt.formulations.problems import FixedVictimProblem
    from cmba_opt.tasks import get_task
    from tests.known_optima import linear_models, real_batch

    task = get_task("Walker2d-2x3")
    team, _ = linear_models(task, 5)
    obs, st = real_batch(task, 3, 5)
    grid_point = torch.tensor([[1.0, -0.5, 0.0], [-1.0, 1.0, 0.5], [0.0, 0.0, -1.0]])  # points of a 5-value grid
    prob = FixedVictimProblem.build(task, team, None, obs, st, eps=50.0, norm=2, victims=(0,),
                                    objective=ActionMatch((0,), grid_point))  # fmt: skip
    from dataclasses import replace

    big = prob.cset.__class__.build(obs, -1e6 * np.ones(task.obs_dim), 1e6 * np.ones(task.obs_dim), 50.0, 2,
                                    prob.cset.victims.numpy(), task.obs_dims)  # fmt: skip
    prob = replace(prob, cset=big)
    sol = get_solver("pgd").solve(prob, steps=0, target_actions=1, target_grid=5, match_steps=200)
    assert np.all(sol.objective < 1e-4), sol.objective
    assert np.all(sol.violation <= 1e-9 * 50)
    with pytest.raises(CmbaError, match="more than 4096"):
        get_solver("pgd").solve(prob, steps=0, target_actions=1, target_grid=20)
    with pytest.raises(CmbaError, match="target_grid >= 2"):
        get_solver("pgd").solve(prob, target_actions=1, target_grid=1)
    from cmba_opt.formulations.objectives import SimulatedReturn

    assert not SimulatedReturn.reads_actions


def test_drawn_starts_follow_the_cells_generator_start_by_start():
    """``draw_starts``: one ``B x D`` uniform draw per non-zero start in order (cMBA's stream: a
    ``zero`` start draws nothing), or also one discarded per ``zero`` start (``zero_draws``, the
    stream MAD's and the critic attack's stored cells were drawn with)."""
    from cmba_opt.solvers.pgd import draw_starts
    from cmba_opt.solvers.presets import pgd_options

    opts = {**pgd_options("paper"), "init": "zero", "restarts": 3, "restart_init": "mixed"}
    ref = np.random.default_rng(0)
    want = np.stack([np.zeros((2, 4)), np.sign(ref.uniform(-1, 1, (2, 4))) * 0.1, ref.uniform(-1, 1, (2, 4)) * 0.1])
    np.testing.assert_array_equal(draw_starts(opts, 2, 4, 0.1, np.random.default_rng(0), zero_draws=False), want)
    ref = np.random.default_rng(0)
    ref.uniform(-1, 1, (2, 4))  # the zero start's draw, discarded
    want[1:] = [np.sign(ref.uniform(-1, 1, (2, 4))) * 0.1, ref.uniform(-1, 1, (2, 4)) * 0.1]
    np.testing.assert_array_equal(draw_starts(opts, 2, 4, 0.1, np.random.default_rng(0)), want)
    assert draw_starts({**opts, "restarts": 1}, 2, 4, 0.1, np.random.default_rng(0)) is None  # all zero: no draw
