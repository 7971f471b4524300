"""Actors as people train them (issue 30): recurrent, stochastic and parameter-shared policies.

Each is one agent's torch module that :class:`~cmba_opt.agents.team.Team` takes beside the engine's
MLPs; the loaders of outside teams (:mod:`cmba_opt.agents.outside`) build them around a library's
networks.

- **Recurrent** (:class:`GRUActor`, or any module with ``memory_dim = h > 0``): ``forward(o, h) ->
  (a, h')``, ``initial_memory(B)`` (zeros unless it says otherwise). An LSTM packs ``(h, c)`` into
  one memory of width ``2 h``.
- **Stochastic** (:class:`GaussianActor`, or any module with ``sample(o, z) -> a``): ``forward`` is the
  mean (what attacks optimise through), ``sample`` the action a team in ``mode = "sample"`` takes
  with standard normal noise ``z`` drawn from the episode's generator (a Gaussian head:
  ``clip(mu(o) + std * z, -1, 1)``).
- **Parameter-shared** (:class:`SharedActor`): one network ``g`` for every agent, agent ``i`` acting
  with ``a_i = g(pad(o_i), e_i)[:m_i]``: its observation zero-padded at the end to the common width
  ``P``, the one-hot id ``e_i`` of length ``n`` appended, the first ``m_i`` outputs kept.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from cmba_opt.errors import CmbaError


class GRUActor(nn.Module):
    """``z = relu(W_in o + b)``, ``h' = GRUCell(z, h)``, ``a = tanh(W_out h' + c)``: a recurrent
    policy whose memory ``h`` ``(B, memory_dim)`` starts at zero."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 64, memory_dim: int = 64) -> None:
        super().__init__()
        self.memory_dim = int(memory_dim)
        self.encoder = nn.Linear(obs_dim, hidden)
        self.cell = nn.GRUCell(hidden, self.memory_dim)
        self.head = nn.Linear(self.memory_dim, act_dim)

    def initial_memory(self, batch: int) -> torch.Tensor:
        return torch.zeros(batch, self.memory_dim, device=self.head.weight.device)

    def forward(self, obs: torch.Tensor, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.cell(torch.relu(self.encoder(obs)), memory)
        return torch.tanh(self.head(h)), h


class GaussianActor(nn.Module):
    """A Gaussian policy ``N(mean(o), diag(exp(log_std))^2)`` with a state-independent ``log_std``
    (MAPPO's and IPPO's head): ``forward`` is the mean, recurrent when ``mean`` is."""

    def __init__(self, mean: nn.Module, log_std: torch.Tensor) -> None:
        super().__init__()
        self.mean = mean
        self.log_std = nn.Parameter(torch.as_tensor(log_std, dtype=torch.float32).reshape(-1).clone(),
                                    requires_grad=False)  # fmt: skip
        self.memory_dim = int(getattr(mean, "memory_dim", 0))
        if self.memory_dim and hasattr(mean, "initial_memory"):
            self.initial_memory = mean.initial_memory

    def forward(self, obs: torch.Tensor, *memory: torch.Tensor) -> Any:
        return self.mean(obs, *memory)

    def action_std(self, obs: torch.Tensor, *memory: torch.Tensor) -> torch.Tensor:
        """``std = exp(log_std)`` ``(B, m)``."""
        return self.log_std.exp().to(obs.dtype).expand(obs.shape[0], -1)

    def sample(self, obs: torch.Tensor, noise: torch.Tensor, *memory: torch.Tensor) -> torch.Tensor:
        """``clip(mean(o) + std * z, -1, 1)`` for standard normal ``z`` ``(B, m)``."""
        out = self.mean(obs, *memory)
        mean = out[0] if self.memory_dim else out
        return (mean + self.action_std(obs) * noise).clamp(-1.0, 1.0)


class SharedActor(nn.Module):
    """Agent ``agent`` of ``n_agents`` through the shared network ``net`` (module docstring):
    ``a_i = net(concat(pad_P(o_i), onehot_n(i)))[:, :act_dim]``; recurrent when ``net`` is."""

    def __init__(self, net: nn.Module, agent: int, n_agents: int, obs_pad: int, obs_dim: int, act_dim: int,
                 net_act_dim: int | None = None) -> None:  # fmt: skip
        super().__init__()
        if obs_dim > obs_pad:
            raise CmbaError(f"agent {agent} observes {obs_dim} values, more than the shared network's padded width "
                            f"{obs_pad}: the team was trained for another task or agent_obsk")  # fmt: skip
        self.net, self.agent, self.n_agents = net, int(agent), int(n_agents)
        self.obs_pad, self.obs_dim, self.act_dim = int(obs_pad), int(obs_dim), int(act_dim)
        self.net_act_dim = int(act_dim if net_act_dim is None else net_act_dim)  # the shared network's output width
        self.register_buffer("agent_id", torch.eye(n_agents)[agent], persistent=False)
        self.memory_dim = int(getattr(net, "memory_dim", 0))
        self.stochastic = is_stochastic(net)
        if self.memory_dim and hasattr(net, "initial_memory"):
            self.initial_memory = net.initial_memory

    def net_input(self, obs: torch.Tensor) -> torch.Tensor:
        """``concat(pad_P(o_i), e_i)`` ``(B, P + n)``."""
        pad = obs.new_zeros(obs.shape[0], self.obs_pad - self.obs_dim)
        return torch.cat([obs, pad, self.agent_id.to(obs.dtype).expand(obs.shape[0], -1)], dim=-1)

    def forward(self, obs: torch.Tensor, *memory: torch.Tensor) -> Any:
        out = self.net(self.net_input(obs), *memory)
        if self.memory_dim:
            a, h = out
            return a[:, : self.act_dim], h
        return out[:, : self.act_dim]

    def sample(self, obs: torch.Tensor, noise: torch.Tensor, *memory: torch.Tensor) -> torch.Tensor:
        """The shared network's sample, the agent's noise zero-padded to the network's action width."""
        z = torch.cat([noise, noise.new_zeros(noise.shape[0], self.net_act_dim - self.act_dim)], dim=-1)
        return self.net.sample(self.net_input(obs), z, *memory)[:, : self.act_dim]


def is_stochastic(actor: nn.Module) -> bool:
    """Whether ``actor`` has an action noise: its ``stochastic`` flag, else whether it has ``sample``."""
    return bool(getattr(actor, "stochastic", hasattr(actor, "sample")))


def shared_team_actors(net: nn.Module, obs_dims, act_dims, obs_pad: int | None = None) -> list[SharedActor]:
    """One :class:`SharedActor` per agent of the shared ``net``; ``obs_pad`` defaults to the widest
    observation."""
    n = len(obs_dims)
    pad = max(obs_dims) if obs_pad is None else int(obs_pad)
    return [SharedActor(net, i, n, pad, d, m, max(act_dims)) for i, (d, m) in enumerate(zip(obs_dims, act_dims))]
