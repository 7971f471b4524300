"""Teams from TorchRL and skrl (issue 30), saved each library's way, against the real evaluator.

- A TorchRL MAPPO policy (parameter-shared, TanhNormal head) and a skrl IPPO checkpoint (Gaussian
  policies with a running observation scaler, statistics made non-trivial) load through
  ``--agents torchrl:PATH`` / ``skrl:PATH``, and their clean returns through the engine equal the
  returns of the same policy in that library's own evaluation loop (the examples' ``own_evaluation``)
  on the same reset seeds: two computation paths with the same batch shapes (one episode at a time,
  as the libraries' loops run), compared up to ``EPISODE_RETURN``. (Batched episodes change the
  networks' matrix shapes, so the actions differ by float32 rounding and long episodes drift apart:
  ``benchmarks/library_agreement.py``.)
- A recurrent TorchRL policy (TorchRL's ``GRUModule`` shared by the group's agents, as
  ``examples/torchrl_mappo.py --actor gru`` trains it, behind its observation normaliser) loads as
  a recurrent team whose memory is
  the GRU's state and the episode-start flag; its returns equal TorchRL's own loop's, and a
  different observation at step 0 changes its action at step 1 through that memory.
- The gradient attacks run on all three (the scaler's gradient is kept), a sampling skrl team is
  reproducible, and a centralised TorchRL policy, a layout of another task and a skrl checkpoint
  without its policy class are refused in one line (exit 2 from the CLI).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("torchrl")
pytest.importorskip("skrl")

from cmba_opt.agents import load_agents  # noqa: E402
from cmba_opt.attacks import make_attack  # noqa: E402
from cmba_opt.cli import main  # noqa: E402
from cmba_opt.errors import CmbaError  # noqa: E402
from cmba_opt.evaluation import evaluate  # noqa: E402
from cmba_opt.tasks import get_task  # noqa: E402
from tests.tolerances import EPISODE_RETURN  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from examples import skrl_ippo, torchrl_mappo  # noqa: E402

HC = "HalfCheetah-2x3"
STEPS = 120


@pytest.fixture(autouse=True)
def _examples_importable(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT))
    monkeypatch.chdir(ROOT)


@pytest.fixture(scope="module")
def task():
    return get_task(HC)


@pytest.fixture(scope="module")
def torchrl_team(task, tmp_path_factory):
    torch.manual_seed(3)
    env = torchrl_mappo.make_env(task)
    policy = torchrl_mappo.make_policy(env, task.n_agents, 32)
    env.close()
    return _save_torchrl(task, policy, tmp_path_factory.mktemp("torchrl")), policy


def _save_torchrl(task, policy, out: Path) -> Path:
    torch.save(policy, out / "policy.pt")
    (out / "cmba_layout.json").write_text(json.dumps({"task": task.name, "agent_obsk": task.agent_obsk,
                                                      "group_map": {"agent": list(task.agents)}}))  # fmt: skip
    return out / "policy.pt"


@pytest.fixture(scope="module")
def torchrl_modules_team(task, tmp_path_factory):
    torch.manual_seed(4)
    env = torchrl_mappo.make_env(task, memory=16)
    norm = torchrl_mappo.observation_stats(env, 200)  # the normaliser inside the policy, as the example trains it
    policy = torchrl_mappo.make_policy(env, task.n_agents, 32, memory=16, norm=norm)
    env.close()
    return _save_torchrl(task, policy, tmp_path_factory.mktemp("torchrl_modules")), policy


@pytest.fixture(scope="module")
def skrl_team(task, tmp_path_factory):
    from skrl.utils import set_seed

    set_seed(3)
    env = skrl_ippo.make_env(task)
    agent = skrl_ippo.make_agent(env, 32, 64, 3e-4)
    env.close()
    g = torch.Generator().manual_seed(0)
    for uid in task.agents:  # running statistics far from (0, 1), so that folding the scaler in matters
        pre = agent._observation_preprocessor[uid]
        pre.running_mean.copy_(torch.randn(pre.running_mean.shape, generator=g).double())
        pre.running_variance.copy_((1.0 + 3.0 * torch.rand(pre.running_variance.shape, generator=g)).double())
    out = tmp_path_factory.mktemp("skrl")
    agent.save(str(out / "agent.pt"))
    (out / "cmba_layout.json").write_text(json.dumps({"task": task.name, "agent_obsk": task.agent_obsk,
                                                      "model": "examples.skrl_ippo:Policy",
                                                      "model_kwargs": {"hidden": 32}}))  # fmt: skip
    return out / "agent.pt", agent


def test_a_torchrl_team_returns_what_torchrl_returns(task, torchrl_team):
    path, policy = torchrl_team
    team = load_agents(f"torchrl:{path}", task)
    assert team.differentiable and team.meta["kind"] == "torchrl"
    ours = [evaluate(task, team, None, episodes=1, seed=k, max_steps=STEPS).returns[0] for k in (0, 1)]
    theirs = [torchrl_mappo.own_evaluation(task, policy, k, 1, max_steps=STEPS)[0] for k in (0, 1)]
    np.testing.assert_allclose(ours, theirs, **EPISODE_RETURN)
    assert np.ptp(ours) > 0  # two different episodes, not a constant


def test_a_recurrent_torchrl_team_returns_what_torchrl_returns(task, torchrl_modules_team):
    path, policy = torchrl_modules_team
    team = load_agents(f"torchrl:{path}", task)
    assert team.recurrent and team.memory_dims == (17, 17)  # [is_init, 16 GRU units] per agent
    assert team.differentiable
    ours = [evaluate(task, team, None, episodes=1, seed=k, max_steps=STEPS).returns[0] for k in (0, 1)]
    theirs = [torchrl_mappo.own_evaluation(task, policy, k, 1, max_steps=STEPS)[0] for k in (0, 1)]
    np.testing.assert_allclose(ours, theirs, **EPISODE_RETURN)
    assert np.ptp(ours) > 0


def test_a_recurrent_torchrl_team_remembers(task, torchrl_modules_team):
    """The GRU state the team carries is what makes step 1's action: a different observation at step 0
    (the same at step 1) moves it; the episode-start flag is set at step 0 and cleared after."""
    team = load_agents(f"torchrl:{torchrl_modules_team[0]}", task)
    g = torch.Generator().manual_seed(0)
    o0, o1 = torch.randn(1, task.obs_dim, generator=g), torch.randn(1, task.obs_dim, generator=g)
    h0 = team.initial_memory(1)
    assert h0[0, 0] == 1.0 and h0[0, 17] == 1.0 and h0[:, 1:17].abs().max() == 0
    with torch.no_grad():
        _, h1 = team.step(o0, h0)
        _, h1_other = team.step(o0 + 0.5, h0)
        a1, a1_other = team.step(o1, h1)[0], team.step(o1, h1_other)[0]
    assert h1[0, 0] == 0.0 and h1[:, 1:17].abs().max() > 0
    assert (a1 - a1_other).abs().max() > 1e-4


def test_a_skrl_team_returns_what_skrl_returns(task, skrl_team):
    path, agent = skrl_team
    team = load_agents(f"skrl:{path}", task)
    assert team.differentiable and team.stochastic
    ours = [evaluate(task, team, None, episodes=1, seed=k, max_steps=STEPS).returns[0] for k in (0, 1)]
    theirs = [skrl_ippo.own_evaluation(task, agent, k, 1, max_steps=STEPS)[0] for k in (0, 1)]
    np.testing.assert_allclose(ours, theirs, **EPISODE_RETURN)
    assert np.ptp(ours) > 0


@pytest.mark.parametrize("kind", ["torchrl", "torchrl-gru", "skrl"])
def test_gradient_attacks_run_on_library_teams(task, torchrl_team, torchrl_modules_team, skrl_team, kind):
    path = {"torchrl": torchrl_team, "torchrl-gru": torchrl_modules_team, "skrl": skrl_team}[kind][0]
    team = load_agents(f"{kind.split('-')[0]}:{path}", task)
    clean = evaluate(task, team, None, episodes=1, seed=0, max_steps=20, record=True)
    res = evaluate(task, team, make_attack("mad", task, team=team, eps=0.1, victims=(0,)), episodes=1, seed=0,
                   max_steps=20, record=True)  # fmt: skip
    assert np.nanmax(res.budget_violation) <= 1e-9 and np.nanmax(res.norms["linf"]) > 0.09
    assert np.nanmean(res.objective) > 1e-4  # MAD moved the victim's action: the gradient reached the observation
    assert not np.array_equal(res.traces["action"], clean.traces["action"])


def test_a_sampling_skrl_team_is_reproducible(task, skrl_team):
    from cmba_opt.agents import Team

    base = load_agents(f"skrl:{skrl_team[0]}", task)
    sampling = Team(task, list(base.actors), meta=base.meta, mode="sample")
    a = evaluate(task, sampling, None, episodes=2, seed=0, max_steps=40).returns
    np.testing.assert_array_equal(a, evaluate(task, sampling, None, episodes=2, seed=0, max_steps=40).returns)
    assert np.abs(a - evaluate(task, base, None, episodes=2, seed=0, max_steps=40).returns).max() > 1e-3


def test_library_teams_refused_in_one_line(task, torchrl_team, skrl_team, tmp_path, capsys):
    from tensordict.nn import TensorDictModule
    from torch import nn
    from torchrl.modules import MultiAgentMLP

    net = MultiAgentMLP(n_agent_inputs=12, n_agent_outputs=3, n_agents=2, centralised=True, share_params=True, depth=1,
                        num_cells=8)  # fmt: skip
    central = TensorDictModule(net, in_keys=[("agent", "observation")], out_keys=[("agent", "action")])
    torch.save(central, tmp_path / "central.pt")
    with pytest.raises(CmbaError, match="centralised"):
        load_agents(f"torchrl:{tmp_path / 'central.pt'}", task)
    stranger = TensorDictModule(nn.Linear(12, 3), in_keys=[("agent", "observation"), ("agent", "context")],
                                out_keys=[("agent", "action")])  # fmt: skip
    torch.save(stranger, tmp_path / "stranger.pt")
    with pytest.raises(CmbaError, match="neither its groups' observations"):
        load_agents(f"torchrl:{tmp_path / 'stranger.pt'}", task)
    with pytest.raises(CmbaError, match="trained with task"):
        load_agents(f"torchrl:{torchrl_team[0]}", get_task("Walker2d-2x3"))
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "agent.pt").write_bytes(skrl_team[0].read_bytes())
    with pytest.raises(CmbaError, match="policy class"):
        load_agents(f"skrl:{bare / 'agent.pt'}", task)
    for spec in (f"torchrl:{tmp_path / 'central.pt'}", f"skrl:{bare / 'agent.pt'}", "torchrl:/no/such/file.pt"):
        assert main(["evaluate", "--task", HC, "--agents", spec, "--episodes", "1", "--max-steps", "5"]) == 2
        err = [line for line in capsys.readouterr().err.strip().splitlines() if "Warning" not in line]
        assert len(err) == 1 and err[0].startswith("cmba: error:")


def test_cmba_evaluate_says_how_a_library_team_acts(task, skrl_team, capsys):
    spec = f"skrl:{skrl_team[0]}"
    runs = {}
    for act in ("mean", "sample"):
        assert main(["evaluate", "--task", HC, "--agents", spec, "--act", act, "--episodes", "2", "--max-steps", "30",
                     "--json", "--no-progress"]) == 0  # fmt: skip
        out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert out["team_acts_by"] == act
        runs[act] = out["returns"]
    assert runs["mean"] != runs["sample"]
