"""Optimality gaps of the solver backends on real states (``cmba gap``).

States are sampled from clean rollouts of the team with the project's evaluator (``record=True``),
so every problem is one the attack really meets. For each backend ``b`` and row ``r`` the gap is
the share of the best achievable decrease that ``b`` missed:

    gap_b(r) = (f_b(r) - f_best(r)) / max(f_0(r) - f_best(r), 1e-6 |f_0(r)| + 1e-12)

with ``f_0`` the objective at ``dx = 0`` and ``f_best`` the lowest objective any backend found. The
optimum is often close to ``f_0`` (a small budget moves the next state little), so a gap relative
to ``f_best`` alone would be meaningless; the floor keeps float32 rounding of the models from
reading as a gap when no backend can decrease the objective at all. That happens often: trained
tanh actors saturate (most actions at +-1), and then no perturbation within a small budget changes
the victim's action; ``rows_with_decrease`` counts the rows where some backend found a decrease and
``median_gap_where_decrease`` is the median over those rows only.

For problem (5) (``victims="choose:K"``) it also reports how often the victim sets of the greedy
strategy (PGD on every subset), learned selection (Algorithm 3) and the exact checker (MIQP on the
linearisation) agree.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from cmba_opt.errors import CmbaError
from cmba_opt.evaluation import evaluate
from cmba_opt.formulations.problems import FixedVictimProblem, LearnedSelectionProblem, VictimSelectionProblem
from cmba_opt.solvers import SOLVERS, get_solver, solver_names
from cmba_opt.tasks import TaskSpec


def sample_states(task: TaskSpec, team, n: int, seed: int = 0, episodes: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """``n`` (observation, state) pairs drawn uniformly from ``episodes`` clean rollouts of ``team``."""
    res = evaluate(task, team, None, episodes=episodes, seed=seed, record=True)
    obs, st = [], []
    for k, length in enumerate(res.lengths):
        obs.append(res.traces["obs"][k, :length])
        st.append(res.traces["state"][k, :length])
    obs, st = np.concatenate(obs), np.concatenate(st)
    pick = np.random.default_rng(seed).choice(len(obs), size=min(n, len(obs)), replace=False)
    return obs[np.sort(pick)], st[np.sort(pick)]


def parse_victims(spec: str, task: TaskSpec) -> tuple[str, Any]:
    """``"0,2"`` -> a fixed victim set; ``"choose:K"`` -> problem (5) with ``n_a = K``."""
    spec = spec.strip()
    if spec.startswith("choose:"):
        try:
            k = int(spec.split(":", 1)[1])
        except ValueError:
            raise CmbaError(f"--victims {spec!r}: write choose:K with K an integer") from None
        if not 1 <= k <= task.n_agents:
            raise CmbaError(f"--victims {spec!r}: K must be in 1..{task.n_agents}")
        return "selection", k
    try:
        vs = tuple(int(v) for v in spec.split(","))
    except ValueError:
        raise CmbaError(f"--victims {spec!r} is neither agent indices (0,2) nor choose:K") from None
    return "fixed", task.check_victims(vs)


def run_gap(
    task: TaskSpec,
    team,
    dynamics,
    *,
    states: int,
    eps: float,
    norm: object,
    victims: str,
    seed: int = 0,
    backends: list[str] | None = None,
    options: dict[str, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Solve the same formulations with every backend; gaps, timings, and victim-set agreement."""
    kind, spec = parse_victims(victims, task)
    obs, st = sample_states(task, team, states, seed)
    common = dict(eps=eps, norm=norm)
    if kind == "fixed":
        problem = FixedVictimProblem.build(task, team, dynamics, obs, st, victims=spec, **common)
    else:
        problem = VictimSelectionProblem.build(task, team, dynamics, obs, st, n_victims=spec, **common)
    names = backends or solver_names()
    options = options or {}
    sols, times = {}, {}
    installed = {cls.name for cls in SOLVERS if cls.is_installed()}
    for name in names:
        if backends is None and name not in installed:
            continue  # the default list skips what is not installed; a named backend must be there
        solver = get_solver(name)
        if not solver.can_solve(problem):
            continue
        t0 = time.perf_counter()
        sols[name] = solver.solve(problem, **options.get(name, {}))
        times[name] = time.perf_counter() - t0
    if not sols:
        raise CmbaError(f"no backend among {names} can solve this problem")
    learned = None
    if kind == "selection":
        learned_problem = LearnedSelectionProblem.build(task, team, dynamics, obs, st, n_victims=spec, **common)
        t0 = time.perf_counter()
        learned = get_solver("pgd").solve(learned_problem, **options.get("pgd", {}))
        t_learned = time.perf_counter() - t0
    f0 = next(iter(sols.values())).objective_clean
    fs = np.stack([s.objective for s in sols.values()] + ([learned.objective] if learned is not None else []))
    f_best = fs.min(0)  # the best any method found, Algorithm 3 included
    denom = np.maximum(f0 - f_best, 1e-6 * np.abs(f0) + 1e-12)
    out: dict[str, Any] = {
        "task": task.name,
        "states": int(problem.batch),
        "eps": float(eps),
        "norm": str(norm),
        "victims": victims,
        "problem": problem.kind,
        "median_relative_decrease": float(np.median((f0 - f_best) / np.maximum(np.abs(f0), 1e-12))),
        "backends": {},
    }
    # rows where some backend decreased the objective at all (saturated tanh policies often leave none)
    active = (f0 - f_best) > 1e-6 * np.abs(f0) + 1e-12
    out["rows_with_decrease"] = int(active.sum())
    for name, sol in sols.items():
        gap = (sol.objective - f_best) / denom
        statuses, counts = np.unique(sol.status.astype(str), return_counts=True)
        out["backends"][name] = {
            "median_gap": float(np.median(gap)),
            "max_gap": float(np.max(gap)),
            "mean_gap": float(np.mean(gap)),
            "ms_per_solve": 1000.0 * times[name] / problem.batch,
            "median_gap_where_decrease": float(np.median(gap[active])) if active.any() else None,
            "max_violation": float(np.max(sol.violation)),
            "status": dict(zip(statuses.tolist(), counts.tolist())),
        }
    if kind == "selection":
        sets = {name: sol.victims for name, sol in sols.items()}
        sets["learned"] = learned.victims
        gl = (learned.objective - f_best) / denom
        out["learned"] = {"median_gap": float(np.median(gl)), "max_gap": float(np.max(gl)),
                          "ms_per_solve": 1000.0 * t_learned / problem.batch}  # fmt: skip
        label = {"pgd": "greedy", "miqp": "exact", "casadi": "casadi", "learned": "learned"}
        agree = {}
        keys = list(sets)
        for i, a in enumerate(keys):
            for b in keys[i + 1 :]:
                agree[f"{label[a]}={label[b]}"] = float(np.mean(np.all(sets[a] == sets[b], axis=1)))
        out["set_agreement"] = agree
        if "miqp" in sols:
            ex = sols["miqp"].extra
            out["exact"] = {
                "linearized_optimum_median": float(np.nanmedian(ex["linearized_optimum"])),
                "lower_bound_median": float(np.nanmedian(ex["lower_bound"])),
                "first_rows": [
                    {"set": [int(i) for i in np.flatnonzero(sols["miqp"].victims[r])],
                     "linearized_optimum": float(ex["linearized_optimum"][r]),
                     "lower_bound": float(ex["lower_bound"][r]),
                     "true_objective": float(sols["miqp"].objective[r]), "f0": float(f0[r])}
                    for r in range(min(3, problem.batch))
                ],
            }  # fmt: skip
    return out
