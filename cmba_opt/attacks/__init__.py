"""Attacks the evaluator can run: the families are registered once in :mod:`cmba_opt.attacks.registry`."""

from __future__ import annotations

from cmba_opt.attacks.base import Attack, AttackStep, victim_columns, victim_mask
from cmba_opt.attacks.noise import GaussianNoise, NoAttack, NoiseAttack, UniformNoise
from cmba_opt.attacks.registry import (
    ATTACKS,
    REGISTRY,
    TIMED_ATTACKS,
    AttackSettings,
    family,
    load_models,
    make_attack,
)

__all__ = [
    "Attack",
    "AttackSettings",
    "AttackStep",
    "GaussianNoise",
    "NoAttack",
    "NoiseAttack",
    "UniformNoise",
    "ATTACKS",
    "CODE_VERSIONS",
    "REGISTRY",
    "TIMED_ATTACKS",
    "code_marker",
    "family",
    "load_models",
    "make_attack",
    "victim_columns",
    "victim_mask",
]

# Which code computes each family's cells: the store records ``name:version`` in every row it
# writes (column ``code``). Bump a family's version with any change that moves the numbers of its
# stored cells, and recompute the cells the docs quote (the shipped-store test checks them).
# Version 1 of the model-free families is the formulation layer (one problem, the pgd backend);
# it reproduces the returns, lengths, norms and mean objectives of the cells computed by their
# earlier private descent loops bit for bit (Lin et al.'s objective is now re-scored on the whole
# batch: equal on the 64-episode cell checked, 1e-6 relative apart in small batches), and its rows
# add the solver's iteration count (``mean_iterations``, NULL in the older rows).
CODE_VERSIONS: dict[str, int] = {name: 1 for name in REGISTRY}


def code_marker(attack: str) -> str:
    """The store's ``code`` value of cells of ``attack`` computed by this code."""
    return f"{attack}:{CODE_VERSIONS[attack]}"
