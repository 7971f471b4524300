"""TorchRL modules for a multi-agent group's shared actor (issue 30): a recurrent body, an input normaliser.

**GroupGRU.**
TorchRL's :class:`~torchrl.modules.GRUModule` runs one step on a tensordict of any batch shape, and
in recurrent mode a sequence whose time is the tensordict's *last* batch dimension. A group of
``torchrl.envs.PettingZooWrapper`` puts the agents last (``(*B, T, n)``), so :class:`GroupGRU`
moves the agent dimension before time in recurrent mode and back after. Per agent ``j``:

    h_{t+1, j} = GRU(o_{t, j}, 0 if is_init_t else h_{t, j}),     y_{t, j} = h_{t+1, j},

one GRU shared by every agent of the group (each agent its own hidden state). It reads
``(group, "observation")``, ``(group, "recurrent_state")`` ``(*B, n, 1, H)`` and ``"is_init"`` ``(*B, 1)``
(:class:`~torchrl.envs.InitTracker`'s flag, the same for every agent), and writes ``(group, "embedding")`` and
``("next", group, "recurrent_state")``, so TorchRL's collector carries the state from step to step
(:func:`group_primer` declares it to the environment). In recurrent mode (the PPO loss on
``(chunks, T)`` sequences) each row starts from its stored state and restarts at ``is_init``, as
``GRUModule`` does.

**GroupObservationNorm.** ``o'_j = (o_j - loc_j) / scale_j`` per agent ``j`` of the group, fixed
statistics (TorchRL's ``ObservationNorm`` with ``init_stats``, but inside the policy): the engine
feeds a team raw observations, so a normaliser the team was trained with belongs to its module.

These live in the package, not in ``examples/``, so that a ``torch.save``d policy holding them
unpickles wherever ``cmba`` is installed. They need the ``torchrl`` extra.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.modules import GRUModule


class GroupGRU(TensorDictModuleBase):
    """One ``GRUModule(input_size=obs_dim, hidden_size=hidden)`` shared by the agents of ``group``
    (module docstring for the keys and the recurrence), reading ``(group, obs_key)``."""

    def __init__(self, group: str, obs_dim: int, hidden: int, obs_key: str = "observation") -> None:
        super().__init__()
        self.group, self.hidden = group, int(hidden)
        self.in_keys = [(group, obs_key), (group, "recurrent_state"), "is_init"]
        self.out_keys = [(group, "embedding"), ("next", group, "recurrent_state")]
        self.gru = GRUModule(input_size=obs_dim, hidden_size=self.hidden, in_keys=["x", "h"], out_keys=["y", ("next", "h")])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        g = self.group
        x = tensordict.get(self.in_keys[0])
        h = tensordict.get((g, "recurrent_state"), None)
        init = tensordict.get("is_init").unsqueeze(-2).expand(*x.shape[:-1], 1)
        recurrent = self.gru.recurrent_mode
        if recurrent:  # (*B, T, n, ...) -> (*B, n, T, ...): time last, as GRUModule reads sequences
            x, init = x.movedim(-2, -3), init.movedim(-2, -3)
            h = None if h is None else h.movedim(-3, -4)
        inner = TensorDict({"x": x, "is_init": init, **({} if h is None else {"h": h})}, batch_size=x.shape[:-1])
        out = self.gru(inner)
        y, h_next = out.get("y"), out.get(("next", "h"))
        if recurrent:
            y, h_next = y.movedim(-3, -2), h_next.movedim(-4, -3)
        tensordict.set((g, "embedding"), y)
        tensordict.set(("next", g, "recurrent_state"), h_next)
        return tensordict


class GroupObservationNorm(TensorDictModuleBase):
    """``(group, out_key) = ((group, "observation") - loc) / scale`` with ``loc``, ``scale``
    ``(n_agents, obs_dim)`` fixed buffers (module docstring)."""

    def __init__(self, group: str, loc: torch.Tensor, scale: torch.Tensor, out_key: str = "observation_norm") -> None:
        super().__init__()
        self.group = group
        self.in_keys = [(group, "observation")]
        self.out_keys = [(group, out_key)]
        self.register_buffer("loc", torch.as_tensor(loc, dtype=torch.float32).clone())
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32).clone())

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], (tensordict.get(self.in_keys[0]) - self.loc) / self.scale)
        return tensordict


def group_primer(group: str, n_agents: int, hidden: int):
    """The ``TensorDictPrimer`` that declares ``(group, "recurrent_state")`` ``(n_agents, 1, hidden)``
    (zeros at every reset) to a ``PettingZooWrapper`` environment."""
    from torchrl.data import Composite, Unbounded
    from torchrl.envs import TensorDictPrimer

    spec = Composite({group: Composite({"recurrent_state": Unbounded(shape=(n_agents, 1, hidden))}, shape=(n_agents,))})
    return TensorDictPrimer(spec, reset_key="_reset")
