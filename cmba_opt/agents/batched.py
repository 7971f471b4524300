"""Grouped (batched) MLPs: ``G`` independent networks evaluated with one ``baddbmm`` per layer.

A :class:`GroupedMLP` holds ``G`` MLPs of identical layer widths as stacked weights
``W_k`` of shape ``(G, in_k, out_k)`` and biases ``(G, 1, out_k)``; on an input ``x`` of shape
``(G, B, in)`` it computes, for every group ``g`` at once,

    h_{k+1}[g] = act(h_k[g] @ W_k[g] + b_k[g]),

so the per-op overhead of ``G`` small networks is paid once. It is used for

* the ``n`` decentralised actors: observations are zero-padded to ``max_i d_i`` and actions to
  ``max_i m_i``; the padded input rows of ``W_0`` only ever see zeros, so they get no gradient and
  slicing them away gives back exactly the per-agent actor (:meth:`BatchedActors.to_mlps`);
* the twin critics of TD3 (``G = 2``, both fed the same state-action batch).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from cmba_opt.agents.team import make_actor
from cmba_opt.nn import MLP
from cmba_opt.tasks import TaskSpec


class GroupedMLP(nn.Module):
    """``G`` ReLU MLPs with stacked weights (see module docstring); output ``identity`` or ``tanh``."""

    def __init__(
        self, groups: int, in_dim: int, out_dim: int, hidden: Sequence[int], output_activation: str = "identity"
    ):
        super().__init__()
        self.groups, self.in_dim, self.out_dim = int(groups), int(in_dim), int(out_dim)
        self.hidden = tuple(int(h) for h in hidden)
        self.output_activation = output_activation
        dims = (self.in_dim, *self.hidden, self.out_dim)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in zip(dims[:-1], dims[1:]):
            # torch.nn.Linear's default init: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weight and bias.
            bound = 1.0 / math.sqrt(a)
            self.weights.append(nn.Parameter(torch.empty(self.groups, a, b).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(self.groups, 1, b).uniform_(-bound, bound)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: ``(G, B, in)`` -> ``(G, B, out)``."""
        h = x
        last = len(self.weights) - 1
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(b, h, w)
            if k < last:
                h = torch.relu(h)
        if self.output_activation == "tanh":
            h = torch.tanh(h)
        return h


class BatchedActors(nn.Module):
    """All ``n`` actors of a task as one :class:`GroupedMLP` on padded observations.

    Observations are read straight from the global state: MaMuJoCo's ``o_i = s[obs_index_i]``, so
    ``obs(state)`` gathers ``(n, B, max d_i)`` from a state batch ``(B, S)`` (padding reads a zero
    column). ``joint(out)`` packs the padded outputs ``(n, B, max m_i)`` into the joint action
    ``(B, sum m_i)`` ordered as ``task.agents``.
    """

    def __init__(self, task: TaskSpec, hidden: Sequence[int] = (256, 256), actors: Sequence[MLP] | None = None):
        super().__init__()
        self.task = task
        self.hidden = tuple(int(h) for h in hidden)
        n, dmax, mmax = task.n_agents, max(task.obs_dims), max(task.act_dims)
        self.dmax, self.mmax = dmax, mmax
        self.net = GroupedMLP(n, dmax, mmax, self.hidden, output_activation="tanh")
        idx = np.full((n, dmax), task.state_dim, dtype=np.int64)  # index state_dim = the zero column
        for i, oi in enumerate(task.obs_index):
            idx[i, : len(oi)] = oi
        self.register_buffer("obs_idx", torch.as_tensor(idx.reshape(-1)), persistent=False)
        act_idx = np.concatenate([i * mmax + np.arange(m) for i, m in enumerate(task.act_dims)])
        self.register_buffer("act_idx", torch.as_tensor(act_idx), persistent=False)
        if actors is None:
            actors = [make_actor(d, m, self.hidden) for d, m in zip(task.obs_dims, task.act_dims)]
        self.load_mlps(actors)

    # ------------------------------------------------------------ conversion to / from MLPs
    @torch.no_grad()
    def load_mlps(self, actors: Sequence[MLP]) -> None:
        """Copy per-agent actors (``make_actor``) into the stacked weights, zero-padded."""
        for w in self.net.weights:
            w.zero_()
        for b in self.net.biases:
            b.zero_()
        for i, a in enumerate(actors):
            for k, layer in enumerate(a.layers):
                wt = layer.weight.t()  # (in, out)
                self.net.weights[k][i, : wt.shape[0], : wt.shape[1]].copy_(wt)
                self.net.biases[k][i, 0, : wt.shape[1]].copy_(layer.bias)

    @torch.no_grad()
    def to_mlps(self) -> list[MLP]:
        """The per-agent actors (exactly the trained weights) as :class:`MLP` objects for :class:`Team`."""
        out = []
        for i, (d, m) in enumerate(zip(self.task.obs_dims, self.task.act_dims)):
            mlp = make_actor(d, m, self.hidden)
            dims = (d, *self.hidden, m)
            for k, layer in enumerate(mlp.layers):
                w = self.net.weights[k][i, : dims[k], : dims[k + 1]]
                layer.weight.copy_(w.t())
                layer.bias.copy_(self.net.biases[k][i, 0, : dims[k + 1]])
            mlp.eval()
            out.append(mlp)
        return out

    # ------------------------------------------------------------ forward
    def obs(self, state: torch.Tensor) -> torch.Tensor:
        """Padded per-agent observations ``(n, B, max d_i)`` from a state batch ``(B, S)``."""
        ext = torch.cat([state, state.new_zeros(state.shape[0], 1)], dim=1)
        o = ext.index_select(1, self.obs_idx).view(state.shape[0], self.task.n_agents, self.dmax)
        return o.transpose(0, 1)

    def joint(self, out: torch.Tensor) -> torch.Tensor:
        """Joint action ``(B, sum m_i)`` from padded outputs ``(n, B, max m_i)``."""
        b = out.shape[1]
        return out.transpose(0, 1).reshape(b, -1).index_select(1, self.act_idx)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """Joint action ``a = (pi_1(o_1), ..., pi_n(o_n))`` for a state batch ``(B, S)``."""
        return self.joint(self.net(self.obs(state)))


class TwinCritic(nn.Module):
    """``G`` centralised critics ``Q_g(s, a)`` on the global state and joint action, batched."""

    def __init__(self, state_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256), n_critics: int = 2):
        super().__init__()
        self.n_critics = int(n_critics)
        self.net = GroupedMLP(self.n_critics, state_dim + act_dim, 1, hidden)

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``(G, B)`` values for states ``(B, S)`` and joint actions ``(B, A)``, or ``(G, B, S)/(G, B, A)``."""
        x = torch.cat([state, action], dim=-1)
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.n_critics, -1, -1)
        return self.net(x).squeeze(-1)
