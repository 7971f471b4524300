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

ATTACKS = ("none", "uniform", "gaussian", "uniform-proj", "gaussian-proj", "cmba")


def make_attack(
    name: str,
    task: TaskSpec,
    *,
    eps: float = 0.0,
    norm: object = "inf",
    victims: tuple[int, ...] = (0,),
    budget: str = "shared",
    team=None,
    dynamics=None,
    solver: str = "pgd",
    selection: str = "fixed",
    n_victims: int | None = None,
    solver_options: dict | None = None,
) -> Attack:
    """Build attack ``name`` (one of :data:`ATTACKS`) on ``task``; ``cmba`` needs ``team`` and ``dynamics``."""
    if name == "none":
        return NoAttack(task)
    if name in ("uniform", "uniform-proj"):
        return UniformNoise(task, eps, victims, norm=norm, projected=name.endswith("-proj"), budget=budget)
    if name in ("gaussian", "gaussian-proj"):
        return GaussianNoise(task, eps, victims, norm=norm, projected=name.endswith("-proj"), budget=budget)
    if name == "cmba":
        from cmba_opt.attacks.cmba import CMBAAttack

        if team is None or dynamics is None:
            raise CmbaError("the cmba attack needs the team and a dynamics model")
        return CMBAAttack(task, team, dynamics, eps, norm, solver=solver, selection=selection, victims=victims,
                          n_victims=n_victims, budget=budget, solver_options=solver_options)  # fmt: skip
    raise CmbaError(f"unknown attack {name!r}: choose one of {', '.join(ATTACKS)}")
