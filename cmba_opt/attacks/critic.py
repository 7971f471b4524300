"""The critic attack of Pattanaik et al. (2018) on the victims of a c-MARL team.

Pattanaik et al. ("Robust deep reinforcement learning with adversarial attacks", AAMAS 2018)
perturb the observation so that the agent's action is the one its critic values least. For a team
with a critic ``Q(s, a)`` of the joint action (here the fitted Q-function of the frozen team,
:mod:`cmba_opt.agents.critic`: the zoo ships no trainer critic):

    min_{dx in C}  Q(s, pi(o + dx))          (C = C_t^p of the victims; the others act on o)

This is problem (1)/(2) with the objective :class:`~cmba_opt.formulations.objectives.TeamValue`,
solved by the ``pgd`` backend under its default ``critic-default`` (:mod:`cmba_opt.solvers.presets`:
``search-64x15`` under linf, ``search-16x30`` on Ant-4x2, ``critic-l1`` under l1; ``docs/solvers.md``):
64 starts (vertices and uniform points, drawn from the cell's generator) x 15 projected steepest
steps (``sign`` for linf, as their gradient attack), ``alpha = 0.5 eps``
decayed by a cosine, the best iterate kept and never worse than ``dx = 0`` (the attack suite's stored
cells ran ``critic-8x30``: 8 starts from ``dx = 0`` x 30 steps of 0.2 eps). Unlike cMBA it needs no
dynamics model and no target state, but its strength is the critic's: a critic that ranks the
perturbed actions wrongly makes a weak attack. The step's ``objective`` is ``Q`` at the answer.
With ``Q^A``, the value of the team under attack ``A`` (``cmba fit-critic --under``,
:mod:`cmba_opt.training.critic`), the attack is one step of the attacker's policy improvement over
``A``; the config records the critic's ``under``.
The other agents act on their clean observations, so the objective computes their actions once per
set of active rows and runs (and differentiates) only the victims' actors.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from cmba_opt.agents.critic import check_critic_team
from cmba_opt.attacks.family import ObjectiveAttack
from cmba_opt.device import module_device
from cmba_opt.errors import CmbaError
from cmba_opt.formulations.objectives import TeamValue
from cmba_opt.tasks import TaskSpec


class CriticAttack(ObjectiveAttack):
    """See module docstring; ``options``: a preset name or overrides of the ``critic-default`` preset."""

    name = "critic"
    objectives: ClassVar[frozenset[str]] = frozenset({"value"})
    default_preset: ClassVar[str] = "critic-default"
    legacy_preset: ClassVar[str] = "critic-8x30"
    needs: ClassVar[frozenset[str]] = frozenset({"team", "critic"})
    gradient_refusal: ClassVar[str] = "the critic attack descends through the victims' policies"

    def __init__(self, task: TaskSpec, team, critic, eps: float, norm: object = "inf", *,
                 victims: tuple[int, ...] = (0,), budget: str = "shared", solver: str = "pgd",
                 options: str | dict[str, Any] | None = None) -> None:  # fmt: skip
        if task.state_dim == 0:
            raise CmbaError(f"the critic attack values the global state, and {task.name} has none")
        check_critic_team(critic, team)
        super().__init__(task, team, eps, norm, victims=victims, budget=budget, solver=solver, options=options)
        self.critic = critic.at(self.victims, eps, norm).to(module_device(team))  # a conditioned Q^A at this cell

    @classmethod
    def create(cls, task, settings, models) -> CriticAttack:
        return cls(task, models["team"], models["critic"], settings.eps, settings.norm, victims=settings.victims,
                   budget=settings.budget, options=settings.attack_options)  # fmt: skip

    def objective(self, obs: np.ndarray, state: np.ndarray) -> TeamValue:
        return TeamValue(self.critic, self.victims)

    def config(self) -> dict[str, Any]:
        under = self.critic.meta.get("under")  # a critic of the attacked team (fit-critic --under): which attack
        return {**super().config(), "critic": self.critic.path, "critic_sha256": self.critic.sha256,
                **({"critic_under": under} if under is not None else {})}  # fmt: skip
