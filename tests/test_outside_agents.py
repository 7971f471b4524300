"""Teams trained outside the engine and the PettingZoo wrapper, against the real evaluator.

- The wrapper and the evaluator share one perturbation path: with the same team object the returns
  and every measured norm are equal bit for bit (one computation path, run twice).
- A plain PettingZoo loop with a TorchScript export of the zoo team gets the returns of
  ``evaluate`` on the zoo team (two paths: the TorchScript interpreter and the modules; compared
  up to ``EPISODE_RETURN``).
- A factory team of plain ``nn.Sequential`` modules runs every attack; a detached policy gets a
  one-line error for the gradient attacks and runs the noise ones; a layout or shape mismatch is
  refused on load.
"""

from __future__ import annotations

import sys
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from pettingzoo import ParallelEnv

from cmba_opt.agents import export_torchscript, load_agents
from cmba_opt.agents.adversary import load_adversary
from cmba_opt.attacks import load_models, make_attack
from cmba_opt.cli import main
from cmba_opt.dynamics import load_dynamics
from cmba_opt.errors import CmbaError
from cmba_opt.evaluation import AttackWrapper, episode_seeds, evaluate
from cmba_opt.tasks import get_task
from tests.tolerances import EPISODE_RETURN

ROOT = Path(__file__).resolve().parents[1]
HC = "HalfCheetah-2x3"
FACTORY = "examples.sequential_team:make_team"
DETACHED = "examples.sequential_team:make_detached_team"


@pytest.fixture(autouse=True)
def _examples_importable(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT))


def _wrapper_episode(task, team, attack, seed: int, max_steps: int):
    env = AttackWrapper(task.make_env(), attack, seed=seed)
    obs, infos = env.reset(seed=episode_seeds(seed, 1)[0])
    total, linf = 0.0, []
    for _ in range(max_steps):
        linf.append(infos[task.agents[0]]["attack"]["linf"])
        joint = np.concatenate([obs[a] for a in task.agents])[None].astype(np.float32)
        act = team.act_numpy(joint)[0]
        obs, rew, term, trunc, infos = env.step({a: act[sl] for a, sl in zip(task.agents, task.act_slices)})
        total += float(rew[task.agents[0]])
        if any(term.values()) or any(trunc.values()):
            break
    env.close()
    return total, np.array(linf)


@pytest.mark.parametrize("attack_name", ["uniform", "cmba"])
def test_wrapper_and_evaluator_agree_bit_for_bit(attack_name):
    task = get_task(HC)
    team, dyn = load_agents("zoo", task), load_dynamics("zoo", task)

    def attack():
        return make_attack(attack_name, task, eps=0.1, victims=(0,), team=team, dynamics=dyn,
                           solver_options="paper" if attack_name == "cmba" else None)  # fmt: skip

    for seed in (0, 3):
        total, linf = _wrapper_episode(task, team, attack(), seed, 60)
        res = evaluate(task, team, attack(), episodes=1, seed=seed, max_steps=60)
        assert total == res.returns[0]
        np.testing.assert_array_equal(linf, res.norms["linf"][0, : len(linf)])
        assert linf.max() > 0.09  # the attack did perturb


def test_wrapper_record_has_every_measurement():
    task = get_task(HC)
    env = AttackWrapper(task.make_env(), make_attack("gaussian", task, eps=0.05, norm=2, victims=(1,)), seed=0)
    obs, infos = env.reset(seed=1)
    rec0, rec1 = infos[task.agents[0]]["attack"], infos[task.agents[1]]["attack"]
    assert not rec0["victim"] and rec1["victim"]
    assert np.all(rec0["dx"] == 0) and rec1["l2"] <= 0.05 + 1e-12 and rec1["budget_violation"] == 0.0
    assert rec1["agent_l2"].shape == (2,) and rec1["agent_l2"][0] == 0.0
    assert env.state().shape == (task.state_dim,)
    env.close()


def test_pettingzoo_loop_with_torchscript_team_matches_evaluate():
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        import pettingzoo_loop
    finally:
        sys.path.remove(str(ROOT / "examples"))
    out = pettingzoo_loop.main(["--episodes", "2", "--max-steps", "100", "--attack", "cmba", "--eps", "0.1"])
    for wrapped, ref in out:
        np.testing.assert_allclose(wrapped, ref, **EPISODE_RETURN)


def test_torchscript_export_round_trip_and_layout_check(tmp_path):
    task = get_task(HC)
    zoo = load_agents("zoo", task)
    export_torchscript(zoo, tmp_path)
    ts = load_agents(str(tmp_path), task)
    assert ts.differentiable and not ts.exportable
    x = torch.randn(16, task.obs_dim)
    torch.testing.assert_close(ts(x), zoo(x), rtol=1e-5, atol=1e-6)
    # Walker2d-2x3 has the same shapes (12 -> 3 per agent): only the declared layout tells them apart
    with pytest.raises(CmbaError, match="trained with task = 'HalfCheetah-2x3'"):
        load_agents(str(tmp_path), get_task("Walker2d-2x3"))
    with pytest.raises(CmbaError, match="no TorchScript file"):
        load_agents(str(tmp_path / "actor_{i}.pt"), task)


def test_factory_layout_and_shape_mismatch_are_refused(monkeypatch):
    import examples.sequential_team as st

    task = get_task(HC)
    good = st.make_team(task)
    monkeypatch.setattr(st, "make_team", lambda t: {**good, "layout": {**good["layout"], "observation": "normalised"}})
    with pytest.raises(CmbaError, match="wrap the normaliser into each module"):
        load_agents(FACTORY, task)
    monkeypatch.setattr(st, "make_team", lambda t: good["actors"][::-1] + [torch.nn.Linear(5, 3)])
    with pytest.raises(CmbaError, match="has 2 agents but 3 actors"):
        load_agents(FACTORY, task)
    monkeypatch.setattr(st, "make_team", lambda t: [good["actors"][0], torch.nn.Linear(12, 4)])
    with pytest.raises(CmbaError, match="actor 1 maps 12 -> 4, but agent 1 of HalfCheetah-2x3 observes 12 and acts 3"):
        load_agents(FACTORY, task)


ALL_ATTACKS = [("uniform", {}), ("gaussian", {}), ("cmba", {"solver_options": "paper"}), ("cmba", {}),
               ("cmba", {"selection": "greedy", "solver_options": "paper"}),
               ("cmba", {"selection": "learned"}), ("cmba", {"solver": "miqp"}), ("adversarial-policy", {}),
               ("mad", {})]  # fmt: skip


@pytest.mark.parametrize("name,kw", ALL_ATTACKS, ids=[f"{n}-{'-'.join(map(str, k.values()))}" for n, k in ALL_ATTACKS])
def test_factory_team_runs_every_attack_like_the_zoo_team(name, kw):
    task = get_task(HC)
    seq, zoo, dyn = load_agents(FACTORY, task), load_agents("zoo", task), load_dynamics("zoo", task)
    res = [evaluate(task, team, make_attack(name, task, eps=0.1, victims=(0,), **{**load_models(name, task, team=team),
                                                                                  "dynamics": dyn}, **kw),
                    episodes=2, seed=0, max_steps=8).returns for team in (seq, zoo)]  # fmt: skip
    np.testing.assert_allclose(res[0], res[1], **EPISODE_RETURN)


def test_casadi_needs_the_engines_mlps():
    task = get_task(HC)
    seq, dyn = load_agents(FACTORY, task), load_dynamics("zoo", task)
    with pytest.raises(CmbaError, match="casadi backend .* needs the engine's MLP actors"):
        evaluate(task, seq, make_attack("cmba", task, eps=0.1, team=seq, dynamics=dyn, solver="casadi"),
                 episodes=1, max_steps=2)  # fmt: skip


def test_numpy_policy_acts_like_the_zoo_team_and_gets_only_noise_attacks():
    task = get_task(HC)
    npt, zoo = load_agents("examples.sequential_team:make_numpy_team", task), load_agents("zoo", task)
    assert not npt.differentiable
    res = [evaluate(task, t, make_attack("gaussian", task, eps=0.1), episodes=2, max_steps=20).returns for t in (npt, zoo)]
    np.testing.assert_allclose(res[0], res[1], **EPISODE_RETURN)
    with pytest.raises(CmbaError, match="needs differentiable torch actors"):
        evaluate(task, npt, make_attack("cmba", task, eps=0.1, team=npt, dynamics=load_dynamics("zoo", task)),
                 episodes=1, max_steps=2)  # fmt: skip


def test_detached_policy_gets_noise_attacks_and_a_clear_error_for_gradient_ones(capsys):
    task = get_task(HC)
    det, dyn = load_agents(DETACHED, task), load_dynamics("zoo", task)
    assert not det.differentiable
    assert evaluate(task, det, make_attack("uniform", task, eps=0.1), episodes=1, max_steps=5).returns.shape == (1,)
    with pytest.raises(CmbaError, match="needs differentiable torch actors"):
        evaluate(task, det, make_attack("cmba", task, eps=0.1, team=det, dynamics=dyn), episodes=1, max_steps=2)
    with pytest.raises(CmbaError, match="descending the victim's policy"):
        make_attack("adversarial-policy", task, eps=0.1, team=det, adversary=load_adversary("zoo", task))
    with pytest.raises(CmbaError, match="MAD ascends the victims' policies"):
        make_attack("mad", task, eps=0.1, team=det)
    rc = main(["evaluate", "--task", HC, "--agents", DETACHED, "--attack", "cmba", "--episodes", "1", "--max-steps",
               "2", "--no-progress", "--json"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "needs differentiable torch actors" in err[0]


def test_wrapper_refuses_an_environment_of_another_task():
    hc, walker6 = get_task(HC), get_task("HalfCheetah-6x1")
    env = walker6.make_env()
    with pytest.raises(CmbaError, match="are not those of HalfCheetah-2x3"):
        AttackWrapper(env, make_attack("uniform", hc, eps=0.1))
    env.close()


class _ToyParallelEnv(ParallelEnv):
    """Two agents on a line, flat Box spaces; not a MaMuJoCo task."""

    metadata = {"name": "toy_v0"}

    def __init__(self):
        self.possible_agents = ["a", "b"]
        self.agents = list(self.possible_agents)
        self._obs = {a: gymnasium.spaces.Box(-2.0, 2.0, (3,), dtype=np.float64) for a in self.possible_agents}
        self._act = {a: gymnasium.spaces.Box(-1.0, 1.0, (1,), dtype=np.float64) for a in self.possible_agents}

    def observation_space(self, agent):
        return self._obs[agent]

    def action_space(self, agent):
        return self._act[agent]

    def reset(self, seed=None, options=None):
        self.rng = np.random.default_rng(seed)
        self.x = self.rng.uniform(-1, 1, 6)
        return {a: self.x[3 * i : 3 * i + 3].copy() for i, a in enumerate(self.agents)}, {a: {} for a in self.agents}

    def step(self, actions):
        self.x[[0, 3]] += 0.1 * np.concatenate([actions["a"], actions["b"]])
        obs = {a: self.x[3 * i : 3 * i + 3].copy() for i, a in enumerate(self.agents)}
        rew = {a: -float(abs(self.x[0] - self.x[3])) for a in self.agents}
        return obs, rew, {a: False for a in self.agents}, {a: False for a in self.agents}, {a: {} for a in self.agents}


def test_wrapper_on_a_plain_parallel_env_runs_noise_and_refuses_cmba():
    from cmba_opt.tasks import spec_of_parallel_env

    env = _ToyParallelEnv()
    spec = spec_of_parallel_env(env, "toy")
    assert spec.obs_dims == (3, 3) and spec.act_dims == (1, 1)
    wrapped = AttackWrapper(env, make_attack("uniform", spec, eps=0.3, victims=(1,)), seed=0)
    obs, infos = wrapped.reset(seed=4)
    clean = _ToyParallelEnv().reset(seed=4)[0]
    np.testing.assert_array_equal(obs["a"], clean["a"])  # the non-victim sees its observation bitwise
    rec = infos["b"]["attack"]
    assert rec["victim"] and 0 < rec["linf"] <= 0.3 and rec["budget_violation"] == 0.0
    np.testing.assert_allclose(obs["b"] - clean["b"], rec["dx"])
    for _ in range(3):
        obs, _, _, _, infos = wrapped.step({"a": np.zeros(1), "b": np.zeros(1)})
        assert infos["b"]["attack"]["linf"] <= 0.3
    with pytest.raises(CmbaError, match="cMBA needs a global state and the map from it"):
        make_attack("cmba", spec, eps=0.1, team=object(), dynamics=object())
