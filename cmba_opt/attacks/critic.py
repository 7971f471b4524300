"""The critic attack of Pattanaik et al. (2018) on the victims of a c-MARL team.

Pattanaik et al. ("Robust deep reinforcement learning with adversarial attacks", AAMAS 2018)
perturb the observation so that the agent's action is the one its critic values least. For a team
with a critic ``Q(s, a)`` of the joint action (here the fitted Q-function of the frozen team,
:mod:`cmba_opt.agents.critic`: the zoo ships no trainer critic):

    min_{dx in C}  Q(s, pi(o + dx))          (C = C_t^p of the victims; the others act on o)

solved by :func:`cmba_opt.attacks.search.ball_descend`: ``restarts`` starts (``dx = 0``, then
vertices and uniform points alternating) x ``steps`` projected steepest steps (``sign`` for linf,
as their gradient attack), ``alpha = step * eps`` decayed by a cosine, the best iterate kept and
never worse than ``dx = 0``. Unlike cMBA it needs no dynamics model and no target state, but its
strength is the critic's: a critic that ranks the perturbed actions wrongly makes a weak attack.
The step's ``objective`` is ``Q`` at the answer. The other agents act on their clean observations,
so the search computes their actions once per set of active rows and runs (and differentiates)
only the victims' actors (:func:`~cmba_opt.agents.team.actions_of`).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from cmba_opt.agents.critic import check_critic_team
from cmba_opt.agents.team import actions_of
from cmba_opt.attacks.base import Attack, AttackStep, victim_mask
from cmba_opt.attacks.search import ball_descend, check_search_options
from cmba_opt.device import module_device
from cmba_opt.errors import CmbaError
from cmba_opt.tasks import TaskSpec

OPTIONS: dict[str, Any] = {"steps": 30, "restarts": 8, "update": "steepest", "step": 0.2, "schedule": "cosine"}


class CriticAttack(Attack):
    """See module docstring."""

    name = "critic"

    def __init__(self, task: TaskSpec, team, critic, eps: float, norm: object = "inf", *,
                 victims: tuple[int, ...] = (0,), budget: str = "shared", **options: Any) -> None:  # fmt: skip
        super().__init__(task, eps=eps, norm=norm, budget=budget)
        if not getattr(team, "differentiable", True):
            raise CmbaError("the critic attack descends through the victims' policies and this team's actions carry "
                            "no gradient (a detached or non-torch policy): use the uniform or gaussian attacks")  # fmt: skip
        if task.state_dim == 0:
            raise CmbaError(f"the critic attack values the global state, and {task.name} has none")
        check_critic_team(critic, team)
        self.options = check_search_options("critic", OPTIONS, options)
        self.team, self.critic = team, critic.to(module_device(team))
        self.victims = task.check_victims(victims)

    def value(self, obs: np.ndarray, state: np.ndarray, dx: np.ndarray | torch.Tensor) -> np.ndarray:
        """``Q(s, pi(o + dx))`` per row (float32 inputs, as the evaluator feeds the agents)."""
        dev = module_device(self.team)
        with torch.no_grad():
            o = torch.as_tensor(obs, dtype=torch.float64, device=dev) + torch.as_tensor(dx, device=dev)
            s = torch.as_tensor(state, dtype=torch.float32, device=dev)
            return self.critic(s, self.team(o.to(torch.float32))).double().cpu().numpy()

    def perturb(self, obs, state, rng, *, episodes=None) -> AttackStep:
        t0 = time.perf_counter()
        dev = module_device(self.team)
        o, s = torch.as_tensor(obs, dtype=torch.float64, device=dev), torch.as_tensor(state, dtype=torch.float32, device=dev)

        n, victims = self.task.n_agents, self.victims
        others = [i for i in range(n) if i not in victims]
        fixed: dict[str, Any] = {}  # the others' actions on the row set last asked for (a new set once starts stall)

        def q(y: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
            x = (o[rows] + y).to(torch.float32)  # y is 0 outside the victims' columns: the others act on o
            if fixed.get("rows") is not rows:
                with torch.no_grad():
                    fixed.update(rows=rows, act={i: actions_of(self.team, x, [i]) for i in others})
            act = [actions_of(self.team, x, [i]) if i in victims else fixed["act"][i] for i in range(n)]
            return self.critic(s[rows], torch.cat(act, dim=-1))

        f_zero = torch.as_tensor(self.value(obs, state, np.zeros_like(obs)))
        mask = victim_mask(self.task, self.victims, obs.shape[0])
        dx, _ = ball_descend(self, obs, mask, q, f_zero, rng, self.options, dev, zero_start=True)
        stats = {"solver_ms": np.full(obs.shape[0], 1000.0 * (time.perf_counter() - t0) / obs.shape[0]),
                 "q_clean": f_zero.numpy()}  # fmt: skip
        return AttackStep(dx.cpu().numpy(), mask, self.value(obs, state, dx), stats)

    def config(self) -> dict[str, Any]:
        return {**super().config(), "victims": list(self.victims), "critic": self.critic.path,
                "critic_sha256": self.critic.sha256, "options": dict(self.options)}  # fmt: skip
