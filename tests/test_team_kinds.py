"""Teams as people train them (issue 30): recurrent, stochastic and parameter-shared, on a real task.

- Every attack family runs on a recurrent (GRU) team and on a stochastic team acting by seeded samples,
  inside its budget (cMBA with the pgd and the MIQP backends; CasADi, which needs the engine's MLPs,
  refuses a foreign team when built); on the recurrent team it solves at the team's
  true memory: MAD's reported deviation is the deviation recomputed from the evaluator's memory
  trace, not the one at a fresh memory.
- A perturbation at step t moves the recurrent team's later actions through its memory, and the
  evaluator acts with that memory.
- The PettingZoo wrapper and the evaluator agree bit for bit on a recurrent team (one path twice).
- A stochastic team acts by its mean or by samples drawn from the episode's generator
  (reproducible); a parameter-shared team is one network with padding and the agent's id; a
  malformed recurrent actor, a detached one, and a padded width too small are refused in one line.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from cmba_opt.agents import Team
from cmba_opt.agents.actors import GaussianActor, GRUActor, SharedActor, shared_team_actors
from cmba_opt.agents.critic import load_critic, save_critic, team_fingerprint
from cmba_opt.attacks import load_models, make_attack
from cmba_opt.attacks.base import Attack, AttackStep, victim_mask
from cmba_opt.errors import CmbaError
from cmba_opt.evaluation import AttackWrapper, episode_seeds, evaluate
from cmba_opt.nn import MLP
from cmba_opt.tasks import get_task
from cmba_opt.training.critic import collect, fit
from tests.tolerances import EPISODE_RETURN, F32_LAYER

HC = "HalfCheetah-2x3"


def gru_team(task, seed: int = 0) -> Team:
    torch.manual_seed(seed)
    return Team(task, [GRUActor(d, m, 32, 16) for d, m in zip(task.obs_dims, task.act_dims)])


@pytest.fixture(scope="module")
def task():
    return get_task(HC)


@pytest.fixture(scope="module")
def team(task):
    return gru_team(task)


def fitted_critic(task, team, directory):
    """A critic fitted (briefly) for ``team``: the zoo's is refused for another team."""
    q, record = fit(task, collect(task, team, 1, 0, max_steps=30), steps=20)
    path = directory / "critic"
    save_critic(path, q, task, {"agents": "test", "team_fingerprint": team_fingerprint(team, task).tolist(),
                                "fit": record})  # fmt: skip
    return load_critic(path, task)


@pytest.fixture(scope="module")
def critic(task, team, tmp_path_factory):
    return fitted_critic(task, team, tmp_path_factory.mktemp("critic"))


@pytest.fixture(scope="module")
def sampling(task, tmp_path_factory):
    """A stochastic team acting by seeded samples, with its critic."""
    team = gaussian_team(task, "sample")[0]
    return team, fitted_critic(task, team, tmp_path_factory.mktemp("gauss-critic"))


FAMILIES = [("uniform", {}), ("gaussian", {}), ("mad", {}), ("critic", {}), ("adversarial-policy", {}),
            ("cmba", {"solver_options": "paper"}), ("cmba", {"horizon": 2, "solver_options": "paper"}),
            ("cmba", {"selection": "greedy", "n_victims": 1, "solver_options": "paper"}), ("cmba", {"solver": "miqp"}),
            ("strongest", {}),
            ("mad", {"fraction": 0.5})]  # fmt: skip


@pytest.mark.parametrize("kind", ["recurrent", "stochastic"])
@pytest.mark.parametrize("name,extra", FAMILIES, ids=[f"{n}-{i}" for i, (n, _) in enumerate(FAMILIES)])
def test_every_family_runs_on_a_recurrent_and_a_stochastic_team_within_its_budget(task, team, critic, sampling,
                                                                                  kind, name, extra):  # fmt: skip
    if kind == "stochastic":
        team, critic = sampling
    models = load_models(name, task, team=team)
    if "critic" in models:
        models["critic"] = critic
    kw = {"eps": 0.1, **extra} if "selection" in extra else {"eps": 0.1, "victims": (0,), **extra}
    res = evaluate(task, team, make_attack(name, task, **models, **kw), episodes=2, seed=0, max_steps=4)
    assert np.all(np.isfinite(res.returns))
    assert np.nanmax(res.budget_violation) <= 1e-9
    assert np.nanmax(res.norms["linf"]) > 0.05  # it perturbed


def test_mad_solves_at_the_teams_true_memory(task, team):
    """MAD's reported deviation ||pi_0(o + dx, h_t) - pi_0(o, h_t)||^2 is recomputed from the
    evaluator's memory trace; at a fresh memory it would be another number."""
    res = evaluate(task, team, make_attack("mad", task, team=team, eps=0.1, victims=(0,)), episodes=2, seed=1,
                   max_steps=6, record=True)  # fmt: skip
    tr = res.traces
    sl = task.act_slices[0]
    for k in range(2):
        h = team.initial_memory(1).numpy()
        for t in range(6):
            o, dx = tr["obs"][k, t][None], tr["dx"][k, t][None]
            dev = np.sum((team.act_numpy(o + dx, h)[0, sl] - team.act_numpy(o, h)[0, sl]) ** 2)
            np.testing.assert_allclose(res.objective[k, t], dev, rtol=1e-4, atol=1e-7)
            if t >= 1:
                h0 = team.initial_memory(1).numpy()
                fresh = np.sum((team.act_numpy(o + dx, h0)[0, sl] - team.act_numpy(o, h0)[0, sl]) ** 2)
                assert abs(fresh - dev) > 1e-6
            np.testing.assert_allclose(tr["action"][k, t], team.act_numpy((o + dx).astype(np.float32), h)[0], **F32_LAYER)
            h = tr["memory"][k, t][None]


class StepZeroOnly(Attack):
    """Perturbs agent 0's observation at the first step only (a fixed push, inside eps)."""

    name = "step-zero"

    def __init__(self, task, eps):
        super().__init__(task, eps=eps)
        self.t = 0

    def reset(self, n_episodes, rng):
        self.t = 0

    def perturb(self, obs, state, rng, *, episodes=None, memory=None):
        B = obs.shape[0]
        dx = np.zeros_like(obs)
        if self.t == 0:
            dx[:, task_slice(self.task)] = self.eps
        self.t += 1
        return AttackStep(dx, victim_mask(self.task, (0,), B))


def task_slice(task):
    return task.obs_slices[0]


def test_a_perturbation_at_step_t_moves_the_recurrent_teams_later_actions(task, team):
    res = evaluate(task, team, StepZeroOnly(task, 0.3), episodes=1, seed=2, max_steps=5, record=True)
    tr = res.traces
    o0, o1 = tr["obs"][0, 0][None], tr["obs"][0, 1][None]
    assert np.all(tr["dx"][0, 1] == 0)  # step 1 is not perturbed
    h1_perturbed = tr["memory"][0, 0][None]
    h1_clean = team.next_memory(o0.astype(np.float32), team.initial_memory(1).numpy())
    a1_perturbed = team.act_numpy(o1.astype(np.float32), h1_perturbed)[0]
    a1_clean = team.act_numpy(o1.astype(np.float32), h1_clean)[0]
    np.testing.assert_array_equal(tr["action"][0, 1], a1_perturbed)  # the evaluator acted with the moved memory
    assert np.abs(a1_perturbed - a1_clean).max() > 1e-3  # the step-0 push reaches step 1 through h


@pytest.mark.parametrize("name", ["uniform", "mad"])
def test_wrapper_and_evaluator_agree_on_a_recurrent_team(task, team, name):
    def attack():
        return make_attack(name, task, team=team, eps=0.1, victims=(0,))

    for seed in (0, 3):
        env = AttackWrapper(task.make_env(), attack(), seed=seed)
        obs, infos = env.reset(seed=episode_seeds(seed, 1)[0])
        h = team.initial_memory(1).numpy()  # the user's own loop carries the team's memory
        total, linf = 0.0, []
        for _ in range(30):
            linf.append(infos[task.agents[0]]["attack"]["linf"])
            joint = np.concatenate([obs[a] for a in task.agents])[None].astype(np.float32)
            act, h = team.step_numpy(joint, h)
            obs, rew, term, trunc, infos = env.step({a: act[0, sl] for a, sl in zip(task.agents, task.act_slices)})
            total += float(rew[task.agents[0]])
        env.close()
        res = evaluate(task, team, attack(), episodes=1, seed=seed, max_steps=30)
        assert total == res.returns[0]
        np.testing.assert_array_equal(np.array(linf), res.norms["linf"][0])


def gaussian_team(task, mode: str) -> tuple[Team, list[nn.Module]]:
    torch.manual_seed(4)
    means = [MLP(d, m, (32,), activation="relu", output_activation="tanh") for d, m in zip(task.obs_dims, task.act_dims)]
    actors = [GaussianActor(mu, torch.full((m,), -1.0)) for mu, m in zip(means, task.act_dims)]
    return Team(task, actors, mode=mode), means


def test_a_stochastic_team_acts_by_its_mean_or_by_seeded_samples(task):
    mean_team, means = gaussian_team(task, "mean")
    sampling, _ = gaussian_team(task, "sample")
    assert mean_team.stochastic and sampling.stochastic
    plain = Team(task, means)
    a = evaluate(task, mean_team, None, episodes=2, seed=0, max_steps=40).returns
    np.testing.assert_allclose(a, evaluate(task, plain, None, episodes=2, seed=0, max_steps=40).returns, **EPISODE_RETURN)
    s1 = evaluate(task, sampling, None, episodes=2, seed=0, max_steps=40, record=True)
    s2 = evaluate(task, sampling, None, episodes=2, seed=0, max_steps=40, record=True)
    np.testing.assert_array_equal(s1.returns, s2.returns)  # reproducible: the episode's own generator
    assert np.abs(s1.returns - a).max() > 1e-3
    # the samples scatter around the mean with the declared std (exp(-1) = 0.37, clipped at +-1)
    tr = s1.traces
    mu = mean_team.act_numpy(tr["obs"][0].astype(np.float32))
    resid = (tr["action"][0] - mu)[np.abs(tr["action"][0]) < 0.999]
    assert 0.25 < resid.std() < 0.45
    # attacks optimise through the mean
    res = evaluate(task, sampling, make_attack("mad", task, team=sampling, eps=0.1, victims=(0,)), episodes=1, seed=0,
                   max_steps=5)  # fmt: skip
    assert np.nanmax(res.budget_violation) <= 1e-9 and np.nanmax(res.norms["linf"]) > 0.05


def test_a_parameter_shared_team_is_one_network_with_padding_and_ids(task):
    torch.manual_seed(5)
    P, n = max(task.obs_dims), task.n_agents
    net = MLP(P + n, max(task.act_dims), (32,), activation="relu", output_activation="tanh")
    team = Team(task, shared_team_actors(net, task.obs_dims, task.act_dims))
    o = np.random.default_rng(0).normal(size=(3, task.obs_dim)).astype(np.float32)
    got = team.act_numpy(o)
    for i, (osl, asl) in enumerate(zip(task.obs_slices, task.act_slices)):
        x = np.zeros((3, P + n), np.float32)
        x[:, : osl.stop - osl.start] = o[:, osl]
        x[:, P + i] = 1.0
        with torch.no_grad():
            want = net(torch.as_tensor(x)).numpy()[:, : asl.stop - asl.start]
        np.testing.assert_allclose(got[:, asl], want, rtol=1e-5, atol=1e-6)
    assert team.differentiable
    with pytest.raises(CmbaError, match="padded width"):
        SharedActor(net, 0, n, P - 1, task.obs_dims[0], task.act_dims[0])


class NoMemoryOut(nn.Module):
    memory_dim = 4

    def forward(self, obs, memory):
        return torch.zeros(obs.shape[0], 3)


class DetachedGRU(GRUActor):
    def forward(self, obs, memory):
        a, h = super().forward(obs, memory)
        return a.detach(), h.detach()


def test_malformed_and_detached_recurrent_actors(task):
    with pytest.raises(CmbaError, match=r"does not return \(action, memory\)"):
        Team(task, [NoMemoryOut(), NoMemoryOut()])
    torch.manual_seed(0)
    det = Team(task, [DetachedGRU(d, m, 8, 4) for d, m in zip(task.obs_dims, task.act_dims)])
    assert det.recurrent and not det.differentiable
    with pytest.raises(CmbaError, match="carry no gradient"):
        make_attack("mad", task, team=det, eps=0.1, victims=(0,))
    with pytest.raises(CmbaError, match="casadi backend .* use the pgd backend"):  # refused when built
        make_attack("cmba", task, **load_models("cmba", task, team=gru_team(task)), eps=0.1, victims=(0,), solver="casadi")
    res = evaluate(task, det, make_attack("uniform", task, eps=0.1, victims=(0,)), episodes=1, seed=0, max_steps=5)
    assert np.isfinite(res.returns[0])
    with pytest.raises(CmbaError, match="recurrent"):
        det(torch.zeros(2, task.obs_dim))  # no memory given


def test_act_sample_needs_a_stochastic_team(capsys):
    from cmba_opt.cli import main

    assert main(["evaluate", "--task", HC, "--agents", "zoo", "--act", "sample", "--episodes", "1", "--max-steps", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no action noise" in err[0]


def test_a_shared_teams_declared_layout_is_checked():
    from cmba_opt.agents.outside import check_layout, task_layout

    six = get_task("HalfCheetah-6x1")  # observation widths 9, 9, 8, 9, 9, 8
    ok = {**task_layout(six), "parameter_sharing": {"obs_pad": 9, "agent_id": "one_hot", "n_agents": 6}}
    check_layout(ok, six, "factory")
    with pytest.raises(CmbaError, match="padded observation width 8"):
        check_layout({**ok, "parameter_sharing": {"obs_pad": 8, "agent_id": "one_hot"}}, six, "factory")
    with pytest.raises(CmbaError, match="agent id has 2 entries"):
        check_layout({**ok, "parameter_sharing": {"obs_pad": 9, "n_agents": 2}}, six, "factory")
    with pytest.raises(CmbaError, match="parameter_sharing must be"):
        check_layout({**ok, "parameter_sharing": {"obs_pad": 9, "agent_id": "embedding"}}, six, "factory")
