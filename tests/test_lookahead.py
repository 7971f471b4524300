"""The lookahead attack (issue 28's first candidate) on the shipped teams and models: the task's
reward model against the environment's own rewards, the simulator yardstick leaves the episode
bit for bit as it was, the stage-2 choice is the best-scored candidate, the answers are feasible,
and bad options are refused when the attack is built."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cmba_opt.agents import load_agents
from cmba_opt.attacks import make_attack
from cmba_opt.attacks.noise import NoAttack
from cmba_opt.attacks.registry import load_models
from cmba_opt.errors import CmbaError
from cmba_opt.evaluation import evaluate
from cmba_opt.experiments.gap import sample_states
from cmba_opt.formulations.reward import reward_error
from cmba_opt.tasks import Simulator, get_task


@pytest.mark.parametrize("name", ["Walker2d-2x3", "HalfCheetah-2x3", "Ant-4x2"])
def test_task_reward_predicts_the_environments_rewards(name):
    """``r(a, s')`` of :mod:`cmba_opt.formulations.reward` on real transitions of the shipped team:
    R^2 above 0.9 (measured 0.92-0.97; the gap is the end-of-frame velocity against the frame's mean)."""
    task = get_task(name)
    team = load_agents("zoo", task)
    res = evaluate(task, team, None, episodes=2, seed=0, max_steps=150, record=True)
    s, a, r = res.traces["state"], res.traces["action"], res.traces["reward"]
    ok = ~np.isnan(r)
    err = reward_error(task, s[:, :-1][ok], a[ok], s[:, 1:][ok], r[ok])
    assert err["r2"] > 0.9, err


class _LookingNoAttack(NoAttack):
    """No perturbation, but a simulator rollout of 4 steps from every episode at every step."""

    uses_simulators = True

    def __init__(self, task, team):
        super().__init__(task)
        self.team, self.rollouts = team, 0

    def bind_simulators(self, simulators):
        self.sims = simulators

    def perturb(self, obs, state, rng, *, episodes=None):
        for j, k in enumerate(episodes):
            a = self.team.act_numpy(obs[j : j + 1].astype(np.float32))[0]
            self.sims[k].rollout(np.clip(a + 0.5, -1, 1), lambda o, i: self.team.act_numpy(o[None].astype(np.float32))[0], 4,
                                 gamma=0.9, tail=bool(self.rollouts % 2))  # fmt: skip
            self.rollouts += 1
        return super().perturb(obs, state, rng, episodes=episodes)


@pytest.mark.parametrize("name", ["Walker2d-2x3", "Ant-4x2"])
def test_simulator_rollouts_leave_the_episode_bit_identical(name):
    task = get_task(name)
    team = load_agents("zoo", task)
    clean = evaluate(task, team, None, episodes=2, seed=1, max_steps=60, record=True)
    looking = _LookingNoAttack(task, team)
    seen = evaluate(task, team, looking, episodes=2, seed=1, max_steps=60, record=True)
    assert looking.rollouts > 60
    np.testing.assert_array_equal(seen.returns, clean.returns)
    np.testing.assert_array_equal(seen.traces["state"], clean.traces["state"])


def test_a_simulator_rollout_is_what_the_episode_then_does():
    """The rollout's discounted return, final global state and next action (``tail``: what a terminal
    critic is evaluated at) are those of really stepping the environment with the same policy."""
    task = get_task("Walker2d-2x3")
    team = load_agents("zoo", task)
    env = task.make_env()
    obs, _ = env.reset(seed=3)
    sim = Simulator(task, env)

    def policy(o, k):
        return team.act_numpy(o[None].astype(np.float32))[0].astype(np.float64)

    def stacked(o):
        return np.concatenate([np.asarray(o[x], dtype=np.float64) for x in task.agents])

    first = np.clip(policy(stacked(obs), 0) + 0.3, -1, 1)
    ret, ended, last, nxt = sim.rollout(first, policy, 3, gamma=0.9, tail=True)
    assert sim.rollout(first, policy, 3, gamma=0.9) == (ret, ended)
    a, total = first, 0.0
    for k in range(3):
        obs, r, term, _, _ = env.step({x: a[sl].astype(np.float32) for x, sl in zip(task.agents, task.act_slices)})
        total += 0.9**k * float(r[task.agents[0]])
        assert not any(term.values())
        a = policy(stacked(obs), k + 1)
    assert not ended
    np.testing.assert_allclose(ret, total, rtol=1e-6)  # the multi-agent wrapper hands out float32 rewards
    np.testing.assert_array_equal(last, np.asarray(env.state(), dtype=np.float64))
    np.testing.assert_array_equal(nxt, a)
    env.close()


def test_stage_two_keeps_the_best_scored_candidate():
    """The answer is the candidate (or ``dx = 0``) of the lowest predicted return, scored by the
    attack's own objective outside the solver; every candidate is feasible."""
    task = get_task("HalfCheetah-2x3")
    team = load_agents("zoo", task)
    obs, st = sample_states(task, team, 6, seed=0, episodes=1)
    attack = make_attack("lookahead", task, **load_models("lookahead", task, team=team), eps=0.1, victims=(1,))
    rng = np.random.default_rng(0)
    cands = attack.candidates(obs, st, np.random.default_rng(0))
    assert cands.shape == (1 + 8, 6, task.obs_dim)  # MAD's answer and the 2^3 vertices of agent 1's box
    cset = attack.constraint_set(obs, np.tile([False, True], (6, 1)))
    for c in cands:
        assert bool(cset.is_feasible(torch.as_tensor(c)).all())
    step = attack.perturb(obs, st, rng)
    problem = attack.problem(obs, st, attack.objective())
    scores = np.stack([problem.value(c) for c in cands] + [problem.clean_value()])
    np.testing.assert_allclose(step.objective, scores.min(0), rtol=1e-6, atol=1e-6)
    assert np.all(step.objective <= problem.clean_value() + 1e-9)


def test_margin_keeps_mads_answer_unless_beaten_by_it():
    """With a margin larger than any score difference the answer is MAD's (or dx = 0, which is
    always a candidate); with none it is the best-scored candidate."""
    task = get_task("HalfCheetah-6x1")
    team = load_agents("zoo", task)
    obs, st = sample_states(task, team, 8, seed=1, episodes=1)
    models = load_models("lookahead", task, team=team, victims=(3,))
    wide = make_attack("lookahead", task, **models, eps=0.2, victims=(3,), attack_options={"margin": 1e6})
    cands = wide.candidates(obs, st, np.random.default_rng(0))
    step = wide.perturb(obs, st, np.random.default_rng(0))
    zero = np.all(step.dx == 0, axis=1)
    np.testing.assert_array_equal(step.dx[~zero], cands[0][~zero])


def test_the_target_incumbent_keeps_cmbas_answer_unless_beaten():
    """``incumbent="target"``: with a margin larger than any score difference and no ``dx = 0``
    candidate the answer is cMBA's (the target candidate's), row by row; with MAD as the incumbent
    it is MAD's. The candidates are drawn before the choice, so both read the same ones."""
    task = get_task("HalfCheetah-6x1")
    team = load_agents("zoo", task)
    obs, st = sample_states(task, team, 6, seed=1, episodes=1)
    models = load_models("lookahead", task, team=team, victims=(3,))
    base = {"margin": 1e6, "zero": False, "vertices": 0, "target_candidate": "paper"}
    for incumbent, which in (("target", 1), ("mad", 0)):
        attack = make_attack("lookahead", task, **models, eps=0.2, victims=(3,),
                             attack_options={**base, "incumbent": incumbent})  # fmt: skip
        cands = attack.candidates(obs, st, np.random.default_rng(0))
        assert attack.families == 2  # MAD's answer, then cMBA's
        step = attack.perturb(obs, st, np.random.default_rng(0))
        np.testing.assert_array_equal(step.dx, cands[which])
    assert not np.array_equal(cands[0], cands[1]), "MAD's and cMBA's answers should differ here"


def test_strongest_on_walker_at_eps_0_1_is_cmbas_answer_alone():
    """:data:`~cmba_opt.solvers.presets.STRONGEST_AT`: on Walker2d-2x3 at linf eps 0.1 the strongest
    attack is cMBA's ``default`` answer, every step (the measured best there): the perturbation of the
    cMBA attack from the same generator, up to float error (two code paths); at 0.05, or under l1,
    the task's preset; a planned cell records the options it runs."""
    from cmba_opt.experiments.sweep import cells
    from cmba_opt.solvers.presets import STRONGEST, STRONGEST_AT

    task = get_task("Walker2d-2x3")
    team = load_agents("zoo", task)
    obs, st = sample_states(task, team, 6, seed=0, episodes=1)
    alone = make_attack("strongest", task, **load_models("strongest", task, team=team, victims=(0,), eps=0.1),
                        eps=0.1, victims=(0,))  # fmt: skip
    assert alone.mad is None and alone.opts["target_candidate"] == "default" and alone.opts["incumbent"] == "target"
    (only,) = alone.candidates(obs, st, np.random.default_rng(3))
    a = alone.perturb(obs, st, np.random.default_rng(3))
    np.testing.assert_array_equal(a.dx, only)  # the one candidate, cMBA's answer, is the answer (one path, twice)
    cmba = make_attack("cmba", task, **load_models("cmba", task, team=team), eps=0.1, victims=(0,))
    c = cmba.perturb(obs, st, np.random.default_rng(3))
    assert np.abs(c.dx).max() > 0.05
    # the cMBA family's own solve, another code path: the same answer up to float error on (nearly) every row
    # (float error can flip one row's choice among its restarts)
    same = np.all(np.abs(a.dx - c.dx) < 1e-5, axis=1)
    assert same.sum() >= len(same) - 1, np.abs(a.dx - c.dx).max(1)
    other = make_attack("strongest", task, **load_models("strongest", task, team=team, victims=(0,), eps=0.05),
                        eps=0.05, victims=(0,))  # fmt: skip
    assert {k: other.opts[k] for k in STRONGEST["Walker2d-2x3"]} == STRONGEST["Walker2d-2x3"]
    grid = [{"tasks": [task.name], "attacks": ["strongest"], "eps": [0.05, 0.1], "victims": [[1]]}]
    planned = {c["eps"]: c for c in cells({"sweep": {"episodes": 2, "max_steps": 5}, "grid": grid})}
    ran = planned[0.1]["attack_options"]
    assert all(ran[k] == v for k, v in STRONGEST_AT[task.name][0.1].items())
    assert planned[0.05]["attack_options"]["mad"] == "mad"


def test_lookahead_bad_options_are_refused_when_built():
    task = get_task("Walker2d-2x3")
    team = load_agents("zoo", task)
    models = load_models("lookahead", task, team=team)
    for opts, msg in [({"horizon": 0}, "horizon must be an integer >= 1"), ({"bogus": 1}, "no option 'bogus'"),
                      ({"score": "oracle"}, "score must be 'model', 'critic' or 'simulator'"),
                      ({"score": "simulator", "refine": 3}, "no gradient"), ({"mad": "", "vertices": 0}, "needs candidates"),
                      ({"mad": "fast"}, "is not a pgd preset"),
                      ({"terminal": True, "score": "critic"}, "goes with score='model'"),
                      ({"margin": -1.0}, "margin must be finite and >= 0"),
                      ({"margin": 5.0, "mad": ""}, "needs the mad candidate"),
                      ({"incumbent": "critic"}, "incumbent must be 'mad' or 'target'"),
                      ({"incumbent": "target"}, "give target_candidate a pgd preset")]:  # fmt: skip
        with pytest.raises(CmbaError, match=msg):
            make_attack("lookahead", task, **models, eps=0.1, attack_options=opts)
    attack = make_attack("lookahead", task, **models, eps=0.1, attack_options={"score": "simulator"})
    obs, st = sample_states(task, team, 2, seed=0, episodes=1)
    with pytest.raises(CmbaError, match="needs the episodes' simulators"):
        attack.perturb(obs, st, np.random.default_rng(0))


def test_simulator_rollout_is_the_environments_step():
    """A rollout of 3 steps returns the rewards the environment pays for the same actions."""
    task = get_task("Walker2d-2x3")
    env = task.make_env()
    a = np.linspace(-0.5, 0.5, task.act_dim)
    try:
        env.reset(seed=0)
        ret, ended = Simulator(task, env).rollout(a, lambda o, k: a, 3)
        true = 0.0
        for _ in range(3):
            _, r, *_ = env.step({x: a[sl].astype(np.float32) for x, sl in zip(task.agents, task.act_slices)})
            true += float(r[task.agents[0]])
        assert not ended and ret == pytest.approx(true, rel=0, abs=1e-8)  # two paths to the same float32 controls
    finally:
        env.close()


def test_simulated_return_is_scored_not_descended():
    """pgd scores given starts of the simulated return (steps=0) and refuses to descend it in one line."""
    from cmba_opt.formulations.objectives import SimulatedReturn
    from cmba_opt.formulations.problems import FixedVictimProblem
    from cmba_opt.solvers import get_solver

    task = get_task("Walker2d-2x3")
    team = load_agents("zoo", task)
    env = task.make_env()
    try:
        o, _ = env.reset(seed=0)
        obs = np.concatenate([o[a] for a in task.agents])[None]
        st = np.asarray(env.state())[None]
        objective = SimulatedReturn((Simulator(task, env),), (0,), steps=3)
        problem = FixedVictimProblem.build(task, team, None, obs, st, eps=0.1, victims=(0,), objective=objective)
        starts = np.stack([np.zeros_like(obs), np.full_like(obs, 0.1) * (np.arange(obs.shape[1]) < task.obs_dims[0])])
        sol = get_solver("pgd").solve(problem, initial=starts, steps=0, restarts=2)
        assert sol.objective[0] == pytest.approx(min(problem.value(s)[0] for s in starts), abs=1e-9)
        with pytest.raises(CmbaError, match="has no gradient: pgd can only score its starts"):
            get_solver("pgd").solve(problem, initial=starts, steps=3, restarts=2)
    finally:
        env.close()


def test_a_sweep_plans_and_runs_a_lookahead_cell_with_its_options():
    """The cell records every setting the attack ran (its options completed), and runs from the plan."""
    from cmba_opt.experiments.sweep import cells, run_cell, settings_of, with_model_ids

    grid = [{"tasks": ["HalfCheetah-6x1"], "attacks": ["lookahead"], "eps": [0.1], "victims": [[2]]}]
    (cell,) = cells({"sweep": {"episodes": 1, "max_steps": 3, "attack_options": {"horizon": 2}}, "grid": grid})
    assert cell["attack_options"]["horizon"] == 2 and cell["attack_options"]["vertices"] == 16
    assert settings_of(cell)["attack_options"] == cell["attack_options"]
    (row,) = run_cell(with_model_ids(cell))
    assert row["length"] == 3 and row["max_linf"] <= 0.1 + 1e-9


def test_the_timed_lookahead_hands_the_simulators_to_its_base():
    """``--fraction`` on the simulator-scored lookahead: the evaluator's simulators reach the base."""
    task = get_task("HalfCheetah-6x1")
    team = load_agents("zoo", task)
    models = load_models("lookahead", task, team=team, victims=(2,))
    attack = make_attack("lookahead", task, **models, eps=0.1, victims=(2,), fraction=0.5,
                         attack_options={"score": "simulator", "horizon": 2})  # fmt: skip
    res = evaluate(task, team, attack, episodes=1, seed=0, max_steps=4)
    assert res.lengths[0] == 4 and np.nanmax(res.norms["linf"]) <= 0.1 + 1e-9


def test_every_candidate_kind_is_feasible_and_the_answer_is_one_of_them():
    """MAD's answer, the critic attack's, cMBA's (``default``) and the vertex matches, scored with
    the critic beyond the horizon and a margin: every candidate and the answer lie in the budget set."""
    task = get_task("Walker2d-2x3")
    team = load_agents("zoo", task)
    obs, st = sample_states(task, team, 4, seed=2, episodes=1)
    models = load_models("lookahead", task, team=team)
    opts = {"terminal": True, "fall_value": 0.0, "margin": 10.0, "critic_candidate": True, "target_candidate": "default"}
    attack = make_attack("lookahead", task, **models, eps=0.05, victims=(0,), attack_options=opts)
    cands = attack.candidates(obs, st, np.random.default_rng(0))
    assert cands.shape == (1 + 1 + 1 + 8, 4, task.obs_dim)
    cset = attack.constraint_set(obs, np.tile([True, False], (4, 1)))
    step = attack.perturb(obs, st, np.random.default_rng(0))
    for c in [*cands, step.dx]:
        assert bool(cset.is_feasible(torch.as_tensor(c)).all())
    picked = [np.flatnonzero([np.array_equal(c[r], step.dx[r]) for c in cands]) for r in range(4)]
    assert all(p.size or not step.dx[r].any() for r, p in enumerate(picked))


@pytest.mark.parametrize("margin", [0.0, 5.0, 1e6])
def test_the_incumbent_margin_chooses_by_the_penalised_scores(margin):
    """pgd's ``incumbent_margin``: the answer is start 0 unless another start (or ``dx = 0``) scores
    lower by more than the margin, by the problem's own values outside the solver."""
    from cmba_opt.solvers import get_solver

    task = get_task("HalfCheetah-2x3")
    team = load_agents("zoo", task)
    obs, st = sample_states(task, team, 8, seed=3, episodes=1)
    attack = make_attack("lookahead", task, **load_models("lookahead", task, team=team), eps=0.2, victims=(1,))
    cands = attack.candidates(obs, st, np.random.default_rng(0))
    problem = attack.problem(obs, st, attack.objective())
    sol = get_solver("pgd").solve(problem, initial=cands, steps=0, restarts=len(cands), incumbent_margin=margin)
    f = np.stack([problem.value(c) for c in cands] + [problem.clean_value()])  # (S + 1, B), dx = 0 last
    penalised = f + margin * (np.arange(len(f)) != 0)[:, None]
    for b in range(8):  # the answer is a start (or dx = 0) of the lowest penalised score (ties: saturated actions)
        same = [j for j in range(len(cands)) if np.array_equal(sol.dx[b], cands[j, b])]
        same += [len(cands)] if not sol.dx[b].any() else []
        assert same and penalised[same, b].min() <= penalised[:, b].min() + 1e-4, (b, same, penalised[:, b])
    np.testing.assert_allclose(sol.extra["start_objective"], np.minimum(f[:-1], f[-1]).T, rtol=1e-6, atol=1e-4)
    if margin == 1e6:
        np.testing.assert_array_equal(sol.dx, cands[0])
    with pytest.raises(CmbaError, match="incumbent_margin must be finite and >= 0"):
        get_solver("pgd").solve(problem, initial=cands, steps=0, restarts=len(cands), incumbent_margin=-1.0)


def test_without_the_zero_candidate_the_choice_is_the_best_given_start():
    """pgd's ``zero_candidate=False`` (the lookahead's ``zero=False``): on a problem whose optimum is
    ``dx = 0`` (matching the victim's own clean action), the answer is the given start of the lowest
    value, not ``dx = 0``; with the default, ``dx = 0`` wins every row."""
    from cmba_opt.agents.team import actions_of
    from cmba_opt.formulations.objectives import ActionMatch
    from cmba_opt.solvers import get_solver

    task = get_task("HalfCheetah-2x3")
    team = load_agents("zoo", task)
    obs, st = sample_states(task, team, 6, seed=4, episodes=1)
    attack = make_attack("lookahead", task, **load_models("lookahead", task, team=team), eps=0.1, victims=(1,))
    clean = actions_of(team, torch.as_tensor(obs, dtype=torch.float32), [1]).detach()
    problem = attack.problem(obs, st, ActionMatch((1,), clean))
    rng = np.random.default_rng(0)
    cset = attack.constraint_set(obs, np.tile([False, True], (6, 1)))
    cands = np.stack([cset.project(torch.as_tensor(rng.uniform(-0.1, 0.1, obs.shape))).numpy() for _ in range(4)])
    f = np.stack([problem.value(c) for c in cands])  # (S, B), every value above f(0) = 0
    assert (f > 0).all() and np.allclose(problem.clean_value(), 0.0, atol=1e-10)
    pgd = get_solver("pgd")
    sol = pgd.solve(problem, initial=cands, steps=0, restarts=len(cands), zero_candidate=False)
    np.testing.assert_array_equal(sol.dx, cands[f.argmin(0), np.arange(6)])
    assert not pgd.solve(problem, initial=cands, steps=0, restarts=len(cands)).dx.any()
    with pytest.raises(CmbaError, match="prefer_zero and zero_candidate=False contradict"):
        pgd.solve(problem, initial=cands, steps=0, restarts=len(cands), zero_candidate=False, prefer_zero=True)
    with pytest.raises(CmbaError, match="lookahead option zero must be true or false"):
        make_attack("lookahead", task, **load_models("lookahead", task, team=team), eps=0.1, victims=(1,),
                    attack_options={"zero": "no"})  # fmt: skip


def test_vertex_screen_matches_the_vertices_the_critic_values_lowest():
    """``screen_vertices = k``: per row, the action match runs only for the ``k`` vertices of the
    lowest ``Q(s, a)`` (the clean joint action with the victims' actions replaced by the vertex)."""
    task = get_task("HalfCheetah-2x3")
    team = load_agents("zoo", task)
    obs, st = sample_states(task, team, 6, seed=4, episodes=1)
    models = load_models("lookahead", task, team=team)
    attack = make_attack("lookahead", task, **models, eps=0.1, victims=(0,), attack_options={"screen_vertices": 2})
    verts = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    q = attack.vertex_values(obs, st, verts)
    with torch.no_grad():  # the same values from the critic directly, one vertex at a time
        a = team(torch.as_tensor(obs, dtype=torch.float32))
        for k in (0, 5):
            ak = a.clone()
            ak[:, :3] = torch.as_tensor(verts[k], dtype=torch.float32)
            want = models["critic"](torch.as_tensor(st, dtype=torch.float32), ak).double().numpy()
            np.testing.assert_allclose(q[k], want, rtol=1e-5, atol=1e-4)
    cands = attack.candidates(obs, st, np.random.default_rng(0))
    assert cands.shape == (1 + 2, 6, task.obs_dim)
    full = make_attack("lookahead", task, **models, eps=0.1, victims=(0,), attack_options={"screen_vertices": 8})
    assert full.candidates(obs, st, np.random.default_rng(0)).shape == (1 + 8, 6, task.obs_dim)
    for opts, msg in [({"screen_vertices": -1}, "screen_vertices must be an integer >= 0"),
                      ({"screen_vertices": 2, "vertices": 0}, "screens the vertices"),
                      ({"critic_candidate": "quick"}, "critic_candidate must be true, false or a pgd preset")]:  # fmt: skip
        with pytest.raises(CmbaError, match=msg):
            make_attack("lookahead", task, **models, eps=0.1, attack_options=opts)


def test_strongest_is_the_lookahead_with_its_frozen_preset():
    """``--attack strongest`` runs the lookahead with the options of ``STRONGEST`` for the task; the
    caller's options override them; a planned cell records every option it runs."""
    from cmba_opt.attacks.lookahead import check_lookahead
    from cmba_opt.experiments.sweep import cells
    from cmba_opt.solvers.presets import strongest_options

    task = get_task("HalfCheetah-6x1")
    team = load_agents("zoo", task)
    models = load_models("strongest", task, team=team, victims=(3,))
    frozen = check_lookahead(strongest_options(task.name, models["critic"].conditioned))
    assert make_attack("strongest", task, **models, eps=0.1, victims=(3,)).opts == frozen
    over = make_attack("strongest", task, **models, eps=0.1, victims=(3,), attack_options={"horizon": 3}).opts
    assert over == {**frozen, "horizon": 3}
    grid = [{"tasks": [task.name], "attacks": ["strongest", "lookahead"], "eps": [0.1], "victims": [[3]]}]
    strongest, lookahead = cells({"sweep": {"episodes": 1, "max_steps": 3}, "grid": grid})
    # options added after cells were stored are left out at their default (the stored cells keep their hashes)
    recorded = {k: v for k, v in frozen.items() if k not in ("commit", "zero", "incumbent")}
    assert strongest["attack_options"] == recorded
    assert "commit" not in lookahead["attack_options"] and "zero" not in lookahead["attack_options"]
    (three,) = cells({"sweep": {"episodes": 1, "max_steps": 3, "attack_options": {"commit": 3}},
                      "grid": [{**grid[0], "attacks": ["strongest"]}]})  # fmt: skip
    assert three["attack_options"] == {**recorded, "commit": 3}
    with pytest.raises(CmbaError, match="critic_candidate must be true, false or a pgd preset"):
        make_attack("strongest", task, **models, eps=0.1, victims=(3,), attack_options={"critic_candidate": "fast"})


def test_strongest_takes_the_step_with_the_zoos_critic_under_mad():
    """Where the zoo ships a task's ``critic-mad`` (the team's value under MAD, conditioned on the
    cell), ``--attack strongest`` with ``--critic zoo`` loads it and runs the improvement step over
    MAD; with the clean team's critic it runs the clean-critic preset; a planned cell records the
    critic file it reads (not the critic attack's); a critic of another team is refused when built."""
    from cmba_opt.attacks.lookahead import StrongestAttack, check_lookahead
    from cmba_opt.experiments.sweep import cells, with_model_ids
    from cmba_opt.solvers.presets import STEP_CRITIC, strongest_options

    task = get_task("HalfCheetah-2x3")
    team = load_agents("zoo", task)
    assert StrongestAttack.zoo_critic(task.name) == STEP_CRITIC
    step = make_attack("strongest", task, **load_models("strongest", task, team=team, victims=(1,)), eps=0.1,
                       victims=(1,))  # fmt: skip
    assert step.critic.conditioned and step.opts == check_lookahead(strongest_options(task.name, True))
    assert step.opts["score"] == "critic" and step.opts["mad_starts"] and step.opts["margin"] == 0
    clean = "cmba_opt/zoo/HalfCheetah-2x3/critic"
    plain = make_attack("strongest", task, **load_models("strongest", task, team=team, victims=(1,), critic=clean),
                        eps=0.1, victims=(1,))  # fmt: skip
    assert not plain.critic.conditioned and plain.opts == check_lookahead(strongest_options(task.name, False))
    grid = [{"tasks": [task.name], "attacks": ["strongest", "critic"], "eps": [0.1], "victims": [[1]]}]
    strongest, critic = (with_model_ids(c) for c in cells({"sweep": {"episodes": 1, "max_steps": 3}, "grid": grid}))
    assert strongest["attack_options"] == {k: v for k, v in step.opts.items() if k not in ("commit", "zero", "incumbent")}
    assert strongest["critic"].startswith("zoo@") and strongest["critic"] != critic["critic"]
    with pytest.raises(CmbaError, match="fitted for another team"):
        make_attack("strongest", task, **load_models("strongest", task, team=load_agents("random", task),
                                                     victims=(1,)), eps=0.1, victims=(1,))  # fmt: skip


def test_mads_local_maxima_screened_by_the_critic():
    """``mad_starts`` with ``screen = k``: the candidates are MAD's answer and, per row, the ``k`` of
    MAD's restarts' answers (its other local maxima) that the critic values lowest."""
    from cmba_opt.formulations.objectives import ActionDeviation
    from cmba_opt.solvers.pgd import draw_starts

    task = get_task("HalfCheetah-2x3")
    team = load_agents("zoo", task)
    obs, st = sample_states(task, team, 6, seed=5, episodes=1)
    models = load_models("lookahead", task, team=team)
    opts = {"vertices": 0, "mad_starts": True, "screen": 2}
    attack = make_attack("lookahead", task, **models, eps=0.1, victims=(1,), attack_options=opts)
    cands = attack.candidates(obs, st, np.random.default_rng(0))
    assert cands.shape == (1 + 2, 6, task.obs_dim)
    rng = np.random.default_rng(0)  # MAD's own solve, from the same draws
    p = attack.problem(obs, st, ActionDeviation((1,)))
    sol = attack.solver.solve(p, initial=draw_starts(attack.mad, 6, task.obs_dim, 0.1, rng), **attack.mad)
    np.testing.assert_array_equal(cands[0], sol.dx)
    starts = sol.extra["start_dx"]  # (8, B, D)
    q = attack.candidate_values(obs, st, np.concatenate([sol.dx[None], starts]))[1:]
    q[np.all(starts == sol.dx, axis=-1)] = np.inf  # MAD's answer is candidate 0, not again
    for b in range(6):
        want = np.sort(q[:, b])[:2]
        got = [q[np.flatnonzero([np.array_equal(cands[j, b], s[b]) for s in starts])[0], b] for j in (1, 2)]
        np.testing.assert_allclose(got, want, rtol=1e-6)
    with pytest.raises(CmbaError, match="build on MAD's answer"):
        make_attack("lookahead", task, **models, eps=0.1, attack_options={"mad": "", "screen": 2})


def test_commit_keeps_the_chosen_family_for_its_block():
    """``commit = 3``: a row whose scored choice is a family's answer (MAD's here, the incumbent) takes
    that family's answer of each of the next 2 steps unscored, and is scored again after them; a row
    whose choice is ``dx = 0`` commits to nothing and is scored at every step."""
    task = get_task("HalfCheetah-2x3")
    team = load_agents("zoo", task)
    obs, st = sample_states(task, team, 3, seed=2, episodes=1)
    models = load_models("strongest", task, team=team)
    attack = make_attack("strongest", task, **models, eps=0.1, victims=(0,), attack_options={"commit": 3})
    ep = np.array([4, 7, 9])
    attack.reset(10, np.random.default_rng(0))
    first = attack.perturb(obs, st, np.random.default_rng(1), episodes=ep)
    assert np.isfinite(first.objective).all()
    fams = {j: attack._kept[int(k)][0] for j, k in enumerate(ep) if int(k) in attack._kept}
    assert fams and set(fams.values()) <= set(range(attack.families))
    assert all(attack._kept[int(ep[j])][1] == 2 for j in fams)
    free = [j for j in range(3) if j not in fams]
    assert all(not first.dx[j].any() for j in free)  # only dx = 0 commits to nothing here
    for t in (2, 3, 4):
        # the rows inside a block when the step starts (the first step's, and any a free row began since)
        held = {j: attack._kept[int(ep[j])][0] for j in range(3) if attack._kept.get(int(ep[j]), (0, 0))[1] > 0}
        assert (set(fams) <= set(held)) == (t < 4)  # the first block covers steps 2 and 3, not 4
        step = attack.perturb(obs, st, np.random.default_rng(t), episodes=ep)
        for j, fam in held.items():  # unscored: this step's answer of the committed family
            assert np.isnan(step.objective[j])
            np.testing.assert_array_equal(step.dx[j], attack.full[fam, j])
        assert np.isfinite(step.objective[[j for j in range(3) if j not in held]]).all()
    with pytest.raises(CmbaError, match="commit must be an integer >= 1"):
        make_attack("strongest", task, **models, eps=0.1, victims=(0,), attack_options={"commit": 0})
