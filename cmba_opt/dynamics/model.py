"""The learned dynamics model f_d(s, a) -> s' (paper Section 3.2, eq. (4), Algorithm 2).

    f_d(s, a) = s + g([s, a])      (predict_delta=True, the default)
    f_d(s, a) = g([s, a])          (predict_delta=False, the paper's plain form)

``g`` is the shared :class:`cmba_opt.nn.MLP` (paper: 3 hidden layers of 1000 ReLU units) with the
input normalisation (per-dimension mean/std of ``[s, a]``) and output normalisation (mean/std of
the target, ``s' - s`` or ``s'``) inside the model. Predicting the difference is the default because
it is better on the target indices the attack uses: on HalfCheetah-2x3 after one epoch on the same
data, target nmse 0.0028 (delta) against 0.0047 (absolute), with all-dimension nmse 0.0242 against
0.0228 (``docs/dynamics.md``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from cmba_opt.errors import CmbaError
from cmba_opt.nn import MLP, load_models, save_models, sidecar_path
from cmba_opt.tasks import TaskSpec

PAPER_HIDDEN = (1000, 1000, 1000)


class DynamicsModel(nn.Module):
    """``f_d(s, a)`` on batches: ``s`` ``(B, S)``, ``a`` ``(B, A)`` -> ``(B, S)``."""

    def __init__(
        self,
        state_dim: int,
        act_dim: int,
        hidden: Sequence[int] = PAPER_HIDDEN,
        predict_delta: bool = True,
        task: str | None = None,
        meta: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        self.state_dim, self.act_dim = int(state_dim), int(act_dim)
        self.predict_delta = bool(predict_delta)
        self.task_name = task
        self.net = MLP(self.state_dim + self.act_dim, self.state_dim, hidden, activation="relu")
        self.meta = dict(meta or {})

    @classmethod
    def for_task(cls, task: TaskSpec, hidden: Sequence[int] = PAPER_HIDDEN, predict_delta: bool = True) -> DynamicsModel:
        return cls(task.state_dim, task.act_dim, hidden, predict_delta, task=task.name)

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        out = self.net(torch.cat([s, a], dim=-1))
        return s + out if self.predict_delta else out

    def to_casadi(self, s, a):
        """``f_d(s, a)`` on CasADi column vectors (``MX``/``SX``)."""
        import casadi as ca

        out = self.net.to_casadi(ca.vertcat(s, a))
        return s + out if self.predict_delta else out

    def save(self, path: str | Path, meta: dict[str, Any] | None = None, dtype: torch.dtype = torch.float32) -> Path:
        info = {
            **self.meta,
            **(meta or {}),
            "kind": "dynamics",
            "task": self.task_name,
            "state_dim": self.state_dim,
            "act_dim": self.act_dim,
            "predict_delta": self.predict_delta,
        }
        return save_models(path, {"f": self.net}, info, dtype=dtype)

    @classmethod
    def load(cls, path: str | Path, task: TaskSpec) -> DynamicsModel:
        models, meta = load_models(path, expect={"kind": "dynamics", "task": task.name})
        if meta.get("state_dim") != task.state_dim or meta.get("act_dim") != task.act_dim:
            raise CmbaError(
                f"dynamics model {path} maps ({meta.get('state_dim')}, {meta.get('act_dim')}) but {task.name} has "
                f"state {task.state_dim} and joint action {task.act_dim}"
            )
        net = models["f"]
        model = cls(task.state_dim, task.act_dim, net.hidden, meta["predict_delta"], task=task.name, meta=meta)
        model.net = net
        model.requires_grad_(False)
        model.eval()
        return model


def load_dynamics(spec: str, task: TaskSpec, device: str | None = None) -> DynamicsModel:
    """``zoo`` (the shipped model of the task) or a checkpoint path, on ``device`` (default cpu)."""
    model = _load(spec, task)
    if device not in (None, "cpu"):
        from cmba_opt.device import resolve_device

        model = model.to(resolve_device(device))
    return model


def _load(spec: str, task: TaskSpec) -> DynamicsModel:
    from cmba_opt.agents.zoo import zoo_path

    if spec == "zoo":
        return DynamicsModel.load(zoo_path(task, "dynamics"), task)
    path = Path(spec)
    if not sidecar_path(path).exists():
        raise CmbaError(f"--dynamics {spec!r} is neither 'zoo' nor an existing checkpoint (.safetensors + .json)")
    return DynamicsModel.load(path, task)
