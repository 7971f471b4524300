"""The task's reward as a function of the (predicted) global state and the joint action.

The MuJoCo locomotion tasks of MaMuJoCo pay the team (gymnasium v5, the settings of the wrapped
single-agent environment, checked by :func:`check_task_reward`)

    r(s, a, s') = w_f * v_x(s') + h * healthy(s') - c_a ||a||_2^2 - c_c ||f(s')||_2^2

with ``v_x`` the forward velocity column of the state, ``healthy`` the task's termination rule
(Walker2d: torso height in ``(0.8, 2)`` and angle in ``(-1, 1)``; Ant: height in ``[0.2, 1]``;
HalfCheetah never terminates), ``f`` Ant's clipped contact forces (the last 78 state columns). The
true forward reward is the mean x-velocity over the frame, ``(x' - x) / dt``; the state holds the
velocity at the end of the frame, so :func:`reward_error` measures what that costs on real transitions.
An episode ends at the first unhealthy state: :meth:`TaskReward.step` returns ``healthy`` softened by
a sigmoid of the margin (``sharpness`` per unit of the state column) so a gradient sees it coming.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cmba_opt.errors import CmbaError
from cmba_opt.tasks import TaskSpec


@dataclass(frozen=True)
class RewardSpec:
    """The reward terms of one scenario (see module docstring)."""

    velocity: int  # the state column of the forward velocity
    ctrl_cost: float
    healthy_reward: float = 0.0
    # (state column, low, high) of each healthy range; an episode ends when any is left
    healthy: tuple[tuple[int, float, float], ...] = ()
    contact_from: int | None = None  # the first state column of the contact forces
    contact_cost: float = 0.0


REWARD_SPECS: dict[str, RewardSpec] = {
    "Walker2d": RewardSpec(8, 1e-3, 1.0, ((0, 0.8, 2.0), (1, -1.0, 1.0))),
    "HalfCheetah": RewardSpec(8, 0.1),
    "Ant": RewardSpec(13, 0.5, 1.0, ((0, 0.2, 1.0),), contact_from=27, contact_cost=5e-4),
}


@dataclass(frozen=True)
class TaskReward:
    """``r(s, a, s')`` and ``healthy(s')`` of a task, batched in torch (see module docstring)."""

    spec: RewardSpec
    sharpness: float = 50.0

    @staticmethod
    def of(task: TaskSpec, sharpness: float = 50.0) -> TaskReward:
        spec = REWARD_SPECS.get(task.scenario)
        if spec is None or task.state_dim == 0:
            known = ", ".join(REWARD_SPECS)
            raise CmbaError(f"the engine has no reward model of {task.name} (it knows {known}): "
                            "use an attack that needs none (mad, critic, cmba)")  # fmt: skip
        if not np.isfinite(sharpness) or sharpness <= 0:
            raise CmbaError(f"the reward model's sharpness must be > 0, got {sharpness!r}")
        return TaskReward(spec, float(sharpness))

    def step(self, a: torch.Tensor, s_next: torch.Tensor, hard: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """``(r, healthy)`` ``(R,)`` of joint actions ``a`` ``(R, A)`` reaching ``s_next`` ``(R, S)``;
        ``healthy`` in ``[0, 1]`` (``hard``: the indicator itself)."""
        sp = self.spec
        r = s_next[:, sp.velocity] - sp.ctrl_cost * a.pow(2).sum(-1)
        if sp.contact_from is not None:
            r = r - sp.contact_cost * s_next[:, sp.contact_from:].pow(2).sum(-1)
        alive = torch.ones_like(r)
        for col, lo, hi in sp.healthy:
            x = s_next[:, col]
            if hard:
                alive = alive * ((x > lo) & (x < hi)).to(r.dtype)
            else:
                alive = alive * torch.sigmoid(self.sharpness * (x - lo)) * torch.sigmoid(self.sharpness * (hi - x))
        return r + sp.healthy_reward * alive, alive


def reward_error(task: TaskSpec, s: np.ndarray, a: np.ndarray, s_next: np.ndarray, r: np.ndarray) -> dict[str, float]:
    """How well :class:`TaskReward` predicts the true rewards ``r`` ``(N,)`` of real transitions
    ``(s, a, s_next)``: the mean absolute error, the rewards' own std and the R^2."""
    model = TaskReward.of(task)
    with torch.no_grad():
        pred, _ = model.step(torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(s_next, dtype=torch.float64), hard=True)
    err = pred.numpy() - np.asarray(r, dtype=np.float64)
    var = float(np.var(r))
    return {"mae": float(np.abs(err).mean()), "std_reward": float(np.sqrt(var)),
            "r2": float(1.0 - np.mean(err**2) / var) if var > 0 else float("nan"), "n": int(len(r))}  # fmt: skip
