"""A target horizon T > 1 on the real zoo team and model: the CasADi NLP unrolled over T steps, the
MIQP checker's refusal, and cMBA's receding-horizon warm start.

The objective is ``d_T(dx) = sum_{k=1..T} d(s_hat_{t+k}, t)`` (``AttackProblem.objective``). The
CasADi objective is float64 and ``AttackProblem.value`` float32; on these rows they agree to a
relative 1e-4 (measured: below 1e-6).
"""

from __future__ import annotations

import numpy as np
import pytest

from cmba_opt.errors import CmbaError
from cmba_opt.formulations.problems import FixedVictimProblem, Target
from cmba_opt.solvers import get_solver
from cmba_opt.solvers.base import FAILED, REPAIRED
from cmba_opt.tasks import get_task

TASK = "HalfCheetah-2x3"
EPS, VICTIM, T = 0.2, 1, 3  # at eps 0.05 the saturated actors leave both backends at dx = 0: nothing to compare
CASADI = {"max_iter": 15}  # enough for both backends to move; about 1.5 s a row at T = 3
AGREE_RTOL = 1e-4


@pytest.fixture(scope="module")
def zoo():
    from cmba_opt.agents import load_agents
    from cmba_opt.dynamics import load_dynamics
    from cmba_opt.experiments.gap import sample_states

    task = get_task(TASK)
    team, dyn = load_agents("zoo", task), load_dynamics("zoo", task)
    obs, state = sample_states(task, team, 4, seed=1, episodes=1)
    return task, team, dyn, obs, state


def _problem(zoo, horizon: int = T) -> FixedVictimProblem:
    task, team, dyn, obs, state = zoo
    tgt = Target(task.target_indices, task.target_values, horizon=horizon)
    return FixedVictimProblem.build(task, team, dyn, obs, state, victims=(VICTIM,), eps=EPS, norm="inf", target=tgt)


@pytest.fixture(scope="module")
def solved(zoo):
    prob = _problem(zoo)
    cas = get_solver("casadi")
    return prob, cas, cas.solve(prob, **CASADI)


def test_casadi_horizon_answers_are_feasible_and_its_objective_is_problem_value(solved):
    """(a) CasADi at T = 3: feasible, never above the clean objective, and its float64 NLP
    objective is ``problem.value`` (float32) to a relative 1e-4, at the answer and at random points."""
    prob, cas, sol = solved
    assert not np.isin(sol.status, [FAILED, REPAIRED]).any()
    assert np.all(sol.violation <= 1e-9)
    assert np.allclose(sol.objective, prob.value(sol.dx))  # recomputed outside the solver
    assert np.all(sol.objective <= sol.objective_clean + 1e-9)
    rng = np.random.default_rng(0)
    cols = np.repeat(np.eye(prob.task.n_agents, dtype=bool)[[VICTIM]], prob.task.obs_dims, axis=1)
    for dx in (sol.dx, np.zeros_like(sol.dx), rng.uniform(-EPS, EPS, sol.dx.shape) * cols):
        ours = cas.nlp_objective(prob, dx, **CASADI)
        assert np.allclose(ours, prob.value(dx), rtol=AGREE_RTOL, atol=0)
    one = _problem((prob.task, prob.team, prob.objective.dynamics, prob.obs, prob.state), horizon=1)
    assert np.all(cas.nlp_objective(one, sol.dx, **CASADI) < cas.nlp_objective(prob, sol.dx, **CASADI))  # its own NLP


def test_casadi_and_pgd_reach_comparable_horizon_objectives(solved):
    """(b) On the same rows PGD (default preset) and CasADi lower d_T by similar amounts: CasADi's total
    decrease is at least 0.8 of PGD's (measured: 1.01), and it lowers every row PGD lowers by 1%."""
    from cmba_opt.solvers.presets import PRESETS

    prob, _, sol = solved
    ref = get_solver("pgd").solve(prob, **PRESETS["default"])
    f0 = sol.objective_clean
    dec_cas, dec_pgd = f0 - sol.objective, f0 - ref.objective
    assert dec_pgd.sum() > 0.01 * f0.sum()  # there is something to find
    assert dec_cas.sum() >= 0.8 * dec_pgd.sum()
    assert np.all(dec_cas[dec_pgd > 0.01 * f0] > 0)


def test_the_miqp_checker_refuses_a_horizon_with_its_reason(zoo):
    """(c) The MIQP checker is one-step (a linearisation of f_d(s, pi(o + dx))): T > 1 is refused
    with its own one-line reason; the attack and the sweep refuse miqp and exact, and take casadi."""
    from cmba_opt.attacks import make_attack

    task, team, dyn, *_ = zoo
    with pytest.raises(CmbaError, match="one-step targets only.*linearises the one-step model objective") as exc:
        get_solver("miqp").solve(_problem(zoo))
    assert "\n" not in str(exc.value) and "'pgd' or 'casadi'" in str(exc.value)
    with pytest.raises(CmbaError, match="pgd or casadi solver, got 'miqp'"):
        make_attack("cmba", task, eps=EPS, team=team, dynamics=dyn, solver="miqp", horizon=T)
    with pytest.raises(CmbaError, match="selection 'exact'.*one-step MIQP checker"):
        make_attack("cmba", task, eps=EPS, team=team, dynamics=dyn, solver="casadi", selection="exact", horizon=T)
    assert make_attack("cmba", task, eps=EPS, team=team, dynamics=dyn, solver="casadi", horizon=T).warm_start


def _spy(attack) -> list[tuple[np.ndarray | None, np.ndarray]]:
    """Record each solve's ``initial`` and answer."""
    calls, solve = [], attack.solver.solve

    def spy(problem, *, initial=None, **opts):
        sol = solve(problem, initial=initial, **opts)
        calls.append((None if initial is None else np.array(initial), sol.dx.copy()))
        return sol

    attack.solver.solve = spy
    return calls


def test_the_warm_start_hands_each_episode_its_previous_answer(zoo):
    """(d) T = 2, 2 episodes x 5 steps: from the second step on, each episode's previous answer is the
    extra (last) PGD start, zeros at the first step and after a reset; configs name the warm start
    only when it is on (T > 1 by default), so one-step cells keep their configs."""
    from cmba_opt.attacks.cmba import CMBAAttack
    from cmba_opt.evaluation import evaluate

    task, team, dyn, *_ = zoo
    kw = {"eps": EPS, "victims": (VICTIM,), "solver_options": "paper"}  # one sign start, 30 Adam steps
    atk = CMBAAttack(task, team, dyn, target=Target(task.target_indices, task.target_values, horizon=2), **kw)
    calls = _spy(atk)
    evaluate(task, team, atk, episodes=2, seed=0, max_steps=5)
    assert len(calls) == 5 and all(c[0].shape == (2, 2, task.obs_dim) for c in calls)  # (sign start + warm, B, D)
    assert not np.any(calls[0][0][-1])  # a new episode has no previous answer
    for (_, before), (initial, _) in zip(calls, calls[1:]):
        assert np.array_equal(initial[-1], before) and np.any(before)
    atk.reset(2, np.random.default_rng(0))
    calls.clear()
    atk.perturb(*zoo[3:], np.random.default_rng(0), episodes=np.array([0, 1, 2, 3]))  # a reset starts fresh
    atk.perturb(*zoo[3:], np.random.default_rng(0), episodes=np.array([1, 5, 2, 3]))  # episode 5 is new
    assert not np.any(calls[0][0][-1])
    assert np.array_equal(calls[1][0][-1][[0, 2, 3]], calls[0][1][[1, 2, 3]]) and not np.any(calls[1][0][-1][1])
    assert atk.config()["warm_start"] == "previous" and atk.config()["horizon"] == 2
    one = CMBAAttack(task, team, dyn, **kw)
    assert "warm_start" not in one.config() and not one.warm_start
    off = CMBAAttack(task, team, dyn, target=Target(task.target_indices, task.target_values, horizon=2),
                     warm_start=False, **kw)  # fmt: skip
    assert "warm_start" not in off.config() and off.batch_key() != atk.batch_key()
    calls = _spy(one)
    one.perturb(*zoo[3:], np.random.default_rng(0))
    assert calls[0][0].shape == (4, task.obs_dim)  # one-step: the one sign start, no extra


def test_casadi_warm_start_is_x0_where_it_beats_zero(zoo):
    """(d) casadi: the previous answer, projected onto this step's set, is ``x0`` where it scores below
    dx = 0, and a candidate answer there: the second solve of the same rows is no worse than the first."""
    from cmba_opt.attacks.cmba import CMBAAttack

    task, team, dyn, obs, state = zoo
    atk = CMBAAttack(task, team, dyn, eps=EPS, victims=(VICTIM,), solver="casadi", solver_options={"max_iter": 4},
                     target=Target(task.target_indices, task.target_values, horizon=2))  # fmt: skip
    calls = _spy(atk)
    atk.reset(2, np.random.default_rng(0))
    first = atk.perturb(obs[:2], state[:2], np.random.default_rng(0))
    second = atk.perturb(obs[:2], state[:2], np.random.default_rng(0))
    assert calls[0][0] is None  # nothing to start from
    prob = _problem((task, team, dyn, obs[:2], state[:2]), horizon=2)
    better = prob.value(first.dx) < prob.clean_value()
    assert better.any() and np.allclose(calls[1][0][better], first.dx[better]) and not np.any(calls[1][0][~better])
    assert np.all(second.objective <= first.objective + 1e-9)
