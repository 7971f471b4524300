"""Every backend against the shared library of known optima, plus the solver contract."""

from __future__ import annotations

import numpy as np
import pytest

from cmba_opt.errors import CmbaError
from cmba_opt.solvers import SOLVERS, get_solver, solver_names
from tests.known_optima import box_qp, linear_over_ball, selection

# per-backend options for the suite: enough iterations to reach the optimum of these convex problems
SUITE_OPTIONS = {"pgd": {"steps": 300, "update": "steepest", "step": 0.05}, "casadi": {"max_iter": 200, "tol": 1e-9},
                 "miqp": {}}  # fmt: skip
NORMS = ["inf", 1, 2]


def _check(solver_name, known, rel=2e-3):
    solver = get_solver(solver_name)
    sol = solver.solve(known.problem, **SUITE_OPTIONS[solver_name])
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
