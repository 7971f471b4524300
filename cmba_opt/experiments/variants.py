"""Attack variants that are a choice between whole evaluations rather than a per-step rule."""

from __future__ import annotations

import itertools
from typing import Any

from cmba_opt.attacks import make_attack
from cmba_opt.evaluation import EvalResult, evaluate
from cmba_opt.tasks import TaskSpec


def best_fixed(
    task: TaskSpec,
    team,
    dynamics,
    *,
    eps: float,
    norm: object = "inf",
    n_victims: int = 1,
    episodes: int = 16,
    seed: int = 0,
    max_steps: int | None = None,
    solver: str = "pgd",
    solver_options: dict[str, Any] | None = None,
) -> tuple[tuple[int, ...], dict[tuple[int, ...], EvalResult]]:
    """The paper's *best fixed* variant: cMBA (Algorithm 1) on every victim set of size ``n_victims``;
    the set with the lowest mean return wins. Returns the winning set and every set's result."""
    results = {}
    for subset in itertools.combinations(range(task.n_agents), n_victims):
        attack = make_attack("cmba", task, eps=eps, norm=norm, victims=subset, team=team, dynamics=dynamics,
                             solver=solver, solver_options=solver_options)  # fmt: skip
        results[subset] = evaluate(task, team, attack, episodes=episodes, seed=seed, max_steps=max_steps)
    best = min(results, key=lambda s: results[s].mean_return)
    return best, results
