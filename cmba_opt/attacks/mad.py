"""MAD, the maximal action difference attack of Zhang et al. (2020), on the victims of a c-MARL team.

Zhang et al. ("Robust deep reinforcement learning against adversarial perturbations on state
observations", NeurIPS 2020) perturb a single agent's observation to push its policy as far as the
budget allows from what it would do on the clean observation, with no model of the environment
and no critic. For the deterministic actors of a c-MARL team the divergence is the squared
distance of the actions, summed over the victims ``V``:

    max_{dx in C}  D(dx) = sum_{i in V} || pi_i(o_i + dx_i) - pi_i(o_i) ||_2^2        (C = C_t^p)

This is problem (1)/(2) with the objective :class:`~cmba_opt.formulations.objectives.ActionDeviation`
(``f = -D``), solved by the ``pgd`` backend under its default ``mad-default``
(:mod:`cmba_opt.solvers.presets`: ``search-32x30`` under linf, ``mad-l1`` under l1, chosen on the
frontier of ``docs/solvers.md``). ``D`` has its minimum, and a zero gradient, at ``dx = 0``, so the
ascent starts from random points (their SGLD starts from noise too): 32 starts per row drawn from
the cell's generator, vertices ``eps * sign(u)`` and uniform points, each run for 30 projected steps
``y_{k+1} = proj_C(y_k + alpha_k D(grad D(y_k)))`` with the steepest direction of the budget norm
(``sign`` for linf, as FGSM/PGD), ``alpha = 0.5 eps`` decayed by a cosine, the exact projection after
every step and the best iterate of all starts kept, never worse than ``dx = 0``. The attack suite's
stored cells ran ``mad-8x30`` (8 such starts, ``alpha = 0.2 eps``), its default until 2026-12-21. The step's
``objective`` is ``D`` at the answer, measured on the float32 input the evaluator feeds the agents.
Only the victims' actors run (:func:`~cmba_opt.agents.team.actions_of`).
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from cmba_opt.attacks.family import ObjectiveAttack
from cmba_opt.formulations.objectives import ActionDeviation


class MADAttack(ObjectiveAttack):
    """See module docstring; ``options``: a preset name or overrides of the ``mad-default`` preset."""

    name = "mad"
    objectives: ClassVar[frozenset[str]] = frozenset({"deviation"})
    default_preset: ClassVar[str] = "mad-default"
    gradient_refusal: ClassVar[str] = "MAD ascends the victims' policies"

    def objective(self, obs: np.ndarray, state: np.ndarray) -> ActionDeviation:
        return ActionDeviation(self.victims)
