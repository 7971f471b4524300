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

from cmba_opt.errors import CmbaError
from cmba_opt.nn import MLP, load_models, save_models
from cmba_opt.tasks import TaskSpec

ACTION_LOW, ACTION_HIGH = -1.0, 1.0  # every MaMuJoCo paper task acts in [-1, 1]


def make_actor(obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256)) -> MLP:
    return MLP(obs_dim, act_dim, hidden, activation="relu", output_activation="tanh")


class Team(nn.Module):
    """One actor per agent, ordered as ``task.agents``."""

    def __init__(self, task: TaskSpec, actors: Sequence[MLP], meta: dict[str, Any] | None = None) -> None:
        super().__init__()
        if len(actors) != task.n_agents:
            raise CmbaError(f"{task.name} has {task.n_agents} agents but {len(actors)} actors were given")
        for i, (a, d, m) in enumerate(zip(actors, task.obs_dims, task.act_dims)):
            if a.in_dim != d or a.out_dim != m:
                raise CmbaError(
                    f"actor {i} maps {a.in_dim} -> {a.out_dim}, but agent {i} of {task.name} observes {d} and acts {m}"
                )
        self.task = task
        self.actors = nn.ModuleList(actors)
        self.meta = dict(meta or {})
        self.requires_grad_(False)
        self.eval()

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

    @torch.no_grad()
    def act_numpy(self, obs: np.ndarray) -> np.ndarray:
        return self(torch.as_tensor(obs, dtype=torch.float32)).numpy()

    def save(self, path: str | Path, meta: dict[str, Any] | None = None) -> Path:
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
