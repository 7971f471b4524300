"""MAD, the maximal action difference attack of Zhang et al. (2020), on the victims of a c-MARL team.

Zhang et al. ("Robust deep reinforcement learning against adversarial perturbations on state
observations", NeurIPS 2020) perturb a single agent's observation to push its policy as far as the
budget allows from what it would do on the clean observation, with no model of the environment
and no critic. For the deterministic actors of a c-MARL team the divergence is the squared
distance of the actions, summed over the victims ``V``:

    max_{dx in C}  D(dx) = sum_{i in V} || pi_i(o_i + dx_i) - pi_i(o_i) ||_2^2        (C = C_t^p)

``D`` has its minimum, and a zero gradient, at ``dx = 0``, so the ascent starts from random points
(their SGLD starts from noise too): ``restarts`` starts per row drawn from the cell's generator,
vertices ``eps * sign(u)`` and uniform points alternating, each run for ``steps`` projected
steps ``y_{k+1} = proj_C(y_k + alpha_k D(grad D(y_k)))`` with the steepest direction of the budget
norm (``sign`` for linf, as FGSM/PGD), ``alpha = step * eps`` decayed by a cosine, the exact
projection of :class:`~cmba_opt.formulations.sets.ConstraintSet` after every step and the best
iterate of all starts kept (:func:`cmba_opt.attacks.search.ball_descend` on ``-D``). The step's
``objective`` is ``D`` at the answer, measured on the float32 input the evaluator feeds the agents.
Only the victims' actors run (:func:`~cmba_opt.agents.team.actions_of`): the other agents'
actions do not enter ``D``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from cmba_opt.agents.team import actions_of
from cmba_opt.attacks.base import Attack, AttackStep, victim_mask
from cmba_opt.attacks.search import ball_descend, check_search_options
from cmba_opt.device import module_device
from cmba_opt.errors import CmbaError
from cmba_opt.tasks import TaskSpec

OPTIONS: dict[str, Any] = {"steps": 30, "restarts": 8, "update": "steepest", "step": 0.2, "schedule": "cosine"}


class MADAttack(Attack):
    """See module docstring."""

    name = "mad"

    def __init__(self, task: TaskSpec, team, eps: float, norm: object = "inf", *, victims: tuple[int, ...] = (0,),
                 budget: str = "shared", **options: Any) -> None:  # fmt: skip
        super().__init__(task, eps=eps, norm=norm, budget=budget)
        if not getattr(team, "differentiable", True):
            raise CmbaError("MAD ascends the victims' policies and this team's actions carry no gradient (a detached "
                            "or non-torch policy): use the uniform or gaussian attacks")  # fmt: skip
        self.options = check_search_options("mad", OPTIONS, options)
        self.team = team
        self.victims = task.check_victims(victims)

    def deviation(self, obs: np.ndarray, dx: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """``D(dx)`` per row: the squared change of the victims' actions (float32 inputs, as the evaluator's)."""
        return self._deviation(torch.as_tensor(obs, dtype=torch.float64, device=dx.device), dx, rows)

    def _deviation(self, o: torch.Tensor, dx: torch.Tensor, rows: torch.Tensor | None,
                   clean: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
        if clean is None:
            with torch.no_grad():
                clean = actions_of(self.team, o.to(torch.float32), self.victims)
        o, clean = (o, clean) if rows is None else (o[rows], clean[rows])
        return (actions_of(self.team, (o + dx).to(torch.float32), self.victims) - clean).pow(2).sum(-1)

    def perturb(self, obs, state, rng, *, episodes=None) -> AttackStep:
        t0 = time.perf_counter()
        B = obs.shape[0]
        mask = victim_mask(self.task, self.victims, B)
        dev = module_device(self.team)
        o = torch.as_tensor(obs, dtype=torch.float64, device=dev)
        with torch.no_grad():  # the clean actions, once for every step and start
            clean = actions_of(self.team, o.to(torch.float32), self.victims)

        def neg(y: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
            return -self._deviation(o, y, rows, clean)

        dx, _ = ball_descend(self, obs, mask, neg, torch.zeros(B, dtype=torch.float64), rng, self.options, dev)
        with torch.no_grad():
            deviation = self.deviation(obs, dx).double().cpu().numpy()
        ms = 1000.0 * (time.perf_counter() - t0) / B
        return AttackStep(dx.cpu().numpy(), mask, deviation, {"solver_ms": np.full(B, ms)})

    def config(self) -> dict[str, Any]:
        return {**super().config(), "victims": list(self.victims), "options": dict(self.options)}
