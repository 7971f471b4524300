"""MADDPG/MATD3 trainer: batched networks equal the per-agent actors, a short run trains, resumes, is seeded."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from cmba_opt.agents.batched import BatchedActors
from cmba_opt.agents.team import Team
from cmba_opt.tasks import get_task
from cmba_opt.training.maddpg import Learner, TrainConfig, train
from tests.tolerances import F32_LAYER

SMALL = dict(
    hidden=(32, 32),
    critic_hidden=(32, 32),
    batch_size=32,
    learning_starts=300,
    eval_every=500,
    checkpoint_every=500,
    eval_episodes=1,
)


def _states(task, n=64, seed=0):
    return torch.as_tensor(np.random.default_rng(seed).standard_normal((n, task.state_dim)), dtype=torch.float32)


@pytest.mark.parametrize("name", ["HalfCheetah-6x1", "Walker2d-2x3"])
def test_batched_actors_equal_team(name):
    task = get_task(name)
    torch.manual_seed(0)
    ba = BatchedActors(task, (64, 64))
    with torch.no_grad():  # make the padded weight rows non-zero too: they must not matter
        for w in ba.net.weights:
            w.add_(0.01 * torch.randn_like(w))
    team = Team(task, ba.to_mlps())
    s = _states(task)
    obs = torch.cat([s[:, list(i)] for i in task.obs_index], dim=1)
    with torch.no_grad():
        torch.testing.assert_close(team(obs), ba(s), **F32_LAYER)  # two kernels: up to rounding
    # round trip MLP -> batched -> MLP copies the weights: the same Team forward on the same weights is exact
    ba2 = BatchedActors(task, (64, 64), actors=team.actors)
    with torch.no_grad():
        torch.testing.assert_close(Team(task, ba2.to_mlps())(obs), team(obs), rtol=0, atol=0)


def _curve(path):
    with path.open() as f:
        return list(csv.DictReader(f))


def test_train_checkpoint_resume_and_team(tmp_path):
    task = get_task("HalfCheetah-2x3")
    out = tmp_path / "run"
    cfg = TrainConfig(**SMALL)
    best = train(task, steps=1000, seed=3, out=out, config=cfg, progress=False)
    assert best == out / "agents"
    for f in ("agents.safetensors", "agents.json", "team_last.safetensors", "curve.csv", "checkpoint/state.pt"):
        assert (out / f).exists(), f
    rows = _curve(out / "curve.csv")
    assert {r["kind"] for r in rows} == {"train", "eval"}
    assert max(int(r["step"]) for r in rows) == 1000
    meta = json.loads((out / "agents.json").read_text())
    assert meta["training_config"]["hidden"] == [32, 32] and meta["algorithm"] == "MATD3"

    train(task, steps=1500, seed=3, out=out, resume=True, progress=False)
    payload = torch.load(out / "checkpoint" / "state.pt", weights_only=True)
    info = json.loads(payload["info"])
    assert info["step"] == 1500
    steps = [int(r["step"]) for r in _curve(out / "curve.csv")]
    assert steps == sorted(steps) and steps[-1] == 1500
    # 300 random steps, then one update at every even step
    assert payload["learner"]["n_updates"] == len(range(300, 1501, 2))

    # the saved last Team is the trained batched actors: two kernels (one Linear per agent against
    # the learner's grouped baddbmm) compute the same function, equal up to float32 rounding
    learner = Learner(task, cfg)
    learner.load_state_dict(payload["learner"])
    team = Team.load(out / "team_last", task)
    s = _states(task)
    obs = torch.cat([s[:, list(i)] for i in task.obs_index], dim=1)
    with torch.no_grad():
        torch.testing.assert_close(team(obs), learner.actors(s), **F32_LAYER)


def test_same_seed_same_run(tmp_path):
    task = get_task("HalfCheetah-2x3")
    cfg = TrainConfig(**{**SMALL, "eval_every": 10**9, "checkpoint_every": 10**9, "learning_starts": 200})
    teams = []
    for k in range(2):
        train(task, steps=500, seed=1, out=tmp_path / str(k), config=cfg, progress=False)
        teams.append(Team.load(tmp_path / str(k) / "team_last", task))
    for a, b in zip(teams[0].actors, teams[1].actors):
        for pa, pb in zip(a.parameters(), b.parameters()):
            assert torch.equal(pa, pb)


def test_plain_maddpg_and_maddpg_gradient_update():
    task = get_task("Walker2d-2x3")
    rng = np.random.default_rng(0)
    batch = (
        rng.standard_normal((16, task.state_dim)).astype(np.float32),
        rng.uniform(-1, 1, (16, task.act_dim)).astype(np.float32),
        np.ones(16, np.float32),
        rng.standard_normal((16, task.state_dim)).astype(np.float32),
        np.zeros(16, np.float32),
    )
    for cfg in (
        TrainConfig(td3=False, hidden=(16,), critic_hidden=(16,)),
        TrainConfig(actor_grad="maddpg", policy_delay=1, hidden=(16,), critic_hidden=(16,)),
    ):
        learner = Learner(task, cfg)
        before = [p.clone() for p in learner.actors.parameters()]
        out = learner.update(*batch)
        assert np.isfinite(out["critic_loss"]) and "actor_loss" in out
        assert any(not torch.equal(a, b) for a, b in zip(before, learner.actors.parameters()))


def test_the_cli_flags_of_training_are_the_config_dataclass():
    """``cmba train-agents`` (and ``train-adversary``) build one flag per ``TrainConfig`` field from the
    dataclass: every field is reachable, and the parsed flags give back the config asked for."""
    import dataclasses

    from cmba_opt.cli import _config_from_args, build_parser

    base = ["--task", "HalfCheetah-2x3", "--out", "/nonexistent/run"]
    for cmd in ("train-agents", "train-adversary"):
        args = build_parser().parse_args([cmd, *base, "--hidden", "16", "16", "--td3", "false", "--batch-size", "64"])
        assert _config_from_args(args, TrainConfig) == TrainConfig(hidden=(16, 16), td3=False, batch_size=64)
        plain = build_parser().parse_args([cmd, *base])
        assert _config_from_args(plain, TrainConfig) == TrainConfig()
        assert all(hasattr(plain, f.name) for f in dataclasses.fields(TrainConfig))


def test_a_resumed_learner_takes_the_rates_of_the_runs_config():
    """A rate changed in a run's ``config.json`` between resumes is the one the resumed run steps with
    (Adam's saved state holds the old rate); the networks and Adam's moments are the checkpoint's."""
    task = get_task("HalfCheetah-2x3")
    old = Learner(task, TrainConfig(hidden=(16, 16), critic_hidden=(16, 16), actor_lr=1e-3, critic_lr=1e-3))
    sd = old.state_dict()
    new = Learner(task, TrainConfig(hidden=(16, 16), critic_hidden=(16, 16), actor_lr=3e-4, critic_lr=2e-4))
    new.load_state_dict(sd)
    assert [g["lr"] for g in new.actor_opt.param_groups] == [3e-4]
    assert [g["lr"] for g in new.critic_opt.param_groups] == [2e-4]
    for a, b in zip(old.actors.parameters(), new.actors.parameters()):
        assert torch.equal(a, b)
