"""The critic attack (Pattanaik et al. 2018) with the fitted team critic: the critic predicts the
team's discounted return on fresh episodes, the attack is feasible, never raises Q above no attack,
lowers Q far more than noise of the same budget, is deterministic, and fails clearly."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from cmba_opt.agents import load_agents
from cmba_opt.agents.critic import load_critic
from cmba_opt.attacks import load_models, make_attack
from cmba_opt.errors import CmbaError
from cmba_opt.experiments.gap import sample_states
from cmba_opt.solvers.presets import resolve_preset
from cmba_opt.tasks import get_task
from cmba_opt.training.critic import collect, critic_report, discounted_returns, fit, under_attack

TASK = "Walker2d-2x3"


def test_discounted_returns():
    g = discounted_returns(np.array([1.0, 2.0, 3.0]), 0.5)
    np.testing.assert_allclose(g, [1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3])


def test_shipped_critic_predicts_the_return_of_fresh_episodes():
    task = get_task(TASK)
    team = load_agents("zoo", task)
    critic = load_critic("zoo", task)
    held = collect(task, team, 2, 777, noise_eps=(0.0,))  # seeds the fit never saw
    rep = critic_report(critic.q, held, critic.meta["fit"]["gamma"])
    assert rep["steps_checked"] > 500
    # a critic with random weights gives r2 far below 0; the shipped one explains most of the variance
    # (sidecar: 4 held-out episodes; 0.60 / 0.50 measured on these two)
    assert rep["r2"] > 0.3 and rep["spearman"] > 0.3, rep


def test_fqe_learns_a_constant_reward_value():
    """On data whose reward is 1 at every step and that never terminates, Q^pi = 1 / (1 - gamma)."""
    task = get_task(TASK)
    team = load_agents("zoo", task)
    data = collect(task, team, 1, 0, max_steps=60, noise_eps=(0.0, 0.1))
    data["r"] = np.ones_like(data["r"])
    data["term"][:] = False
    q, _ = fit(task, data, steps=1500, gamma=0.9, hidden=(64, 64))
    with torch.no_grad():
        pred = q(torch.as_tensor(np.concatenate([data["s"], data["a"]], 1), dtype=torch.float32))[:, 0].numpy()
    np.testing.assert_allclose(pred.mean(), 10.0, rtol=0.05)


def test_value_under_an_attack_bootstraps_on_the_attacked_team():
    """Q^A's data: the same clean episode as the clean team's data, one more episode under A, and
    the bootstrap action ``pi(o' + dx_A)``: the victim's action moved by MAD, the others' not."""
    task = get_task(TASK)
    team = load_agents("zoo", task)
    clean = collect(task, team, 1, 3, max_steps=40, noise_eps=(0.0,))
    mad = under_attack(task, team, "mad", 0.1, (0,))
    data = collect(task, team, 1, 3, max_steps=40, noise_eps=(0.0,), under=mad)
    n = len(clean["s"])
    assert len(np.unique(data["episode"])) == 2 and len(data["s"]) > n
    np.testing.assert_array_equal(data["s"][:n], clean["s"][:n])  # the clean episode is the same episode
    d = np.abs(data["a2"][:n] - clean["a2"])
    v0 = slice(0, task.act_dims[0])
    assert np.all(d[:, task.act_dims[0]:] < 1e-6), "a non-victim's next action moved"
    assert d[:, v0].max(1).mean() > 0.1, "MAD should move the victim's next action"


def test_under_cmba_takes_its_preset_as_solver_options():
    """``--under cmba --under-options PRESET``: cMBA runs the named pgd preset (it reads presets as
    ``solver_options``, the other families as ``attack_options``); a preset it has not is one line."""
    task = get_task(TASK)
    team = load_agents("zoo", task)
    assert under_attack(task, team, "cmba", 0.1, (0,), options="paper").preset == "paper"
    assert under_attack(task, team, "cmba", 0.1, (0,)).preset == resolve_preset("default", "inf", TASK)
    with pytest.raises(CmbaError, match="preset"):
        under_attack(task, team, "cmba", 0.1, (0,), options="no-such-preset")


def test_fit_critic_under_mad_end_to_end(tmp_path):
    """``cmba fit-critic --under mad``: the sidecar records the attack, the check ran on episodes under it,
    and the critic attack with it records which attacked team's value it descends."""
    out = tmp_path / "q-mad-0.1"
    cmd = [sys.executable, "-m", "cmba_opt.cli", "fit-critic", "--task", "HalfCheetah-2x3", "--under", "mad", "--eps",
           "0.1", "--victims", "1", "--episodes", "1", "--holdout", "1", "--steps", "50", "--max-steps", "470",
           "--out", str(out), "--no-progress"]  # fmt: skip
    summary = json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout)
    assert summary["under"]["attack"] == "mad" and summary["under"]["victims"] == [1] and summary["steps_checked"] > 0
    task = get_task("HalfCheetah-2x3")
    critic = load_critic(str(out), task)
    assert critic.meta["under"]["eps"] == 0.1
    attack = make_attack("critic", task, eps=0.1, victims=(1,), team=load_agents("zoo", task), critic=critic)
    assert attack.config()["critic_under"]["attack"] == "mad"


@pytest.mark.parametrize("norm,eps", [("inf", 0.1), (2, 0.3)])
def test_critic_attack_is_feasible_and_lowers_q_more_than_noise(norm, eps):
    task = get_task(TASK)
    team = load_agents("zoo", task)
    obs, st = sample_states(task, team, 32, seed=0, episodes=1)
    attack = make_attack("critic", task, eps=eps, norm=norm, victims=(0,), team=team, critic=load_critic("zoo", task))
    step = attack.perturb(obs, st, np.random.default_rng(0))
    cset = attack.constraint_set(obs, step.victims)
    assert bool(cset.is_feasible(torch.as_tensor(step.dx)).all())
    assert np.all(step.dx[:, task.obs_slices[1]] == 0)  # the other agent is not perturbed
    q0 = step.stats["objective_clean"]
    assert np.all(step.objective <= q0 + 1e-9)  # never above no attack
    noise = make_attack("uniform", task, eps=eps, norm=norm, victims=(0,)).perturb(obs, st, np.random.default_rng(0))
    q_noise = attack.problem(obs, st).value(noise.dx)
    assert (q0 - step.objective).mean() > 3 * (q0 - q_noise).mean()
    again = attack.perturb(obs, st, np.random.default_rng(0))
    np.testing.assert_array_equal(again.dx, step.dx)  # one path twice: exact


def test_critic_attack_bad_input():
    task = get_task(TASK)
    team = load_agents("zoo", task)
    with pytest.raises(CmbaError, match="critic has no option 'stepz'"):
        make_attack("critic", task, eps=0.1, team=team, critic=load_critic("zoo", task), attack_options={"stepz": 1})
    with pytest.raises(CmbaError, match="needs the team"):
        make_attack("critic", task, eps=0.1)
    with pytest.raises(CmbaError, match="needs the critic"):
        make_attack("critic", task, eps=0.1, team=team)
    with pytest.raises(CmbaError, match="takes a loaded critic, not the spec 'zoo'"):
        make_attack("critic", task, eps=0.1, team=team, critic="zoo")
    with pytest.raises(CmbaError, match="neither 'zoo' nor an existing checkpoint"):
        load_models("critic", task, team=team, critic="/nonexistent/critic")


def test_cli_evaluate_critic_and_a_missing_critic():
    base = [sys.executable, "-m", "cmba_opt.cli", "evaluate", "--task", TASK, "--attack", "critic", "--eps", "0.1",
            "--episodes", "1", "--max-steps", "5", "--no-progress"]  # fmt: skip
    out = subprocess.run([*base, "--json"], capture_output=True, text=True, check=True)
    summary = json.loads(out.stdout)
    assert summary["attack"] == "critic" and summary["critic_sha256"] and summary["mean_objective"] < summary["mean_objective_clean"]
    bad = subprocess.run([*base, "--critic", "/nonexistent/critic"], capture_output=True, text=True)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr


def test_critic_of_another_team_is_refused():
    task = get_task(TASK)
    with pytest.raises(CmbaError, match="fitted for another team"):
        make_attack("critic", task, eps=0.1, team=load_agents("random", task), critic=load_critic("zoo", task))


def test_value_over_several_cells_bootstraps_each_row_on_its_cells_attack(tmp_path):
    """A conditioned ``Q^A(s, a; c)``: every row's next action is moved by its own cell's MAD (its
    victim's action only), each noise row is there once per copy with distinct cells, the condition is
    the cell's features; the saved critic binds to a fitted cell (the same function as its MLP on
    ``(s, a, features)``) and refuses another cell, or an unbound call, in one line."""
    from cmba_opt.agents.critic import cell_features, save_critic, team_fingerprint

    task = get_task(TASK)
    team = load_agents("zoo", task)
    cells = [((0,), 0.1), ((1,), 0.2)]
    clean = collect(task, team, 1, 3, max_steps=40, noise_eps=(0.0,))
    mads = [under_attack(task, team, "mad", e, v, options="mad-8x30") for v, e in cells]
    data = collect(task, team, 1, 3, max_steps=40, noise_eps=(0.0,), under=mads, cells=cells, under_episodes=1, copies=2)
    n = len(clean["s"])
    for c, (v, e) in enumerate(cells):
        mine = np.flatnonzero(data["cell"] == c)
        np.testing.assert_array_equal(data["cond"][mine], np.tile(cell_features(task, v, e), (len(mine), 1)))
        noise = mine[data["episode"][mine] == 0]  # the clean episode's rows bootstrapped for this cell
        noise = noise[np.argsort(data["t"][noise])]
        assert len(noise) == n, "with copies = cells every noise row is there once per cell"
        d = np.abs(data["a2"][noise] - clean["a2"])
        moved = slice(task.act_slices[v[0]].start, task.act_slices[v[0]].stop)
        still = [j for j in range(task.act_dim) if not moved.start <= j < moved.stop]
        assert np.all(d[:, still] < 1e-6), "a non-victim's next action moved"
        assert d[:, moved].max(1).mean() > 0.05, "the cell's MAD should move its victim's next action"
    assert set(np.unique(data["episode"][data["cell"] == 1])) == {0, 2}  # the clean one, then cell 1's own
    q, record = fit(task, data, steps=20, hidden=(32, 32))
    assert q.in_dim == task.state_dim + task.act_dim + task.n_agents + 1
    under = {"attack": "mad", "norm": "inf", "cells": [[list(v), e] for v, e in cells]}
    save_critic(tmp_path / "qc", q, task, {"fit": record, "under": under,
                                          "team_fingerprint": team_fingerprint(team, task).tolist()})
    critic = load_critic(str(tmp_path / "qc"), task)
    bound = critic.at((1,), 0.2)
    s, a = torch.as_tensor(data["s"][:5], dtype=torch.float32), torch.as_tensor(data["a"][:5], dtype=torch.float32)
    want = q(torch.cat([s, a, torch.as_tensor(np.tile(cell_features(task, (1,), 0.2), (5, 1)), dtype=torch.float32)], 1))
    np.testing.assert_allclose(bound(s, a).numpy(), want[:, 0].numpy(), rtol=1e-6)
    with pytest.raises(CmbaError, match=r"not on victims \[0\] eps 0.2"):
        critic.at((0,), 0.2)
    with pytest.raises(CmbaError, match="not on victims"):
        make_attack("critic", task, eps=0.05, victims=(0,), team=team, critic=critic)
    with pytest.raises(CmbaError, match="bind it with critic.at"):
        critic(s, a)


def test_check_horizon_is_the_shortest_checkable_episode():
    """An episode of ``check_horizon`` steps that does not end has exactly one step the held-out check
    can score (its first); one step shorter has none, which the check refuses in one line."""
    from cmba_opt.nn import MLP
    from cmba_opt.training.critic import check_horizon

    task = get_task("HalfCheetah-2x3")  # never terminates: every episode runs to max_steps
    team = load_agents("zoo", task)
    T = check_horizon(0.99)
    held = collect(task, team, 1, 0, max_steps=T, noise_eps=(0.0,), next_actions=False)
    q = MLP(task.state_dim + task.act_dim, 1, (8,))
    assert critic_report(q, held, 0.99)["steps_checked"] == 1
    short = {k: v[:-1] for k, v in held.items()}  # what an episode of T - 1 steps records
    with pytest.raises(CmbaError, match="no held-out step has a return"):
        critic_report(q, short, 0.99)


def test_fit_critic_stopped_and_run_again_gives_the_uninterrupted_critic(tmp_path, monkeypatch):
    """``fit_critic`` keeps its partial work in ``OUT.partial``: a run stopped in a cell's bootstrap and
    one stopped in the FQE fit, each run again with the same arguments, end with the same critic,
    bit for bit, as a run that was not stopped, without redoing the finished cells; the same OUT
    with other arguments is refused in one line before any work; the partial work goes once the
    critic is saved."""
    import cmba_opt.training.critic as fc
    from cmba_opt.nn import file_sha256, weights_path
    from cmba_opt.training.stages import partial_dir

    task = get_task("HalfCheetah-2x3")
    monkeypatch.setattr(fc, "CHECKPOINT_EVERY", 10)
    kw = dict(episodes=1, holdout=1, steps=30, max_steps=fc.check_horizon(fc.FIT["gamma"]), under="uniform",
              cells=[((0,), 0.1), ((1,), 0.1)], copies=2)  # fmt: skip
    fc.fit_critic(task, "zoo", tmp_path / "whole", **kw)
    assert not partial_dir(tmp_path / "whole").exists()

    real, calls = fc._attacked_actions, []

    def stop_in_second_cell(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(fc, "_attacked_actions", stop_in_second_cell)
    out = tmp_path / "stopped"
    with pytest.raises(KeyboardInterrupt):
        fc.fit_critic(task, "zoo", out, **kw)
    with pytest.raises(CmbaError, match=r"holds the partial work of a fit-critic with other arguments"):
        fc.fit_critic(task, "zoo", out, **{**kw, "steps": 40})
    calls.clear()
    save, saves = torch.save, []

    def stop_after_first_save(*a, **k):  # the fit is stopped at its second checkpoint, the first one kept
        saves.append(1)
        if len(saves) == 2:
            raise KeyboardInterrupt
        save(*a, **k)

    monkeypatch.setattr(fc, "_attacked_actions", lambda *a, **k: (calls.append(1), real(*a, **k))[1])
    monkeypatch.setattr(torch, "save", stop_after_first_save)
    with pytest.raises(KeyboardInterrupt):
        fc.fit_critic(task, "zoo", out, **kw)
    assert len(calls) == 1, "the first cell's bootstrap was saved: only the second one runs again"
    assert (partial_dir(out) / "fit.pt").exists()
    monkeypatch.setattr(torch, "save", save)
    calls.clear()
    fc.fit_critic(task, "zoo", out, **kw)
    assert not calls, "every cell's bootstrap was saved before the fit"
    assert file_sha256(weights_path(out)) == file_sha256(weights_path(tmp_path / "whole"))
    assert load_critic(str(out), task).meta["holdout"] == load_critic(str(tmp_path / "whole"), task).meta["holdout"]
    assert not partial_dir(out).exists()
