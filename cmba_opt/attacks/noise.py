"""No attack and the paper's model-free baselines (Section 4).

- ``uniform``: every coordinate of a victim's observation draws ``U(-eps, eps)``, then the draw is
  projected exactly onto C_t^p (the budget ball intersected with the observation box);
- ``gaussian``: ``N(0, eps^2)`` per coordinate (``eps`` the standard deviation, as the paper
  writes it), then the same projection.

The projection is what the authors' code does (``noise.clamp(-eps, eps)`` for linf, an l1/l2-ball
projection otherwise), so both baselines are compared with cMBA on the same budget. The raw draws,
which break the budget (a Gaussian's linf exceeds eps with positive probability, a uniform draw's
l1 norm exceeds it almost surely), are ``uniform-raw`` and ``gaussian-raw``; the evaluator reports
the norms they really have.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import torch

from cmba_opt.attacks.base import Attack, AttackStep, victim_columns, victim_mask
from cmba_opt.tasks import TaskSpec


class NoAttack(Attack):
    name = "none"

    @classmethod
    def create(cls, task, settings, models) -> NoAttack:
        return cls(task)

    @classmethod
    def cell_config(cls, cell):
        return {**super().cell_config(cell), "eps": 0.0, "norm": "inf", "victims": []}

    def __init__(self, task: TaskSpec) -> None:
        super().__init__(task, eps=0.0, norm="inf")
        self.victims: tuple[int, ...] = ()

    def perturb(self, obs, state, rng, *, episodes=None, memory=None) -> AttackStep:
        B = obs.shape[0]
        return AttackStep(np.zeros_like(obs, dtype=np.float64), np.zeros((B, self.task.n_agents), dtype=bool))


class NoiseAttack(Attack):
    """Random noise on a fixed victim set; ``projected`` maps the draw onto C_t^p."""

    distribution = "uniform"
    projected_by_default: ClassVar[bool] = True  # the ``-raw`` families break the budget on purpose

    @classmethod
    def create(cls, task, settings, models) -> NoiseAttack:
        return cls(task, settings.eps, settings.victims, norm=settings.norm, projected=cls.projected_by_default,
                   budget=settings.budget)  # fmt: skip

    def __init__(
        self,
        task: TaskSpec,
        eps: float,
        victims: tuple[int, ...],
        norm: object = "inf",
        projected: bool = True,
        budget: str = "shared",
    ) -> None:
        super().__init__(task, eps=eps, norm=norm, budget=budget)
        self.victims = task.check_victims(victims)
        self.projected = bool(projected)
        self.name = self.distribution + ("" if projected else "-raw")

    def _draw(self, rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
        if self.distribution == "uniform":
            return rng.uniform(-self.eps, self.eps, size=shape)
        return rng.normal(0.0, self.eps, size=shape)

    def perturb(self, obs, state, rng, *, episodes=None, memory=None) -> AttackStep:
        B = obs.shape[0]
        mask = victim_mask(self.task, self.victims, B)
        dx = np.where(victim_columns(self.task, mask), self._draw(rng, obs.shape), 0.0)
        if self.projected:
            dx = self.constraint_set(obs, mask).project(torch.from_numpy(dx)).numpy()
        return AttackStep(dx, mask)

    def config(self):
        return {**super().config(), "victims": list(self.victims), "projected": self.projected}


class UniformNoise(NoiseAttack):
    distribution = "uniform"


class GaussianNoise(NoiseAttack):
    distribution = "gaussian"


class UniformNoiseRaw(UniformNoise):
    """``uniform`` without the projection (its draws break l1/l2 budgets)."""

    projected_by_default: ClassVar[bool] = False


class GaussianNoiseRaw(GaussianNoise):
    """``gaussian`` without the projection (its draws break every budget with positive probability)."""

    projected_by_default: ClassVar[bool] = False
