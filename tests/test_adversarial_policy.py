"""Adversarial-policy baseline (Lin et al. 2020, continuous; paper Appendix B): trainer, shipped adversaries, attack."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from cmba_opt.agents import load_agents
from cmba_opt.agents.adversary import AdversaryInSeat, load_adversary, save_adversary
from cmba_opt.agents.team import make_actor
from cmba_opt.agents.zoo import ZOO_DIR
from cmba_opt.attacks import ATTACKS, load_models, make_attack, victim_mask
from cmba_opt.cli import main
from cmba_opt.errors import CmbaError
from cmba_opt.evaluation import evaluate
from cmba_opt.experiments.store import ResultStore
from cmba_opt.formulations.sets import ConstraintSet
from cmba_opt.nn import file_sha256
from cmba_opt.tasks import get_task
from cmba_opt.training.adversary import train
from cmba_opt.training.maddpg import TrainConfig
from cmba_opt.training.replay import ReplayBuffer
from tests.tolerances import F32_LAYER

SHIPPED = ("Ant-4x2", "HalfCheetah-2x3")
SMALL = dict(
    hidden=(32, 32),
    critic_hidden=(32, 32),
    batch_size=32,
    learning_starts=300,
    eval_every=500,
    checkpoint_every=500,
    eval_episodes=1,
)
def _attack(task, team, victims=(0,), **settings):
    """Lin et al.'s attack with the zoo adversary of the victim's seat (loaded as the CLI and the sweep do)."""
    return make_attack("adversarial-policy", task, **load_models("adversarial-policy", task, team=team, victims=victims),
                       victims=victims, **settings)  # fmt: skip


@pytest.fixture(scope="module")
def ant():
    task = get_task("Ant-4x2")
    return task, load_agents("zoo", task)


def _states(task, team, n_steps=20, episodes=2):
    """Real observations: a short clean run, every visited observation."""
    res = evaluate(task, team, None, episodes=episodes, max_steps=n_steps, record=True)
    obs = res.traces["obs"].reshape(-1, task.obs_dim)
    return obs[~np.isnan(obs).any(1)]


# ---------------------------------------------------------------------------- the shipped adversaries
@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_adversary_loads_with_its_sidecar(name):
    task = get_task(name)
    adv = load_adversary("zoo", task, agent=0)
    assert adv.agent == 0
    assert (adv.actor.in_dim, adv.actor.out_dim) == (task.obs_dims[0], task.act_dims[0])
    assert adv.actor.output_activation == "tanh"
    wpath = ZOO_DIR / name / "adversary.safetensors"
    assert adv.sha256 == file_sha256(wpath) and wpath.stat().st_size < 1_000_000
    meta = json.loads((ZOO_DIR / name / "adversary.json").read_text())
    for key in ("steps", "seed", "training_config", "learning_curve", "team_sha256"):
        assert key in meta, key
    assert meta["agent"] == 0 and meta["task"] == name and meta["eval"]["episodes"] == 16
    assert meta["team_return_with_adversary"] < meta["clean_team_return"]
    assert meta["team_sha256"] == file_sha256(ZOO_DIR / name / "agents.safetensors")  # trained against this team
    assert meta["learning_curve"]["evals"]


def test_missing_or_mismatched_adversary_is_a_clear_error(tmp_path, ant):
    task, team = ant
    with pytest.raises(CmbaError, match="no adversarial policy for Walker2d-2x3"):
        load_adversary("zoo", get_task("Walker2d-2x3"))
    with pytest.raises(CmbaError, match="missing"):
        load_adversary(tmp_path / "nope", task)
    hc = get_task("HalfCheetah-2x3")
    save_adversary(make_actor(hc.obs_dims[0], hc.act_dims[0], (8,)), tmp_path / "hc", hc, 0)
    with pytest.raises(CmbaError, match="HalfCheetah-2x3"):
        load_adversary(tmp_path / "hc", task)
    with pytest.raises(CmbaError, match="agent 0's seat"):
        load_adversary("zoo", task, agent=1)
    with pytest.raises(CmbaError, match="agent 0's seat"):
        _attack(task, team, victims=(1,), eps=0.1)  # the zoo has no adversary for agent 1's seat
    adv = load_adversary("zoo", task, agent=0)
    with pytest.raises(CmbaError, match="agent 0"):
        make_attack("adversarial-policy", task, eps=0.1, victims=(1,), team=team, adversary=adv)
    with pytest.raises(CmbaError, match="exactly one victim"):
        make_attack("adversarial-policy", task, eps=0.1, victims=(0, 1), team=team, adversary=adv)
    with pytest.raises(CmbaError, match="exactly one victim"):
        load_models("adversarial-policy", task, team=team, victims=(0, 1))
    with pytest.raises(CmbaError, match="needs the team"):
        make_attack("adversarial-policy", task, eps=0.1, victims=(0,))
    with pytest.raises(CmbaError, match="no option 'bogus'"):
        _attack(task, team, eps=0.1, attack_options={"bogus": 1})
    assert "adversarial-policy" in ATTACKS


# ---------------------------------------------------------------------------- the attack
@pytest.mark.parametrize("norm, eps", [("inf", 0.1), (1, 0.5), (2, 0.2)])
def test_attack_is_feasible_and_leaves_non_victims_alone(ant, norm, eps):
    task, team = ant
    attack = _attack(task, team, eps=eps, norm=norm, budget="shared")
    res = evaluate(task, team, attack, episodes=2, max_steps=30, record=True)
    s = res.summary()
    assert s["max_budget_violation"] <= 1e-9 and s["steps_over_budget"] == 0
    assert s["max_box_violation"] == 0.0
    used = {"inf": s["max_linf"], 1: s["max_l1"], 2: s["max_l2"]}[norm]
    assert 0.5 * eps < used <= eps * (1 + 1e-12)  # it does use the budget
    # non-victims bit for bit untouched
    assert np.nanmax(res.agent_norms["l1"][..., 1:]) == 0.0
    dx = res.traces["dx"]
    assert np.all(dx[..., task.obs_slices[0].stop :][~np.isnan(dx[..., task.obs_slices[0].stop :])] == 0.0)
    # never farther from the adversary's action than no perturbation, and strictly closer somewhere
    d, d0 = res.objective, res.solver_stats["objective_clean"]
    ok = ~np.isnan(d)
    assert np.all(d[ok] <= d0[ok]) and np.any(d[ok] < 0.9 * d0[ok])
    assert res.attack["adversary_sha256"] == file_sha256(ZOO_DIR / "Ant-4x2" / "adversary.safetensors")
    assert res.attack["options"]["steps"] == 30


@pytest.mark.parametrize("norm, eps", [("inf", 0.1), (1, 0.5)])
def test_every_iterate_is_projected(ant, monkeypatch, norm, eps):
    task, team = ant
    obs = _states(task, team, n_steps=5)
    K = 7
    # the one-start search (under l1 the family's default is action-match-l1, whose many starts project more often)
    attack = _attack(task, team, eps=eps, norm=norm, attack_options={"preset": "action-match-30", "steps": K})
    iterates = []
    real = ConstraintSet.project

    def recording(self, y):
        out = real(self, y)
        iterates.append(out.clone())
        return out

    monkeypatch.setattr(ConstraintSet, "project", recording)
    state = np.zeros((len(obs), task.state_dim))
    step = attack.perturb(obs.copy(), state, np.random.default_rng(0))
    monkeypatch.setattr(ConstraintSet, "project", real)
    assert len(iterates) == K + 1  # the start point, then once after every one of the K steps
    assert any(float(y.abs().max()) > 0 for y in iterates[1:])
    cset = attack.constraint_set(obs, victim_mask(task, (0,), len(obs)))
    for y in iterates:  # every iterate is in C, not only the answer
        assert float(cset.violation(y).max()) <= 1e-12
    # the answer is the best iterate by the true distance (on float32(o + dx), as the evaluator feeds it)
    target = attack.adversary.act(torch.as_tensor(obs[:, task.obs_slices[0]], dtype=torch.float32))
    o = torch.as_tensor(obs, dtype=torch.float64)
    sl = task.obs_slices[0]
    with torch.no_grad():
        dists = torch.stack([(team.actors[0]((o + y).float()[:, sl]) - target).pow(2).sum(-1).double()
                             for y in iterates])  # fmt: skip
    d0 = dists[0]  # the start is dx = 0
    want = torch.minimum(dists.min(0).values, d0).numpy()
    # the solver re-scores the answer on the whole batch; the iterates were scored on active rows: float32 tolerance
    np.testing.assert_allclose(step.objective, want, rtol=1e-6, atol=1e-7)
    assert np.all(step.objective <= d0.numpy() * (1 + 1e-6))
    hit = np.array([np.flatnonzero(np.all(np.stack([y[b].numpy() for y in iterates]) == step.dx[b], axis=1)).size > 0
                    or not step.dx[b].any() for b in range(len(obs))])  # fmt: skip
    assert hit.all()  # each row's answer is one of its iterates (or dx = 0)


def test_same_seed_same_result():
    task = get_task("HalfCheetah-2x3")
    team = load_agents("zoo", task)
    runs = []
    for _ in range(2):
        attack = _attack(task, team, eps=0.1)
        runs.append(evaluate(task, team, attack, episodes=2, max_steps=30, seed=3))
    np.testing.assert_array_equal(runs[0].returns, runs[1].returns)
    np.testing.assert_array_equal(runs[0].objective, runs[1].objective)


def test_adversary_in_seat_replaces_only_that_agents_action(ant):
    task, team = ant
    adv = load_adversary("zoo", task)
    wrapped = AdversaryInSeat(team, adv)
    obs = _states(task, team, n_steps=3)
    a_w, a_t = wrapped.act_numpy(obs.astype(np.float32)), team.act_numpy(obs.astype(np.float32))
    asl = task.act_slices[0]
    np.testing.assert_array_equal(a_w[:, asl.stop :], a_t[:, asl.stop :])  # the same team forward: exact
    want = adv.act(torch.as_tensor(obs[:, task.obs_slices[0]], dtype=torch.float32)).numpy()
    # a strided slice of the joint observation against a contiguous copy: two layouts, up to rounding
    np.testing.assert_allclose(a_w[:, asl], want, **F32_LAYER)
    assert not np.allclose(a_w[:, asl], a_t[:, asl])


# ---------------------------------------------------------------------------- the trainer
def _curve(path):
    with path.open() as f:
        return list(csv.DictReader(f))


def _replay(run, task, agent):
    buf = ReplayBuffer(10**5, task.state_dim, task.act_dims[agent])
    info = json.loads(torch.load(run / "checkpoint" / "state.pt", weights_only=True)["info"])
    buf.load_chunks(run / "checkpoint" / "replay", upto=info["step"])
    return buf, info


def test_trainer_runs_resumes_and_learns_from_minus_the_team_reward(tmp_path):
    task = get_task("HalfCheetah-2x3")  # never terminates: every episode end is a truncation
    out = tmp_path / "adv"
    cfg = TrainConfig(**{**SMALL, "eval_every": 10**9})  # one evaluation, at the end
    best = train(task, agent=1, steps=1200, seed=0, out=out, config=cfg, progress=False)
    assert best == out / "adversary"
    for f in ("adversary.safetensors", "adversary.json", "adversary_last.safetensors", "curve.csv", "config.json"):
        assert (out / f).exists(), f
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["role"] == "adversary" and cfg["agent"] == 1
    assert cfg["team_sha256"] == file_sha256(ZOO_DIR / task.name / "agents.safetensors")
    adv = load_adversary(out / "adversary", task, agent=1)
    assert adv.actor.in_dim == task.obs_dims[1] and adv.actor.out_dim == task.act_dims[1]

    buf, info = _replay(out, task, 1)
    assert info["step"] == 1200 and buf.action.shape[1] == task.act_dims[1]
    assert not buf.done[: buf.size].any()  # the truncation at 1000 steps is not a terminal
    first = next(r for r in _curve(out / "curve.csv") if r["kind"] == "train")
    assert int(first["length"]) == 1000
    # the curve logs the team return; the buffer holds minus the team reward
    np.testing.assert_allclose(buf.reward[:1000].sum(dtype=np.float64), -float(first["return"]), rtol=1e-4, atol=0.05)

    train(task, agent=1, steps=1500, seed=0, out=out, resume=True, progress=False)
    assert _replay(out, task, 1)[1]["step"] == 1500
    with pytest.raises(CmbaError, match="agent=1"):
        train(task, agent=0, steps=1600, seed=0, out=out, resume=True, progress=False)


def test_trainer_terminal_flags_only_at_terminations(tmp_path):
    task = get_task("Walker2d-2x3")  # falls within a few dozen random steps: terminations
    out = tmp_path / "adv"
    cfg = TrainConfig(**{**SMALL, "learning_starts": 400, "eval_every": 10**9})
    train(task, agent=0, steps=800, seed=0, out=out, config=cfg, progress=False)
    buf, _ = _replay(out, task, 0)
    ends = [int(r["step"]) for r in _curve(out / "curve.csv") if r["kind"] == "train" and int(r["length"]) < 1000]
    assert len(ends) >= 2
    np.testing.assert_array_equal(np.flatnonzero(buf.done[: buf.size]), np.asarray(ends) - 1)


# ---------------------------------------------------------------------------- CLI and figure 11
def test_cli_evaluate_adversarial_policy(capsys, tmp_path):
    args = ["evaluate", "--task", "HalfCheetah-2x3", "--attack", "adversarial-policy", "--eps", "0.1",
            "--episodes", "1", "--max-steps", "5", "--json", "--no-progress"]  # fmt: skip
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["attack"] == "adversarial-policy" and out["max_budget_violation"] <= 1e-9
    assert out["adversary_sha256"] == file_sha256(ZOO_DIR / "HalfCheetah-2x3" / "adversary.safetensors")
    assert main([*args, "--adversary", str(tmp_path / "none")]) == 2
    assert "cmba: error:" in capsys.readouterr().err


def test_figure11_quick_goes_through_the_store(tmp_path):
    from cmba_opt.report import reproduce

    out = reproduce("figure11", quick=True, out_dir=tmp_path, workers=1, progress=False)
    assert out["cells"]["failed"] == 0
    labels = {r["label"] for r in out["rows"]}
    assert {"Uniform noise (agent 0)", "Gaussian noise (agent 0)", "Lin et al. (2020) (agent 0)", "cMBA (agent 0)"} <= labels
    assert max(r["max_budget_violation"] for r in out["rows"]) <= 1e-9
    for f in ("figure11.png", "figure11.csv", "figure11.md"):
        assert (tmp_path / f).stat().st_size > 0
    cfgs = [json.loads(r["config"]) for r in ResultStore(tmp_path / "store.sqlite").rows()]
    adv = [c for c in cfgs if c["attack"] == "adversarial-policy"]
    assert adv and all(c["adversary"].startswith("zoo@") for c in adv)  # the adversary's weights key the cell


# ---------------------------------------------------------------------------- slow
@pytest.mark.slow
@pytest.mark.parametrize("name", SHIPPED)
def test_trained_adversary_in_the_seat_lowers_the_team_return(name):
    task = get_task(name)
    team = load_agents("zoo", task)
    clean = evaluate(task, team, None, episodes=4, seed=5)
    seat = evaluate(task, AdversaryInSeat(team, load_adversary("zoo", task)), None, episodes=4, seed=5)
    assert seat.mean_return < 0.5 * clean.mean_return


# ---------------------------------------------------------------------------- the budget-aware adversary
def test_realise_is_feasible_and_never_farther_from_the_target(ant):
    """``realise`` solves Lin et al.'s step (2) for any target: within the budget, only the victim
    moved, and the victim's action is at least as close to the target as without the perturbation;
    a target the clean action already meets is realised by ``dx = 0``."""
    task, team = ant
    obs = _states(task, team, n_steps=6, episodes=1)[:6]
    state = np.zeros((obs.shape[0], task.state_dim))
    attack = _attack(task, team, eps=0.05, attack_options="action-match-5")
    sl, m = task.obs_slices[0], task.act_dims[0]
    target = np.random.default_rng(3).uniform(-1, 1, size=(obs.shape[0], m)).astype(np.float32)
    step = attack.realise(obs, state, target, np.random.default_rng(0))
    assert np.abs(step.dx).max() <= 0.05 + 1e-9
    assert not step.dx[:, [j for j in range(task.obs_dim) if j not in range(sl.start, sl.stop)]].any()
    act = lambda o: team.act_numpy(o)[:, task.act_slices[0]]  # noqa: E731
    before = np.linalg.norm(act(obs) - target, axis=1)
    after = np.linalg.norm(act(obs + step.dx) - target, axis=1)
    assert (after <= before + 1e-5).all() and (after < before - 1e-3).any()
    clean = act(obs).astype(np.float32)
    assert not attack.realise(obs, state, clean, np.random.default_rng(0)).dx.any()
    with pytest.raises(CmbaError, match="target actions must be"):
        attack.realise(obs, state, target[:, :1], np.random.default_rng(0))


def test_budget_aware_role_acts_through_the_realisation():
    """The environment step of a budget-aware run: the victim acts on its observation perturbed
    toward the adversary's target within the budget, every other agent on its clean observation."""
    from cmba_opt.training.adversary import AdversaryRole, Budget

    task = get_task("HalfCheetah-2x3")
    team = load_agents("zoo", task)
    role = AdversaryRole(task, 0, team, budget=Budget(0.1))
    env = task.make_env()
    env.reset(seed=4)
    state = np.asarray(env.state(), dtype=np.float32)
    obs = state[np.concatenate([np.asarray(i) for i in task.obs_index])][None].astype(np.float64)
    clean = team.act_numpy(obs)[0]
    target = -np.sign(clean[task.act_slices[0]]).astype(np.float32)  # the far corner of the action box
    joint = role.env_action(target, state)
    a0, a1 = task.act_slices
    np.testing.assert_array_equal(joint[a1], clean[a1])
    assert np.linalg.norm(joint[a0] - target) < np.linalg.norm(clean[a0] - target) - 1e-3
    # the same as the attack's own answer, applied the evaluator's way
    step = role.attack.realise(obs, state[None].astype(np.float64), target[None], np.random.default_rng(0))
    assert np.abs(step.dx).max() <= 0.1 + 1e-9
    np.testing.assert_allclose(joint, team.act_numpy((obs + step.dx).astype(np.float32))[0], atol=1e-6)
    # the target the clean action meets: the team acts as if unattacked
    np.testing.assert_array_equal(role.env_action(clean[a0].astype(np.float32), state), clean)


def test_budget_aware_run_records_its_budget_and_the_attack_realises_with_it(tmp_path):
    task = get_task("HalfCheetah-2x3")
    out = tmp_path / "badv"
    from cmba_opt.training.adversary import Budget

    cfg = TrainConfig(**{**SMALL, "learning_starts": 200, "eval_every": 10**9, "checkpoint_every": 10**9})
    with pytest.raises(CmbaError, match="give --hidden 256 256"):  # the zoo adversary's actor is 256 x 256
        train(task, agent=0, steps=300, seed=0, out=out, config=cfg, progress=False, budget=Budget(0.1), init="zoo")
    cfg = TrainConfig(**{**SMALL, "hidden": (256, 256), "learning_starts": 200, "eval_every": 10**9,
                         "checkpoint_every": 10**9})  # fmt: skip
    train(task, agent=0, steps=300, seed=0, out=out, config=cfg, progress=False, budget=Budget(0.1), init="zoo",
          critic_warmup=100)  # fmt: skip
    run = json.loads((out / "config.json").read_text())
    assert run["budget"] == {"eps": 0.1, "norm": "inf", "realise": "action-match-5"}
    assert run["init"]["sha256"] == file_sha256(ZOO_DIR / task.name / "adversary.safetensors")
    adv = load_adversary(out / "adversary", task, agent=0)
    assert adv.meta["budget"] == run["budget"]
    # 50 updates, all inside the critic warm-up: the actor is still the zoo adversary it started from
    zoo = load_adversary("zoo", task, agent=0)
    for p, q in zip(adv.actor.state_dict().values(), zoo.actor.state_dict().values()):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    team = load_agents("zoo", task)
    attack = make_attack("adversarial-policy", task, team=team, adversary=adv, eps=0.1, victims=(0,))
    assert attack.config()["solver_preset"] == "action-match-5"
    assert attack.config()["adversary_budget"] == run["budget"]
    with pytest.raises(CmbaError, match="budget="):
        train(task, agent=0, steps=400, seed=0, out=out, resume=True, progress=False, budget=Budget(0.05), init="zoo")
    with pytest.raises(CmbaError, match="budget="):  # nor as Lin et al.'s adversary
        train(task, agent=0, steps=400, seed=0, out=out, resume=True, progress=False, init="zoo")


@pytest.mark.parametrize("extra, message", [
    (["--eps", "0"], "eps must be > 0"),
    (["--eps", "-1"], "eps must be"),
    (["--eps", "0.1", "--realise", "nope"], "realise 'nope' is not a pgd preset"),
    (["--realise", "mad"], "give --eps too"),
    (["--eps", "0.1", "--ship"], "budget-aware adversary is used from its run"),
    (["--eps", "0.1", "--init", "zoo", "--agent", "1"], "agent 0's seat"),
    (["--eps", "0.1", "--critic-warmup", "-3"], "--critic-warmup must be >= 0"),
])  # fmt: skip
def test_budget_aware_bad_input_is_one_line_and_exit_2(tmp_path, capsys, extra, message):
    args = ["train-adversary", "--task", "HalfCheetah-2x3", "--steps", "10", "--out", str(tmp_path / "x"),
            "--no-progress", *extra]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "x" / "curve.csv").exists()
