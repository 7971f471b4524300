"""A team trained outside the engine's format, as a user brings it: plain ``torch.nn.Sequential``
actors, here holding the zoo team's weights, loaded through a factory.

    cmba evaluate --task HalfCheetah-2x3 --agents examples.sequential_team:make_team --attack cmba ...

(run from the repository root, so that ``examples`` is importable). ``make_team(task)`` returns
one module per agent and the observation layout the team was trained with; the engine checks both.
``make_detached_team`` is the same policy behind a ``.detach()`` and ``make_numpy_team`` as plain numpy
functions: gradient attacks refuse both, the noise attacks run.
"""

from __future__ import annotations

import torch
from safetensors.torch import load_file
from torch import nn

from cmba_opt.agents import zoo_path
from cmba_opt.agents.outside import task_layout
from cmba_opt.nn import weights_path


class Standardize(nn.Module):
    """``(x - mean) / std``: the observation normaliser the actor was trained with."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("mean", mean)
        self.register_buffer("std", std)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


class Detached(nn.Module):
    """The wrapped policy's action with its gradient cut (as a numpy or non-torch policy would be)."""

    def __init__(self, inner: nn.Module) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.inner(x).detach()


def _actor(w: dict[str, torch.Tensor], i: int) -> nn.Sequential:
    p = f"actor_{i}."
    n_layers = len({k.split(".")[2] for k in w if k.startswith(p + "layers.")})
    mods: list[nn.Module] = [Standardize(w[p + "in_mean"], w[p + "in_std"])]
    for k in range(n_layers):
        weight, bias = w[f"{p}layers.{k}.weight"], w[f"{p}layers.{k}.bias"]
        lin = nn.Linear(weight.shape[1], weight.shape[0])
        lin.load_state_dict({"weight": weight, "bias": bias})
        mods += [lin, nn.ReLU() if k < n_layers - 1 else nn.Tanh()]
    return nn.Sequential(*mods)


def make_team(task) -> dict:
    """The zoo team of ``task`` as ``nn.Sequential`` actors, with the layout it was trained on."""
    w = load_file(str(weights_path(zoo_path(task, "agents"))))
    return {"actors": [_actor(w, i) for i in range(task.n_agents)], "layout": task_layout(task)}


def make_detached_team(task) -> list[nn.Module]:
    """The same actors, non-differentiable."""
    return [Detached(a) for a in make_team(task)["actors"]]


def make_numpy_team(task) -> list:
    """The same policy as plain numpy functions (a non-torch policy): it runs the noise attacks only."""
    actors = make_team(task)["actors"]

    def as_numpy(actor):
        def act(obs):
            with torch.no_grad():
                return actor(torch.as_tensor(obs)).numpy()

        return act

    return [as_numpy(a) for a in actors]
