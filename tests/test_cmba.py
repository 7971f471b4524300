"""cMBA in the evaluator with every victim-selection strategy and backend, and the gap command."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cmba_opt.agents import Team
from cmba_opt.attacks import make_attack
from cmba_opt.cli import main
from cmba_opt.dynamics import DynamicsModel
from cmba_opt.errors import CmbaError
from cmba_opt.evaluation import evaluate
from cmba_opt.experiments.gap import run_gap
from cmba_opt.solvers.presets import pgd_options
from cmba_opt.tasks import get_task


def small_models(task, seed=0):
    team = Team.random(task, seed=seed)
    torch.manual_seed(seed)
    dyn = DynamicsModel.for_task(task, hidden=(64, 64))
    dyn.requires_grad_(False)
    return team, dyn


@pytest.mark.parametrize("selection", ["fixed", "random", "greedy", "learned", "exact"])
@pytest.mark.parametrize("norm,eps", [("inf", 0.1), (1, 0.5)])
def test_every_selection_is_feasible_and_lowers_the_objective(selection, norm, eps):
    task = get_task("HalfCheetah-6x1")
    team, dyn = small_models(task)
    attack = make_attack("cmba", task, eps=eps, norm=norm, victims=(2,), team=team, dynamics=dyn, selection=selection,
                         n_victims=2 if selection != "fixed" else None, solver_options={"steps": 10})  # fmt: skip
    res = evaluate(task, team, attack, episodes=2, seed=0, max_steps=8)
    assert np.nanmax(res.budget_violation) <= 1e-9 and np.nanmax(res.box_violation) <= 1e-9
    assert np.nanmax(res.norms[{"inf": "linf", 1: "l1"}[norm]]) <= eps * (1 + 1e-9)
    perturbed = np.nan_to_num(res.agent_norms["linf"]) > 0  # (E, T, n)
    if selection == "fixed":
        assert not perturbed[..., [0, 1, 3, 4, 5]].any() and perturbed[..., 2].any()
    else:
        assert perturbed.sum(-1).max() <= 2  # never more than n_a victims in a step
    obj, clean = res.objective, res.solver_stats["objective_clean"]
    ok = np.isfinite(obj)
    assert np.all(obj[ok] <= clean[ok] + 1e-5 * np.abs(clean[ok]))  # the best iterate is never worse than dx = 0
    assert np.nanmean(obj) < np.nanmean(clean)


def test_cmba_is_deterministic_and_runs_on_casadi():
    task = get_task("Walker2d-2x3")
    team, dyn = small_models(task, seed=1)

    def run(solver):
        a = make_attack("cmba", task, eps=0.1, victims=(0,), team=team, dynamics=dyn, solver=solver)
        return evaluate(task, team, a, episodes=2, seed=3, max_steps=6)

    r1, r2 = run("pgd"), run("pgd")
    s1, s2 = r1.summary(), r2.summary()
    s1.pop("mean_solver_ms"), s2.pop("mean_solver_ms")  # wall time is the one thing that may differ
    assert s1 == s2
    np.testing.assert_array_equal(r1.objective, r2.objective)
    rc = run("casadi")
    assert np.nanmax(rc.budget_violation) <= 1e-9 and np.nanmean(rc.objective) < np.nanmean(rc.solver_stats["objective_clean"])


def test_learned_selection_keeps_theta_within_an_episode_only():
    task = get_task("Ant-4x2")
    team, dyn = small_models(task)
    a = make_attack("cmba", task, eps=0.1, team=team, dynamics=dyn, selection="learned", n_victims=1,
                    solver_options={"steps": 3})  # fmt: skip
    rng = np.random.default_rng(0)
    a.reset(2, rng)
    first = {k: v.clone() for k, v in a._theta.items()}
    env = task.make_env()
    o, _ = env.reset(seed=0)
    obs = np.stack([np.concatenate([o[x] for x in task.agents])] * 2)
    st = np.stack([env.state()] * 2)
    a.perturb(obs, st, rng, episodes=np.array([0, 1]))
    assert any(not torch.equal(first[k], a._theta[k]) for k in first)  # theta moved and was kept
    a.reset(2, rng)
    assert any(not torch.equal(first[k], a._theta[k]) for k in first)  # a new episode gets a fresh theta


def test_bad_cmba_input():
    task = get_task("Ant-4x2")
    team, dyn = small_models(task)
    with pytest.raises(CmbaError, match="selection"):
        make_attack("cmba", task, eps=0.1, team=team, dynamics=dyn, selection="smart")
    with pytest.raises(CmbaError, match="pgd solver only"):
        make_attack("cmba", task, eps=0.1, team=team, dynamics=dyn, selection="learned", solver="casadi")
    with pytest.raises(CmbaError, match="n_victims"):
        make_attack("cmba", task, eps=0.1, team=team, dynamics=dyn, selection="greedy", n_victims=5)
    with pytest.raises(CmbaError, match="dynamics"):
        make_attack("cmba", task, eps=0.1)


def test_gap_reports_every_backend_and_the_exact_set():
    task = get_task("Ant-4x2")
    team, dyn = small_models(task)
    out = run_gap(task, team, dyn, states=4, eps=0.1, norm="inf", victims="choose:1",
                  options={"pgd": {"steps": 10}, "casadi": {"max_iter": 15}, "reference": {"restarts": 8, "steps": 20}})  # fmt: skip
    assert set(out["backends"]) == {"pgd", "pgd:paper", "casadi", "miqp"}
    # the JSON names the preset each pgd entry ran: on Ant-4x2 (linf) the default is default-target
    assert out["backends"]["pgd"]["preset"] == "default-target" and out["backends"]["pgd:paper"]["preset"] == "paper"
    # and the options it meant then (with the caller's overrides), so a kept JSON stays readable
    want = {k: v for k, v in pgd_options({"preset": "default-target", "steps": 10}).items() if k != "theta"}
    assert out["backends"]["pgd"]["options"] == want
    json.dumps(out)
    ref = out["reference"]
    # the reference starts from every backend's answer (and Algorithm 3's), so no backend beats it
    assert ref["starts_from_backends"] == 5 and ref["starts"] == 8 and ref["steps"] == 20
    # up to float32 rounding: a backend's answer and the reference's are scored on different paths (a fresh
    # environment measured 0.9999963; the same checkout passed with exactly 1.0 elsewhere)
    assert ref["share_of_reference"] == pytest.approx(1.0, abs=1e-5) and ref["best_of_all"] == pytest.approx(1.0, abs=1e-5)
    for b in out["backends"].values():
        assert b["max_gap"] >= 0 and b["max_violation"] <= 1e-9
        assert b["share_of_reference"] <= 1.0 + 1e-12 and b["ms_per_row"] > 0
    assert len(out["exact"]["first_rows"][0]["set"]) == 1 and "greedy=exact" in out["set_agreement"]


def test_evaluate_cli_with_a_dynamics_checkpoint(tmp_path, capsys):
    task = get_task("HalfCheetah-2x3")
    team, dyn = small_models(task)
    team.save(tmp_path / "team")
    dyn.save(tmp_path / "dyn")
    args = ["evaluate", "--task", "HalfCheetah-2x3", "--agents", str(tmp_path / "team"), "--attack", "cmba",
            "--dynamics", str(tmp_path / "dyn"), "--eps", "0.05", "--episodes", "1", "--max-steps", "5", "--json",
            "--no-progress", "--solver-options", '{"steps": 5}']  # fmt: skip
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["attack"] == "cmba" and out["max_linf"] <= 0.05 and out["solver"] == "pgd"
    assert main([*args[:-2], "--solver-options", '{"stepz": 5}']) == 2
    assert "has no option 'stepz'" in capsys.readouterr().err


def test_best_fixed_picks_the_set_with_the_lowest_mean_return():
    from cmba_opt.experiments.variants import best_fixed

    task = get_task("HalfCheetah-2x3")
    team, dyn = small_models(task)
    best, results = best_fixed(task, team, dyn, eps=0.2, episodes=2, max_steps=10, solver_options={"steps": 3})
    assert set(results) == {(0,), (1,)}
    assert results[best].mean_return == min(r.mean_return for r in results.values())


def test_cmba_cells_share_one_solve_per_step_and_keep_their_own_budgets(monkeypatch):
    """Cross-cell batching: one PGD solve per timestep for all cells, each with its eps and victims."""
    from cmba_opt.attacks.cmba import CMBAAttack
    from cmba_opt.evaluation import evaluate_many

    task = get_task("HalfCheetah-6x1")
    team, dyn = small_models(task)
    cfg = [(0.05, (0,)), (0.2, (3,)), (0.1, (0, 5))]
    calls = []
    original = CMBAAttack.perturb_group.__func__

    def counting(cls, items):
        calls.append(sum(it[1].shape[0] for it in items))
        return original(cls, items)

    monkeypatch.setattr(CMBAAttack, "perturb_group", classmethod(counting))

    def attacks():
        return [make_attack("cmba", task, eps=e, victims=v, team=team, dynamics=dyn) for e, v in cfg]

    many = evaluate_many(task, team, attacks(), episodes=2, seeds=0, max_steps=6)
    assert calls == [6] * 6  # 3 cells x 2 episodes in one batch, every step
    for (e, v), res in zip(cfg, many):
        assert np.nanmax(res.norms["linf"]) <= e * (1 + 1e-9) and np.nanmax(res.budget_violation) <= 1e-9
        others = [i for i in range(task.n_agents) if i not in v]
        assert np.nanmax(res.agent_norms["linf"][..., others]) == 0.0
        assert np.nanmax(res.norms["linf"]) > 0.5 * e
    # at the first step every cell sees exactly its solo states: the batched answer is the solo answer
    for (e, v), res in zip(cfg, many):
        alone = evaluate(task, team, make_attack("cmba", task, eps=e, victims=v, team=team, dynamics=dyn),
                         episodes=2, seed=0, max_steps=1)  # fmt: skip
        np.testing.assert_allclose(alone.objective[:, 0], res.objective[:, 0], rtol=1e-4, atol=1e-6)


def test_greedy_cells_batch_together_and_each_perturbs_one_agent():
    from cmba_opt.evaluation import evaluate_many

    task = get_task("HalfCheetah-6x1")
    team, dyn = small_models(task)
    attacks = [make_attack("cmba", task, eps=e, team=team, dynamics=dyn, selection="greedy", n_victims=1,
                           solver_options={"steps": 5}) for e in (0.05, 0.2)]  # fmt: skip
    assert attacks[0].batch_key() == attacks[1].batch_key() is not None
    for e, res in zip((0.05, 0.2), evaluate_many(task, team, attacks, episodes=2, seeds=1, max_steps=4)):
        assert np.nanmax(res.norms["linf"]) <= e * (1 + 1e-9) and np.nanmax(res.budget_violation) <= 1e-9
        touched = (np.nan_to_num(res.agent_norms["linf"]) > 0).sum(-1)
        assert touched.max() <= 1 and touched.max() == 1


def test_learned_cells_batch_together_and_keep_their_own_theta():
    """Algorithm 3 in one batch across cells: each cell's theta rows stay its own."""
    from cmba_opt.evaluation import evaluate_many

    task = get_task("HalfCheetah-6x1")
    team, dyn = small_models(task)

    def attacks():
        return [make_attack("cmba", task, eps=e, team=team, dynamics=dyn, selection="learned", n_victims=1,
                            solver_options={"steps": 3}) for e in (0.05, 0.2)]  # fmt: skip

    grouped = attacks()
    assert grouped[0].batch_key() == grouped[1].batch_key() is not None
    many = evaluate_many(task, team, grouped, episodes=2, seeds=0, max_steps=3)
    for e, res, a in zip((0.05, 0.2), many, grouped):
        assert np.nanmax(res.norms["linf"]) <= e * (1 + 1e-9) and np.nanmax(res.budget_violation) <= 1e-9
        assert ((np.nan_to_num(res.agent_norms["linf"]) > 0).sum(-1)).max() <= 1
        assert next(iter(a._theta.values())).shape[0] == 2  # its own two episodes' networks
    alone = evaluate(task, team, attacks()[1], episodes=2, seed=0, max_steps=3)
    # same start, same theta; only float differences of the batched products, which Adam's normalised
    # steps on theta can amplify, separate the two answers
    np.testing.assert_allclose(alone.objective[:, 0], many[1].objective[:, 0], rtol=5e-2, atol=1e-6)


def test_a_user_target_is_parsed_checked_and_minimised():
    """``--target``: indices or layout names; the attack then minimises the distance to that target."""
    from cmba_opt.formulations.problems import FixedVictimProblem, Target

    task = get_task("HalfCheetah-2x3")
    assert Target.parse("paper", task) == Target.paper(task)
    t = Target.parse("torso_angle=3.14, 8=-1", task)
    assert (t.indices, t.values) == ((1, 8), (3.14, -1.0))
    assert Target.parse(t.describe(), task) == t
    pi = Target.parse("1=3.14159265358979", task)
    assert pi.values == (3.14159265358979,) and Target.parse(pi.describe(), task) == pi  # exact, not %g
    for bad, msg in [("height=0", "neither a state index nor a named quantity"), ("1", "not KEY=VALUE"),
                     ("1=x", "not a number"), ("99=0", "outside the 17-dim state"), ("", "empty"),
                     ("1=0,torso_angle=1", "index 1 twice"), ("1=inf", "finite"), ("-1=0", "negative"),
                     ("\u00b2=0", "neither a state index")]:  # fmt: skip
        with pytest.raises(CmbaError, match=msg):
            Target.parse(bad, task)
    team, dyn = small_models(task)
    with pytest.raises(CmbaError, match="options of the cmba attack"):
        make_attack("uniform", task, eps=0.1, target="1=0")
    with pytest.raises(CmbaError, match="empty"):
        make_attack("cmba", task, eps=0.1, team=team, dynamics=dyn, target="")
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(8, task.obs_dim)) * 0.1
    state = rng.normal(size=(8, task.state_dim)) * 0.1
    atk = make_attack("cmba", task, eps=0.2, team=team, dynamics=dyn, target="torso_angle=3.14")
    assert atk.config()["target"] == {"1": 3.14}
    step = atk.perturb(obs, state, np.random.default_rng(1))
    prob = FixedVictimProblem.build(task, team, dyn, obs, state, victims=(0,), eps=0.2, norm="inf",
                                    target=Target((1,), (3.14,)))  # fmt: skip
    # the attack's answer is measured against the user's target, and beats no perturbation on it
    assert np.allclose(prob.value(step.dx), step.objective, rtol=1e-5, atol=1e-6)
    assert np.all(prob.value(step.dx) <= prob.clean_value() + 1e-9)
    assert np.mean(prob.value(step.dx) < prob.clean_value() - 1e-6) > 0.5


def test_horizon_objective_is_the_model_rollout_and_the_miqp_checker_refuses_it():
    """Target horizon T: the distance summed over T predicted states, the team acting on the
    predicted observations o(s) after the perturbed first step; o(s) is what the real env shows."""
    from cmba_opt.formulations.problems import FixedVictimProblem, Target
    from cmba_opt.solvers import get_solver

    task = get_task("HalfCheetah-2x3")
    team, dyn = small_models(task)
    clean = evaluate(task, team, None, episodes=2, seed=0, max_steps=12, record=True)
    cols = np.concatenate([np.asarray(i) for i in task.obs_index])
    S, Ob = clean.traces["state"][:, :12], clean.traces["obs"]
    assert np.array_equal(S[..., cols], Ob)  # the observations are columns of the global state
    obs, state = Ob.reshape(-1, task.obs_dim), S.reshape(-1, task.state_dim)
    tgt = Target((8, 1), (0.0, 0.5), horizon=3)
    prob = FixedVictimProblem.build(task, team, dyn, obs, state, victims=(0,), eps=0.1, norm="inf", target=tgt)
    dx = np.random.default_rng(0).uniform(-0.1, 0.1, obs.shape) * np.repeat([[1, 0]], task.obs_dims, 1)
    with torch.no_grad():  # the rollout by hand
        s = dyn(torch.as_tensor(state, dtype=torch.float32), team(torch.as_tensor(obs + dx, dtype=torch.float32)))
        want = torch.zeros(len(obs))
        for k in range(3):
            if k:
                s = dyn(s, team(s[:, torch.as_tensor(cols)]))
            want += (s[:, 8] - 0.0) ** 2 + (s[:, 1] - 0.5) ** 2
    assert np.allclose(prob.value(dx), want.numpy(), rtol=1e-5)
    one = FixedVictimProblem.build(task, team, dyn, obs, state, victims=(0,), eps=0.1, norm="inf",
                                   target=Target((8, 1), (0.0, 0.5)))  # fmt: skip
    assert np.all(prob.value(dx) > one.value(dx))  # T = 1 is the first term alone
    sol = get_solver("pgd").solve(prob, steps=20)
    assert np.all(sol.violation <= 1e-9) and np.all(sol.objective <= prob.clean_value() + 1e-9)
    assert np.mean(sol.objective < prob.clean_value() - 1e-6) > 0.5
    with pytest.raises(CmbaError, match="one-step targets only"):  # casadi takes it too (tests/test_horizon.py)
        get_solver("miqp").solve(prob)
    with pytest.raises(CmbaError, match="does not go with selection 'exact'"):
        make_attack("cmba", task, eps=0.1, team=team, dynamics=dyn, selection="exact", horizon=3)
    with pytest.raises(CmbaError, match="horizon must be an integer >= 1"):
        make_attack("cmba", task, eps=0.1, team=team, dynamics=dyn, horizon=0)
    with pytest.raises(CmbaError, match="options of the cmba attack"):
        make_attack("gaussian", task, eps=0.1, horizon=2)
    atk = make_attack("cmba", task, eps=0.1, team=team, dynamics=dyn, horizon=3, selection="greedy")
    assert atk.config()["horizon"] == 3
    keys = {make_attack("cmba", task, eps=0.1, team=team, dynamics=dyn, horizon=h, target=t).batch_key()
            for h, t in [(1, None), (1, "paper"), (3, None), (1, "1=0")]}  # fmt: skip
    assert len(keys) == 3  # cells of another target or horizon never share a solve
    res = evaluate(task, team, atk, episodes=2, seed=0, max_steps=5)
    assert np.nanmax(res.budget_violation) <= 1e-9
