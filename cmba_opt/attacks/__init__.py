"""Attacks the evaluator can run, and one place that builds them by name."""

from __future__ import annotations

from cmba_opt.attacks.base import Attack, AttackStep, victim_columns, victim_mask
from cmba_opt.attacks.noise import GaussianNoise, NoAttack, NoiseAttack, UniformNoise
from cmba_opt.errors import CmbaError
from cmba_opt.tasks import TaskSpec

__all__ = [
    "Attack",
    "AttackStep",
    "GaussianNoise",
    "NoAttack",
    "NoiseAttack",
    "UniformNoise",
    "ATTACKS",
    "make_attack",
    "victim_columns",
    "victim_mask",
]

ATTACKS = ("none", "uniform", "gaussian", "uniform-proj", "gaussian-proj")


def make_attack(
    name: str,
    task: TaskSpec,
    *,
    eps: float = 0.0,
    norm: object = "inf",
    victims: tuple[int, ...] = (0,),
    budget: str = "shared",
) -> Attack:
    """Build attack ``name`` (one of :data:`ATTACKS`) on ``task``."""
    if name == "none":
        return NoAttack(task)
    if name in ("uniform", "uniform-proj"):
        return UniformNoise(task, eps, victims, norm=norm, projected=name.endswith("-proj"), budget=budget)
    if name in ("gaussian", "gaussian-proj"):
        return GaussianNoise(task, eps, victims, norm=norm, projected=name.endswith("-proj"), budget=budget)
    raise CmbaError(f"unknown attack {name!r}: choose one of {', '.join(ATTACKS)}")
