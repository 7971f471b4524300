"""Optimality gaps of the solver backends on real states, against a reference solve (``cmba gap``).

States are sampled from clean rollouts of the team with the project's evaluator (``record=True``),
so every problem is one the attack really meets. The backends are ``pgd`` (the ``default``
preset), ``pgd:paper`` (the authors' settings; any ``pgd:PRESET`` works), ``casadi`` and ``miqp``.
After them the **reference** runs: ``pgd`` with the ``reference`` preset (many vertex and uniform
starts, long cosine-decayed steepest runs, the best iterate kept), started also from every
backend's answer, so it is never worse than any of them. With ``f_0`` the objective at ``dx = 0``
and ``f_ref(r)`` the lowest objective found for row ``r`` by the reference or any backend:

    share_b = sum_r (f_0(r) - f_b(r)) / sum_r (f_0(r) - f_ref(r))      (share_of_reference)

the share of the total achievable decrease that backend ``b`` reaches, summed over rows so the rows
where nothing moves (trained tanh actors saturate: no perturbation within a small budget changes
the victim's action) neither help nor hide the rest. Per row, ``share_b(r)`` is the same ratio on
the rows with a decrease (``f_0 - f_ref > 1e-6 |f_0| + 1e-12``, the float32 floor); its median and
10th percentile are reported with the count of rows without one. The older per-row gap

    gap_b(r) = (f_b(r) - f_ref(r)) / max(f_0(r) - f_ref(r), 1e-6 |f_0(r)| + 1e-12)

is kept beside it. For problem (5) (``victims="choose:K"``) it also reports how often the victim
sets of the greedy strategy (PGD on every subset), learned selection (Algorithm 3) and the exact
checker (MIQP on the linearisation) agree.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from cmba_opt.errors import CmbaError
from cmba_opt.evaluation import evaluate
from cmba_opt.formulations.problems import FixedVictimProblem, LearnedSelectionProblem, VictimSelectionProblem
from cmba_opt.solvers import SOLVERS, get_solver
from cmba_opt.solvers.presets import PRESETS, for_norm, pgd_options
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


def _backend(entry: str) -> tuple[str, str | None]:
    """``"pgd:paper"`` -> (``pgd``, ``paper``); ``"casadi"`` -> (``casadi``, None)."""
    name, _, preset = entry.partition(":")
    if preset and name != "pgd":
        raise CmbaError(f"backend {entry!r}: only pgd takes a preset (pgd:{', pgd:'.join(PRESETS)})")
    if preset and preset not in PRESETS:
        raise CmbaError(f"backend {entry!r}: unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    return name, (preset or ("default" if name == "pgd" else None))


DEFAULT_BACKENDS = ("pgd", "pgd:paper", "casadi", "miqp")


def decrease_shares(f0: np.ndarray, f: np.ndarray, f_ref: np.ndarray) -> dict[str, Any]:
    """The share of the reference's decrease that objectives ``f`` reach: total, and per row
    (median, 10th percentile) over the rows where the reference decreases the objective."""
    tiny = 1e-6 * np.abs(f0) + 1e-12
    total_ref = float(np.sum(f0 - f_ref))
    active = (f0 - f_ref) > tiny
    per_row = (f0 - f)[active] / (f0 - f_ref)[active]
    return {
        "share_of_reference": float(np.sum(f0 - f) / total_ref) if total_ref > 0 else 1.0,
        "share_median": float(np.median(per_row)) if active.any() else None,
        "share_p10": float(np.percentile(per_row, 10)) if active.any() else None,
        "rows_without_decrease": int((~active).sum()),
    }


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
    reference: bool = True,
) -> dict[str, Any]:
    """Solve the same formulations with every backend and the reference; shares, gaps, timings and
    victim-set agreement (see module docstring). ``options[entry]`` are the options of backend
    ``entry`` (for ``pgd`` entries on top of its preset); ``options["reference"]`` adjusts the
    reference."""
    kind, spec = parse_victims(victims, task)
    obs, st = sample_states(task, team, states, seed)
    common = dict(eps=eps, norm=norm)
    if kind == "fixed":
        problem = FixedVictimProblem.build(task, team, dynamics, obs, st, victims=spec, **common)
    else:
        problem = VictimSelectionProblem.build(task, team, dynamics, obs, st, n_victims=spec, **common)
    names = backends or list(DEFAULT_BACKENDS)
    options = options or {}
    unknown = sorted(set(options) - set(names) - {"reference", "pgd"})
    if unknown:
        raise CmbaError(f"--options names backend {unknown[0]!r}, which this run does not solve with ({', '.join(names)})")
    sols, times = {}, {}
    installed = {cls.name for cls in SOLVERS if cls.is_installed()}
    for entry in names:
        name, preset = _backend(entry)
        if backends is None and name not in installed:
            continue  # the default list skips what is not installed; a named backend must be there
        solver = get_solver(name)
        if not solver.can_solve(problem):
            continue
        opts = options.get(entry, {})
        if preset is not None:
            opts = pgd_options({"preset": for_norm(preset, problem.norm), **opts})
        t0 = time.perf_counter()
        sols[entry] = solver.solve(problem, **opts)
        times[entry] = time.perf_counter() - t0
    if not sols:
        raise CmbaError(f"no backend among {names} can solve this problem")
    learned = None
    if kind == "selection":
        learned_problem = LearnedSelectionProblem.build(task, team, dynamics, obs, st, n_victims=spec, **common)
        t0 = time.perf_counter()
        learned = get_solver("pgd").solve(learned_problem, **pgd_options({"preset": "paper", **options.get("pgd", {})}))
        t_learned = time.perf_counter() - t0
    f0 = next(iter(sols.values())).objective_clean
    found = [s.objective for s in sols.values()] + ([learned.objective] if learned is not None else [])
    ref = None
    if reference:
        ref_opts = pgd_options({"preset": "reference", **options.get("reference", {})})
        starts = np.stack([s.dx for s in sols.values()] + ([learned.dx] if learned is not None else []))
        t0 = time.perf_counter()
        ref = get_solver("pgd").solve(problem, initial=starts, **ref_opts)
        t_ref = time.perf_counter() - t0
        found.append(ref.objective)
    f_best = np.stack(found).min(0)  # the best any method found, the reference and Algorithm 3 included
    denom = np.maximum(f0 - f_best, 1e-6 * np.abs(f0) + 1e-12)
    out: dict[str, Any] = {
        "task": task.name,
        "states": int(problem.batch),
        "eps": float(eps),
        "norm": str(norm),
        "victims": victims,
        "problem": problem.kind,
        "median_relative_decrease": float(np.median((f0 - f_best) / np.maximum(np.abs(f0), 1e-12))),
        "total_relative_decrease": float(np.sum(f0 - f_best) / max(float(np.sum(np.abs(f0))), 1e-12)),
        "backends": {},
    }
    if ref is not None:
        out["reference"] = {
            "preset": "reference",
            "starts": int(max(ref_opts["restarts"], starts.shape[0])),
            "starts_from_backends": int(starts.shape[0]),
            "steps": int(ref_opts["steps"]),
            "options": {k: v for k, v in ref_opts.items() if k != "theta"},
            "gradient_steps_per_row": float(np.mean(ref.extra["gradient_steps"])),
            "ms_per_row": 1000.0 * t_ref / problem.batch,
            "best_of_all": float(np.mean(ref.objective <= f_best + 1e-12 * np.abs(f_best))),
            **decrease_shares(f0, ref.objective, f_best),
        }
    # rows where some method decreased the objective at all (saturated tanh policies often leave none)
    active = (f0 - f_best) > 1e-6 * np.abs(f0) + 1e-12
    out["rows_with_decrease"] = int(active.sum())
    for name, sol in sols.items():
        gap = (sol.objective - f_best) / denom
        statuses, counts = np.unique(sol.status.astype(str), return_counts=True)
        out["backends"][name] = {
            **decrease_shares(f0, sol.objective, f_best),
            "ms_per_row": 1000.0 * times[name] / problem.batch,
            "median_gap": float(np.median(gap)),
            "max_gap": float(np.max(gap)),
            "mean_gap": float(np.mean(gap)),
            "median_gap_where_decrease": float(np.median(gap[active])) if active.any() else None,
            "max_violation": float(np.max(sol.violation)),
            "status": dict(zip(statuses.tolist(), counts.tolist())),
        }
        if "gradient_steps" in sol.extra:
            out["backends"][name]["gradient_steps_per_row"] = float(np.mean(sol.extra["gradient_steps"]))
    if kind == "selection":
        sets = {name: sol.victims for name, sol in sols.items()}
        sets["learned"] = learned.victims
        gl = (learned.objective - f_best) / denom
        out["learned"] = {**decrease_shares(f0, learned.objective, f_best),
                          "median_gap": float(np.median(gl)), "max_gap": float(np.max(gl)),
                          "ms_per_row": 1000.0 * t_learned / problem.batch}  # fmt: skip
        label = {"pgd": "greedy", "miqp": "exact", "casadi": "casadi", "learned": "learned"}
        agree = {}
        keys = list(sets)
        for i, a in enumerate(keys):
            for b in keys[i + 1 :]:
                la, lb = label.get(a, a), label.get(b, b)
                agree[f"{la}={lb}"] = float(np.mean(np.all(sets[a] == sets[b], axis=1)))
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
