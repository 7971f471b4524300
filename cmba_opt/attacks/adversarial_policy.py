"""The adversarial-policy attack of Lin et al. (2020), continuous version (paper Appendix B, Figure 11).

Lin et al. attack one agent ``i`` of a c-MARL team in two steps: (1) an adversarial policy
``adv`` is trained for agent ``i``'s seat to minimise the team reward while the other agents keep
their policies (:mod:`cmba_opt.agents.adversary`); (2) at every timestep the victim's observation
is perturbed, within the budget, so that the victim acts like the adversary. With continuous
actions step (2) is, per batch row,

    a* = adv(o_i)                                               (the target action, clean observation)
    min_{dx in C}  d(dx) = || pi_i(o_i + dx_i) - a* ||_2^2        (C = C_t^p: Lp ball ∩ box ∩ victim mask)

solved by ``K`` projected gradient steps from ``dx = 0``, in the conventions of
:mod:`cmba_opt.solvers.pgd` (step sizes relative to eps, update rule ``D`` = ``steepest``, ``adam``
or ``gd``):

    y_0 = proj_C(init),     y_{k+1} = proj_C(y_k - step * eps * D(grad d(y_k))),

with the project's exact projection :meth:`ConstraintSet.project` after *every* step, so every
iterate is feasible. Every iterate's distance is measured on the float32 input the evaluator feeds
the victim (``float32(o + dx)``) and the best iterate is returned; ``dx = 0`` is always a
candidate, so the answer is never farther from ``a*`` than no perturbation.

By default ``K = 30`` steepest-descent steps of the budget norm (``sign(g)`` for linf, ``g/||g||_2``
for l2, the largest-``|g|`` coordinate for l1) of size ``0.2 eps`` (``step * eps`` for every rule,
``gd`` included). Measured on 50 Ant-4x2 states (victim 0, an early adversary), that comes within
1-2% of the distance 300 steps of ``0.02 eps`` reach, for linf, l1 and l2; Adam steps (cMBA's
default) are as good for linf but 15-45% worse for l1 and l2, where per-coordinate steps fight the
projection.

:class:`~cmba_opt.agents.adversary.AdversaryInSeat` (re-exported here) is the no-budget version:
the adversary's action replaces the victim's outright.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from cmba_opt.agents.adversary import Adversary, AdversaryInSeat
from cmba_opt.attacks.base import Attack, AttackStep, victim_mask
from cmba_opt.device import module_device
from cmba_opt.errors import CmbaError
from cmba_opt.formulations.sets import ConstraintSet
from cmba_opt.solvers.pgd import INITS, UPDATES, Direction, descend, initial_point
from cmba_opt.tasks import TaskSpec

__all__ = ["AdversarialPolicyAttack", "AdversaryInSeat", "OPTIONS"]

OPTIONS: dict[str, Any] = {"steps": 30, "update": "steepest", "step": 0.2, "init": "zero", "seed": 0}


class AdversarialPolicyAttack(Attack):
    """See module docstring. ``team`` supplies the victim's policy ``pi_i``; ``adversary`` its seat ``i``."""

    name = "adversarial-policy"

    def __init__(
        self,
        task: TaskSpec,
        team,
        adversary: Adversary,
        eps: float,
        norm: object = "inf",
        *,
        victims: tuple[int, ...] | None = None,
        budget: str = "shared",
        **options: Any,
    ) -> None:
        super().__init__(task, eps=eps, norm=norm, budget=budget)
        if adversary.task.name != task.name or adversary.task.agent_obsk != task.agent_obsk:
            raise CmbaError(f"the adversary was trained on {adversary.task.name}, not {task.name}")
        victims = (adversary.agent,) if victims is None else task.check_victims(victims)
        if tuple(victims) != (adversary.agent,):
            raise CmbaError(
                f"the adversarial-policy attack perturbs the one agent whose seat its adversary was trained for "
                f"(agent {adversary.agent}); got victims {list(victims)}"
            )
        unknown = set(options) - set(OPTIONS)
        if unknown:
            raise CmbaError(
                f"adversarial-policy has no option {sorted(unknown)[0]!r}; its options are {', '.join(OPTIONS)}"
            )
        self.options = {**OPTIONS, **options}
        if self.options["update"] not in UPDATES:
            raise CmbaError(f"adversarial-policy option update={self.options['update']!r} is not one of {UPDATES}")
        if self.options["init"] not in INITS:
            raise CmbaError(f"adversarial-policy option init={self.options['init']!r} is not one of {INITS}")
        if int(self.options["steps"]) < 0 or float(self.options["step"]) <= 0:
            raise CmbaError(f"adversarial-policy needs steps >= 0 and step > 0, got {self.options}")
        if not getattr(team, "differentiable", True):
            raise CmbaError("Lin et al.'s attack finds the observation perturbation by descending the victim's policy "
                            "towards the adversary's action, and this team's actions carry no gradient (a detached "
                            "or non-torch policy): use the uniform or gaussian attacks")  # fmt: skip
        dev = module_device(team)
        if module_device(adversary.actor) != dev:
            adversary.actor.to(dev)  # the adversary acts where the victim's policy is descended
        self.team, self.adversary = team, adversary
        self.agent = adversary.agent
        self.victims = (self.agent,)
        actors = getattr(team, "actors", None)
        self._policy = actors[self.agent] if actors is not None else None  # pi_i alone when the team exposes it
        self._gen = torch.Generator().manual_seed(int(self.options["seed"]))

    def reset(self, n_episodes: int, rng: np.random.Generator) -> None:
        self._gen = torch.Generator().manual_seed(int(self.options["seed"]))

    def descend(
        self, obs: np.ndarray, cset: ConstraintSet, target: torch.Tensor, *, trace: list | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Projected descent on ``d(dx)``; returns (best dx ``(B, D)``, its distance, the distance at 0).

        ``trace``, when a list, receives every iterate ``y_k`` (float64, after its projection).
        """
        opts = self.options
        o64 = torch.as_tensor(obs, dtype=torch.float64, device=cset.lo.device)
        sl, asl = self.task.obs_slices[self.agent], self.task.act_slices[self.agent]

        def distance(y: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
            o, t = (o64, target) if rows is None else (o64[rows], target[rows])
            inp = (o + y).to(torch.float32)  # exactly what the evaluator feeds the agents
            if self._policy is not None:
                act = self._policy(inp[:, sl])
            else:
                act = self.team(inp)[:, asl]
            return (act - t).pow(2).sum(-1)

        B = obs.shape[0]
        with torch.no_grad():
            d_zero = distance(torch.zeros(B, o64.shape[1], dtype=torch.float64, device=o64.device)).double()
        y = initial_point(opts["init"], cset, self._gen)
        alpha = (float(opts["step"]) * cset.eps).reshape(-1, 1)
        direction = Direction(opts["update"], cset.norm, y.shape, device=y.device)
        best, best_d = descend(distance, cset, y, int(opts["steps"]), alpha, direction,
                               best=torch.zeros_like(y), best_f=d_zero.clone(), trace=trace)  # dx = 0 is a candidate
        return best, best_d, d_zero

    def perturb(self, obs, state, rng, *, episodes=None) -> AttackStep:
        t0 = time.perf_counter()
        B = obs.shape[0]
        mask = victim_mask(self.task, self.victims, B)
        dev = module_device(self.team)
        cset = self.constraint_set(obs, mask).to(dev)
        sl = self.task.obs_slices[self.agent]
        target = self.adversary.act(torch.as_tensor(obs[:, sl], dtype=torch.float64, device=dev).to(torch.float32))
        dx, dist, d_zero = self.descend(obs, cset, target)
        wall = time.perf_counter() - t0
        stats = {
            "distance_clean": d_zero.cpu().numpy(),
            "iterations": np.full(B, float(self.options["steps"])),
            "solver_ms": np.full(B, 1000.0 * wall / max(B, 1)),
        }
        return AttackStep(dx.cpu().numpy(), mask, dist.cpu().numpy(), stats)

    def config(self) -> dict[str, Any]:
        return {
            **super().config(),
            "victims": list(self.victims),
            "adversary": self.adversary.path,
            "adversary_sha256": self.adversary.sha256,
            "adversary_steps": self.adversary.meta.get("steps"),
            "options": dict(self.options),
        }
