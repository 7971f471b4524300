"""MAD (Zhang et al. 2020) on the shipped team: feasible, at least as strong as its random starts,
never weaker than no perturbation, deterministic, and a real decrease of the team's return; its
objective, computed on the victims' actors alone, is the team's action change in their columns."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cmba_opt.agents import load_agents
from cmba_opt.attacks import make_attack
from cmba_opt.errors import CmbaError
from cmba_opt.evaluation import evaluate
from cmba_opt.experiments.gap import sample_states
from cmba_opt.tasks import get_task


def _deviation(attack, obs, st, dx) -> np.ndarray:
    """``D(dx)`` per row from the attack's own problem (the objective is ``-D``)."""
    problem = attack.problem(obs, st)
    return problem.objective.quantity(problem.value(dx))


@pytest.mark.parametrize("norm,eps", [("inf", 0.1), (2, 0.3), (1, 0.5)])
def test_mad_is_feasible_and_beats_its_starts(norm, eps):
    task = get_task("Ant-4x2")
    team = load_agents("zoo", task)
    obs, st = sample_states(task, team, 24, seed=0, episodes=1)
    attack = make_attack("mad", task, eps=eps, norm=norm, victims=(1, 2), team=team)
    step = attack.perturb(obs, st, np.random.default_rng(0))
    cset = attack.constraint_set(obs, step.victims)
    assert bool(cset.is_feasible(torch.as_tensor(step.dx)).all())
    dev = _deviation(attack, obs, st, step.dx)
    np.testing.assert_array_equal(dev, step.objective)
    # no start of the ascent, nor dx = 0, deviates more than the answer
    no_steps = make_attack("mad", task, eps=eps, norm=norm, victims=(1, 2), team=team, attack_options={"steps": 0})
    start = no_steps.perturb(obs, st, np.random.default_rng(0)).objective
    assert np.all(step.objective >= start) and np.all(step.objective >= 0)
    # the ascent adds to its starts (under l1 the family's starts include starts aimed in action space,
    # already strong: 1.37x on these states with mujoco 4.2.0's; linf and l2 gain far more)
    assert step.objective.mean() > 1.2 * start.mean()
    again = attack.perturb(obs, st, np.random.default_rng(0))
    np.testing.assert_array_equal(again.dx, step.dx)  # one path twice: exact


def test_mad_objective_is_the_change_of_the_teams_victim_columns():
    """MAD (and the critic attack) run only the victims' actors (Team.actions_of); D must be the change
    of those agents' columns of the whole team's joint action. Two paths: float32 tolerance."""
    task = get_task("Ant-4x2")
    team = load_agents("zoo", task)
    obs, st = sample_states(task, team, 16, seed=1, episodes=1)
    x = torch.as_tensor(obs, dtype=torch.float32)
    cols = [c for i in (2, 0) for c in range(task.act_slices[i].start, task.act_slices[i].stop)]
    with torch.no_grad():
        torch.testing.assert_close(team.actions_of(x, (2, 0)), team(x)[:, cols], rtol=1e-6, atol=1e-6)
    attack = make_attack("mad", task, eps=0.1, victims=(0, 2), team=team)
    dx = attack.perturb(obs, st, np.random.default_rng(3)).dx
    cols = [c for i in (0, 2) for c in range(task.act_slices[i].start, task.act_slices[i].stop)]
    with torch.no_grad():
        moved = team(torch.as_tensor(obs + dx, dtype=torch.float32))[:, cols] - team(x)[:, cols]
    want = moved.double().pow(2).sum(-1).numpy()
    assert want.min() > 0.1  # the search moved every row's victims
    np.testing.assert_allclose(_deviation(attack, obs, st, dx), want, rtol=1e-5)


def test_mad_takes_a_team_like_object():
    """A team that is not a Team (here Lin et al.'s adversary in agent 0's seat) runs whole and is
    sliced (cmba_opt.agents.team.actions_of): the victims' columns are its own. (The critic attack
    refuses such a team: its critic was fitted for the zoo team.)"""
    from cmba_opt.agents.adversary import AdversaryInSeat, load_adversary

    task = get_task("HalfCheetah-2x3")
    team = load_agents("zoo", task)
    seat = AdversaryInSeat(team, load_adversary("zoo", task))
    obs, st = sample_states(task, team, 8, seed=0, episodes=1)
    mad = make_attack("mad", task, eps=0.1, victims=(0,), team=seat)
    step = mad.perturb(obs, st, np.random.default_rng(0))
    dx = step.dx
    assert bool(mad.constraint_set(obs, step.victims).is_feasible(torch.as_tensor(dx)).all())
    with torch.no_grad():
        x, y = (torch.as_tensor(v, dtype=torch.float32) for v in (obs, obs + dx))
        cols = list(range(task.act_slices[0].start, task.act_slices[0].stop))
        want = (seat(y)[:, cols] - seat(x)[:, cols]).double().pow(2).sum(-1).numpy()
    np.testing.assert_allclose(_deviation(mad, obs, st, dx), want, rtol=1e-5)


def test_mad_lowers_the_return_more_than_uniform_noise():
    task = get_task("HalfCheetah-2x3")
    team = load_agents("zoo", task)
    res = {n: evaluate(task, team, make_attack(n, task, eps=0.1, victims=(0,), team=team), episodes=4, seed=0,
                       max_steps=100).returns for n in ("uniform", "mad")}  # fmt: skip
    assert res["mad"].mean() < res["uniform"].mean() - 30


def test_mad_bad_options():
    task = get_task("HalfCheetah-2x3")
    team = load_agents("zoo", task)
    with pytest.raises(CmbaError, match="mad has no option 'stepz'"):
        make_attack("mad", task, eps=0.1, team=team, attack_options={"stepz": 1})
    with pytest.raises(CmbaError, match="needs the team"):
        make_attack("mad", task, eps=0.1)


def test_an_objective_reused_across_problems_reads_each_problems_clean_actions():
    """The action deviation caches the clean actions of the problem it was last evaluated for; a
    reused objective must recompute them for the next problem (``D(0) = 0`` on every problem)."""
    from cmba_opt.formulations.objectives import ActionDeviation
    from cmba_opt.formulations.problems import FixedVictimProblem

    task = get_task("HalfCheetah-2x3")
    team = load_agents("zoo", task)
    obs, st = sample_states(task, team, 40, seed=2, episodes=1)
    objective = ActionDeviation((0,))
    for k in range(0, 40, 4):
        p = FixedVictimProblem.build(task, team, None, obs[k : k + 4], st[k : k + 4], eps=0.1, victims=(0,),
                                     objective=objective)  # fmt: skip
        assert np.all(p.clean_value() == 0.0)
        del p
