"""A team of decentralised actors: agent i acts with pi_i(o_i), an MLP with tanh output.

The team works on the concatenated observation ``o = (o_1, ..., o_n)`` of shape ``(B, sum d_i)``
(agent slices from :attr:`TaskSpec.obs_slices`) and returns the joint action ``(B, sum m_i)``;
both directions are differentiable, which is what the attacks need.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cmba_opt.device import module_device
from cmba_opt.errors import CmbaError
from cmba_opt.nn import MLP, load_models, save_models
from cmba_opt.tasks import TaskSpec

ACTION_LOW, ACTION_HIGH = -1.0, 1.0  # every MaMuJoCo paper task acts in [-1, 1]


def make_actor(obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256)) -> MLP:
    return MLP(obs_dim, act_dim, hidden, activation="relu", output_activation="tanh")


class Team(nn.Module):
    """One actor per agent, ordered as ``task.agents``.

    The engine's own actors are :class:`~cmba_opt.nn.MLP` s; a team trained elsewhere brings any
    torch modules (:mod:`cmba_opt.agents.outside`), each checked here to map ``(B, d_i)`` to
    ``(B, m_i)``. :attr:`differentiable` says whether gradients flow from the actions back to the
    observations (what the gradient attacks need); :attr:`exportable` whether every actor is an
    MLP of the engine (what the CasADi backend and :meth:`save` need).
    """

    def __init__(self, task: TaskSpec, actors: Sequence[nn.Module], meta: dict[str, Any] | None = None) -> None:
        super().__init__()
        if len(actors) != task.n_agents:
            raise CmbaError(f"{task.name} has {task.n_agents} agents but {len(actors)} actors were given")
        for i, (a, d, m) in enumerate(zip(actors, task.obs_dims, task.act_dims)):
            if not isinstance(a, nn.Module):
                raise CmbaError(f"actor {i} is a {type(a).__name__}, not a torch module")
            if isinstance(a, MLP):
                shape = (a.in_dim, a.out_dim)
            else:
                shape = (d, _probe_out_dim(a, i, d))
            if shape != (d, m):
                raise CmbaError(
                    f"actor {i} maps {shape[0]} -> {shape[1]}, but agent {i} of {task.name} observes {d} and acts {m}"
                )
        self.task = task
        self.actors = nn.ModuleList(actors)
        self.meta = dict(meta or {})
        self.requires_grad_(False)
        self.eval()
        self.exportable = all(isinstance(a, MLP) for a in actors)
        self.differentiable = all(_is_differentiable(a, d) for a, d in zip(actors, task.obs_dims))

    @classmethod
    def random(cls, task: TaskSpec, seed: int = 0, hidden: Sequence[int] = (256, 256)) -> Team:
        """Untrained actors with weights drawn from torch's default init under ``seed``."""
        g = torch.random.fork_rng(devices=[])
        with g:
            torch.manual_seed(seed)
            actors = [make_actor(d, m, hidden) for d, m in zip(task.obs_dims, task.act_dims)]
        return cls(task, actors, meta={"kind": "random", "seed": seed})

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Joint action ``a = (pi_1(o_1), ..., pi_n(o_n))`` for a batch ``obs`` of shape ``(B, D)``."""
        return torch.cat([actor(obs[..., sl]) for actor, sl in zip(self.actors, self.task.obs_slices)], dim=-1)

    def actions_of(self, obs: torch.Tensor, agents: Sequence[int]) -> torch.Tensor:
        """``(pi_i(o_i))_{i in agents}`` concatenated in the order of ``agents``: the columns of those
        agents in ``self(obs)``, the same numbers, without running (or differentiating) the other actors."""
        sl = self.task.obs_slices
        return torch.cat([self.actors[i](obs[..., sl[i]]) for i in agents], dim=-1)

    @torch.no_grad()
    def act_numpy(self, obs: np.ndarray) -> np.ndarray:
        return self(torch.as_tensor(obs, dtype=torch.float32, device=self.device)).cpu().numpy()

    @property
    def device(self) -> torch.device:
        """The device the actors live on (``to(device)`` moves them)."""
        return module_device(self)

    def save(self, path: str | Path, meta: dict[str, Any] | None = None) -> Path:
        if not self.exportable:
            raise CmbaError("this team's actors are not the engine's MLPs: it cannot be saved as a cmba checkpoint "
                            "(keep its own files; cmba_opt.agents.outside.export_torchscript writes TorchScript)")  # fmt: skip
        info = {
            "kind": "team",
            "task": self.task.name,
            "agent_obsk": self.task.agent_obsk,
            "obs_dims": list(self.task.obs_dims),
            "act_dims": list(self.task.act_dims),
            **self.meta,
            **(meta or {}),
        }
        info["kind"] = "team"
        return save_models(path, {f"actor_{i}": a for i, a in enumerate(self.actors)}, info)

    @classmethod
    def load(cls, path: str | Path, task: TaskSpec) -> Team:
        models, meta = load_models(path, expect={"kind": "team", "task": task.name, "agent_obsk": task.agent_obsk})
        actors = [models[f"actor_{i}"] for i in range(task.n_agents) if f"actor_{i}" in models]
        return cls(task, actors, meta=meta)


def actions_of(team, obs: torch.Tensor, agents: Sequence[int]) -> torch.Tensor:
    """The columns of ``agents`` (in that order) of the joint action ``team(obs)``: a :class:`Team`
    runs only those actors (:meth:`Team.actions_of`); any other team-like object (a ``task`` and a
    differentiable call, e.g. :class:`~cmba_opt.agents.adversary.AdversaryInSeat`) runs whole and is sliced."""
    if isinstance(team, Team):
        return team.actions_of(obs, agents)
    sl = team.task.act_slices
    return team(obs)[..., [c for i in agents for c in range(sl[i].start, sl[i].stop)]]


def _probe_out_dim(actor: nn.Module, i: int, d: int) -> int:
    """The action width of ``actor`` on a batch of two zero observations of width ``d``."""
    try:
        with torch.no_grad():
            out = actor(torch.zeros(2, d))
    except Exception as exc:  # a foreign module: any failure on the task's shape is a layout mismatch
        raise CmbaError(f"actor {i} fails on a (2, {d}) observation batch, the layout of agent {i} "
                        f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None  # fmt: skip
    if not torch.is_tensor(out) or out.ndim != 2 or out.shape[0] != 2:
        got = tuple(out.shape) if torch.is_tensor(out) else type(out).__name__
        raise CmbaError(f"actor {i} returns {got} for a (2, {d}) observation batch; expected (2, m) actions")
    return int(out.shape[1])


def _is_differentiable(actor: nn.Module, d: int) -> bool:
    """Whether the action of ``actor`` carries a gradient back to its observation (a torch graph)."""
    x = torch.zeros(1, d, requires_grad=True)
    try:
        with torch.enable_grad():
            out = actor(x)
    except Exception:
        return False
    return torch.is_tensor(out) and out.requires_grad
