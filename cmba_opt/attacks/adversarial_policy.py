"""The adversarial-policy attack of Lin et al. (2020), continuous version (paper Appendix B, Figure 11).

Lin et al. attack one agent ``i`` of a c-MARL team in two steps: (1) an adversarial policy
``adv`` is trained for agent ``i``'s seat to minimise the team reward while the other agents keep
their policies (:mod:`cmba_opt.training.adversary`); (2) at every timestep the victim's observation
is perturbed, within the budget, so that the victim acts like the adversary. With continuous
actions step (2) is, per batch row,

    a* = adv(o_i)                                               (the target action, clean observation)
    min_{dx in C}  d(dx) = || pi_i(o_i + dx_i) - a* ||_2^2        (C = C_t^p: Lp ball ∩ box ∩ victim mask)

problem (1)/(2) with the objective :class:`~cmba_opt.formulations.objectives.ActionMatch`, solved
by the ``pgd`` backend under its default ``action-match-default`` (:mod:`cmba_opt.solvers.presets`:
``search-32x30`` under linf, 32 starts x 30 cosine-decayed steps of 0.5 eps; ``action-match-l1`` under
l1; ``docs/solvers.md``). Figure 11's and the attack suite's stored cells ran ``action-match-30``:

    y_0 = 0,     y_{k+1} = proj_C(y_k - 0.2 eps * D(grad d(y_k))),     k < 30,

with the project's exact projection after *every* step, so every iterate is feasible. Every
iterate's distance is measured on the float32 input the evaluator feeds the victim
(``float32(o + dx)``) and the best iterate is returned; ``dx = 0`` is always a candidate, so the
answer is never farther from ``a*`` than no perturbation.

There ``K = 30`` steepest-descent steps of the budget norm (``sign(g)`` for linf, ``g/||g||_2``
for l2, the largest-``|g|`` coordinate for l1) of size ``0.2 eps``. Measured on 50 Ant-4x2 states
(victim 0, an early adversary), that comes within 1-2% of the distance 300 steps of ``0.02 eps``
reach, for linf, l1 and l2; Adam steps (cMBA's default) are as good for linf but 15-45% worse for
l1 and l2, where per-coordinate steps fight the projection.

:class:`~cmba_opt.agents.adversary.AdversaryInSeat` (re-exported here) is the no-budget version:
the adversary's action replaces the victim's outright.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch

from cmba_opt.agents.adversary import Adversary, AdversaryInSeat
from cmba_opt.attacks.base import AttackStep
from cmba_opt.attacks.family import ObjectiveAttack
from cmba_opt.device import module_device
from cmba_opt.errors import CmbaError
from cmba_opt.formulations.objectives import ActionMatch
from cmba_opt.tasks import TaskSpec

__all__ = ["AdversarialPolicyAttack", "AdversaryInSeat"]


class AdversarialPolicyAttack(ObjectiveAttack):
    """See module docstring. ``team`` supplies the victim's policy ``pi_i``; ``adversary`` its seat ``i``;
    ``options``: a preset name or overrides of the ``action-match-default`` preset (a budget-aware
    adversary's default is the realisation it was trained with, :mod:`cmba_opt.training.adversary`)."""

    name = "adversarial-policy"
    objectives: ClassVar[frozenset[str]] = frozenset({"action-match"})
    default_preset: ClassVar[str] = "action-match-default"
    legacy_preset: ClassVar[str] = "action-match-30"
    needs: ClassVar[frozenset[str]] = frozenset({"team", "adversary"})
    gradient_refusal: ClassVar[str] = ("Lin et al.'s attack finds the observation perturbation by descending the "
                                       "victim's policy towards the adversary's action")  # fmt: skip

    def __init__(self, task: TaskSpec, team, adversary: Adversary, eps: float, norm: object = "inf", *,
                 victims: tuple[int, ...] | None = None, budget: str = "shared", solver: str = "pgd",
                 options: str | dict[str, Any] | None = None) -> None:  # fmt: skip
        if adversary.task.name != task.name or adversary.task.agent_obsk != task.agent_obsk:
            raise CmbaError(f"the adversary was trained on {adversary.task.name}, not {task.name}")
        victims = (adversary.agent,) if victims is None else task.check_victims(victims)
        if tuple(victims) != (adversary.agent,):
            raise CmbaError(
                f"the adversarial-policy attack perturbs the one agent whose seat its adversary was trained for "
                f"(agent {adversary.agent}); got victims {list(victims)}"
            )
        trained = adversary.meta.get("budget")  # a budget-aware adversary realises as it was trained
        if options is None and trained and solver == "pgd":
            options = trained["realise"]
        super().__init__(task, team, eps, norm, victims=victims, budget=budget, solver=solver, options=options)
        dev = module_device(team)
        if module_device(adversary.actor) != dev:
            adversary.actor.to(dev)  # the adversary acts where the victim's policy is descended
        self.adversary, self.agent = adversary, adversary.agent

    @classmethod
    def create(cls, task, settings, models) -> AdversarialPolicyAttack:
        victims = task.check_victims(settings.victims)
        if len(victims) != 1:
            raise CmbaError(f"the adversarial-policy attack perturbs exactly one victim, got victims {list(victims)}")
        return cls(task, models["team"], models["adversary"], settings.eps, settings.norm, victims=victims,
                   budget=settings.budget, options=settings.attack_options)  # fmt: skip

    def objective(self, obs: np.ndarray, state: np.ndarray) -> ActionMatch:
        """The distance to the adversary's action on the victim's clean observation."""
        dev = module_device(self.team)
        sl = self.task.obs_slices[self.agent]
        target = self.adversary.act(torch.as_tensor(obs[:, sl], dtype=torch.float64, device=dev).to(torch.float32))
        return ActionMatch((self.agent,), target)

    def realise(self, obs: np.ndarray, state: np.ndarray, target: np.ndarray, rng: np.random.Generator) -> AttackStep:
        """Step (2) for a given target action ``target`` ``(B, m_i)`` instead of ``adv(o_i)``: the
        perturbation within the budget that brings ``pi_i(o_i + dx)`` closest to it (the same problem
        and solver as :meth:`perturb`). The budget-aware adversary's trainer acts through this, so the
        adversary learns what the realisation reaches."""
        t = torch.as_tensor(np.asarray(target, dtype=np.float32), device=module_device(self.team))
        m = self.task.act_dims[self.agent]
        if t.ndim != 2 or t.shape != (obs.shape[0], m):
            raise CmbaError(f"the target actions must be ({obs.shape[0]}, {m}) for agent {self.agent}, got {tuple(t.shape)}")
        return self.solve(self.problem(obs, state, objective=ActionMatch((self.agent,), t)), obs.shape[0], rng)

    def config(self) -> dict[str, Any]:
        return {
            **super().config(),
            "adversary": self.adversary.path,
            "adversary_sha256": self.adversary.sha256,
            "adversary_steps": self.adversary.meta.get("steps"),
            **({"adversary_budget": self.adversary.meta["budget"]} if self.adversary.meta.get("budget") else {}),
        }
