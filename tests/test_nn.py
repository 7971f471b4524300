"""The shared MLP: normalisation, safetensors I/O with sidecar checks, CasADi export."""

from __future__ import annotations

import json

import casadi as ca
import numpy as np
import pytest
import torch

from cmba_opt.agents import Team, load_agents
from cmba_opt.errors import CmbaError
from cmba_opt.nn import MLP, load_models, save_models
from cmba_opt.tasks import get_task


@pytest.mark.parametrize("out_act", ["identity", "tanh", "softmax"])
def test_casadi_export_matches_torch(out_act):
    torch.manual_seed(0)
    m = MLP(5, 3, (16, 16), "relu", out_act)
    m.set_normalization(np.arange(5.0), np.linspace(0.5, 2, 5), np.ones(3), 2 * np.ones(3))
    x = np.random.default_rng(0).normal(size=5)
    xs = ca.SX.sym("x", 5)
    f = ca.Function("f", [xs], [m.to_casadi(xs)])
    got = np.asarray(f(x)).reshape(-1)
    want = m(torch.tensor(x, dtype=torch.float32)).detach().numpy()
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_save_load_roundtrip_and_sidecar(tmp_path):
    m = MLP(4, 2, (8,), "tanh", "identity")
    m.set_normalization(in_mean=np.ones(4))
    save_models(tmp_path / "m", {"net": m}, {"task": "X", "kind": "test"})
    side = json.loads((tmp_path / "m.json").read_text())
    assert side["task"] == "X" and side["models"]["net"]["hidden"] == [8]
    models, meta = load_models(tmp_path / "m", expect={"task": "X"})
    x = torch.randn(3, 4)
    torch.testing.assert_close(models["net"](x), m(x))
    with pytest.raises(CmbaError, match="made for task='X'"):
        load_models(tmp_path / "m", expect={"task": "Y"})


def test_a_dot_in_a_stem_is_part_of_its_name(tmp_path):
    """``critic-eps0.1`` saves to ``critic-eps0.1.{safetensors,json}`` (not ``critic-eps0.*``, where
    ``critic-eps0.2`` would overwrite it), and loads by its stem or either file's name."""
    a, b = MLP(4, 2, (8,), "tanh", "identity"), MLP(4, 2, (8,), "tanh", "identity")
    save_models(tmp_path / "q-0.1", {"net": a}, {"task": "X"})
    save_models(tmp_path / "q-0.2", {"net": b}, {"task": "X"})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["q-0.1.json", "q-0.1.safetensors", "q-0.2.json",
                                                           "q-0.2.safetensors"]  # fmt: skip
    x = torch.randn(3, 4)
    for spec in ("q-0.1", "q-0.1.safetensors", "q-0.1.json"):
        torch.testing.assert_close(load_models(tmp_path / spec)[0]["net"](x), a(x))


def test_team_checkpoint_is_refused_for_another_task(tmp_path):
    ant = get_task("Ant-4x2")
    team = Team.random(ant, seed=5)
    team.save(tmp_path / "team")
    back = load_agents(str(tmp_path / "team"), ant)
    obs = torch.randn(2, ant.obs_dim)
    torch.testing.assert_close(back(obs), team(obs))
    with pytest.raises(CmbaError, match="Ant-4x2"):
        load_agents(str(tmp_path / "team"), get_task("HalfCheetah-2x3"))
    with pytest.raises(CmbaError, match="neither"):
        load_agents(str(tmp_path / "nothing"), ant)


def test_random_team_is_deterministic_and_acts_in_bounds():
    t = get_task("HalfCheetah-6x1")
    a, b = Team.random(t, seed=1), Team.random(t, seed=1)
    obs = torch.randn(4, t.obs_dim) * 10
    torch.testing.assert_close(a(obs), b(obs))
    assert a(obs).shape == (4, t.act_dim) and float(a(obs).abs().max()) <= 1.0
