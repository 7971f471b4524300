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
from cmba_opt.solvers.presets import PRESETS, pgd_options, resolve_preset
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


# the objective families ``cmba gap --objective`` compares backends on, with the pgd preset each
# family's attack runs by default (``pgd`` in the backend list means that preset)
GAP_OBJECTIVES: dict[str, str] = {"target": "default", "deviation": "mad-default", "value": "critic-default",
                                  "action-match": "action-match-default"}


def _backend(entry: str, objective: str = "target") -> tuple[str, str | None]:
    """``"pgd:paper"`` -> (``pgd``, ``paper``); ``"casadi"`` -> (``casadi``, None); ``"pgd"`` -> the
    objective family's default preset."""
    name, _, preset = entry.partition(":")
    if preset and name != "pgd":
        raise CmbaError(f"backend {entry!r}: only pgd takes a preset (pgd:{', pgd:'.join(PRESETS)})")
    if preset and preset not in PRESETS:
        raise CmbaError(f"backend {entry!r}: unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    return name, (preset or (GAP_OBJECTIVES[objective] if name == "pgd" else None))


DEFAULT_BACKENDS = ("pgd", "pgd:paper", "casadi", "miqp")


def gap_objective(name: str, task: TaskSpec, team, obs: np.ndarray, *, victims: tuple[int, ...] | None,
                  critic=None, adversary=None):  # fmt: skip
    """The objective ``name`` of :data:`GAP_OBJECTIVES` (``target``: None, the problem builds the
    target distance) on the victims ``victims`` (None: problem (5), every agent): the action
    deviation (MAD), the team value of ``critic``, the distance to ``adversary``'s action on the
    victim's clean observation (Lin et al.; one victim, the adversary's seat)."""
    import torch

    from cmba_opt.device import module_device
    from cmba_opt.formulations.objectives import ActionDeviation, ActionMatch, TeamValue

    dev = module_device(team)

    if name not in GAP_OBJECTIVES:
        raise CmbaError(f"unknown objective {name!r}: choose one of {', '.join(GAP_OBJECTIVES)}")
    agents = tuple(range(task.n_agents)) if victims is None else tuple(victims)
    if name == "target":
        return None
    if name == "deviation":
        return ActionDeviation(agents)
    if name == "value":
        if critic is None:
            raise CmbaError("the value objective needs a critic (--critic zoo or a checkpoint of cmba fit-critic)")
        return TeamValue(critic.to(dev), agents)
    if adversary is None or victims is None or tuple(victims) != (adversary.agent,):
        raise CmbaError("the action-match objective needs an adversary and one fixed victim, its seat "
                        "(--victims 0 --adversary zoo)")  # fmt: skip
    sl = task.obs_slices[adversary.agent]
    adversary.actor.to(dev)
    with torch.no_grad():
        target = adversary.act(torch.as_tensor(obs[:, sl], dtype=torch.float32, device=dev))
    return ActionMatch(agents, target)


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
    certify: dict[str, Any] | None = None,
    objective: str = "target",
    critic=None,
    adversary=None,
) -> dict[str, Any]:
    """Solve the same formulations with every backend and the reference; shares, gaps, timings and
    victim-set agreement (see module docstring). ``objective`` (:data:`GAP_OBJECTIVES`): the
    family's objective the problems have (``target``, problem (1)/(2) of ``dynamics``; or the
    ``deviation``, the ``value`` of ``critic``, the ``action-match`` to ``adversary``'s action);
    a backend that does not take it is skipped from the default list and refused when named.
    ``options[entry]`` are the options of backend
    ``entry`` (for ``pgd`` entries on top of its preset); ``options["reference"]`` adjusts the
    reference. ``certify`` (options of :func:`~cmba_opt.certify.certify.certify_fixed`, ``{}`` for
    the defaults) adds certified lower bounds per row (see :func:`certificate_report`)."""
    kind, spec = parse_victims(victims, task)
    if objective not in GAP_OBJECTIVES:
        raise CmbaError(f"unknown objective {objective!r}: choose one of {', '.join(GAP_OBJECTIVES)}")
    if certify is not None and objective != "target":
        raise CmbaError(f"certified bounds cover the target objective, not {objective!r}: drop --certify")
    if objective == "action-match" and kind != "fixed":
        raise CmbaError("the action-match objective takes one fixed victim (the adversary's seat), not choose:K")
    names = backends or list(DEFAULT_BACKENDS)
    for entry in names:  # a named backend that cannot take the objective: refuse before sampling anything
        name, _ = _backend(entry, objective)
        if backends is not None and objective != "target":
            get_solver(name).check_objective({objective})
    obs, st = sample_states(task, team, states, seed)
    own = gap_objective(objective, task, team, obs, victims=spec if kind == "fixed" else None, critic=critic,
                        adversary=adversary)  # fmt: skip
    dyn = dynamics if own is None else None
    common = dict(eps=eps, norm=norm, objective=own)
    if kind == "fixed":
        problem = FixedVictimProblem.build(task, team, dyn, obs, st, victims=spec, **common)
    else:
        problem = VictimSelectionProblem.build(task, team, dyn, obs, st, n_victims=spec, **common)
    if certify is not None:  # refuse before solving anything: a failure later would lose the solves
        from cmba_opt.certify.certify import check_certifiable

        check_certifiable(problem)
    options = options or {}
    unknown = sorted(set(options) - set(names) - {"reference", "pgd"})
    if unknown:
        raise CmbaError(f"--options names backend {unknown[0]!r}, which this run does not solve with ({', '.join(names)})")
    sols, times, presets, resolved = {}, {}, {}, {}
    installed = {cls.name for cls in SOLVERS if cls.is_installed()}
    for entry in names:
        name, preset = _backend(entry, objective)
        if backends is None and name not in installed:
            continue  # the default list skips what is not installed; a named backend must be there
        solver = get_solver(name)
        if not solver.can_solve(problem):
            continue
        opts = options.get(entry, {})
        if preset is not None:
            presets[entry] = resolve_preset(preset, problem.norm, problem.task.name)
            opts = pgd_options({"preset": presets[entry], **opts})
            resolved[entry] = {k: v for k, v in opts.items() if k != "theta"}
        t0 = time.perf_counter()
        sols[entry] = solver.solve(problem, **opts)
        times[entry] = time.perf_counter() - t0
    if not sols:
        raise CmbaError(f"no backend among {names} can solve this problem")
    learned = None
    if kind == "selection":
        learned_problem = LearnedSelectionProblem.build(task, team, dyn, obs, st, n_victims=spec, **common)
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
        "objective": problem.objective.describe(),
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
            # up to float32 rounding: Algorithm 3's answer is scored on its own problem, the reference's on this one
            "best_of_all": float(np.mean(ref.objective <= f_best + 1e-6 * np.abs(f_best))),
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
        if name in presets:  # the preset a pgd entry ran (``pgd``: the task's default, e.g. default-action)
            out["backends"][name]["preset"] = presets[name]
            out["backends"][name]["options"] = resolved[name]  # what the preset meant when this ran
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
    if certify is not None:
        points = [s.dx for s in sols.values()] + ([ref.dx] if ref is not None else [])
        points += [learned.dx] if learned is not None else []
        out["certificate"] = certificate_report(problem, points, certify)
    return out


def _victim_sets(problem, dx: np.ndarray) -> list[tuple[int, ...]]:
    nz = np.stack([np.abs(dx[:, a:b]).max(1) > 0 for a, b in problem.cset.groups], 1)
    return [tuple(int(i) for i in np.flatnonzero(r)) for r in nz]


def certificate_report(problem, points: list[np.ndarray], options: dict[str, Any]) -> dict[str, Any]:
    """Certified lower bounds of the rows of ``problem`` (:mod:`cmba_opt.certify`), with the best of
    ``points`` (every method's answers, ``(B, D)`` each) as the upper bound.

    Per row: the bound ``LB``, the method that gave it, the certified gap
    ``(f_best - LB) / max(f0 - LB, tiny)`` (f64 values on the bound's function); per method the ms
    per row; and the **validity check**: ``LB <= f(dx)`` (float64) for every point of every method,
    the count of rows where it fails (a defect if ever > 0). For problem (5), per victim set ``S``
    the interval ``[LB_S, ub_S]`` (its best point from the points with that victim set and a
    default-preset solve of ``S``), whether the best set is certified optimal (its ``ub`` below every
    other set's ``LB``), and whether greedy selection's set (the ``pgd`` backend) is that set.
    """
    import torch

    from cmba_opt.certify.bab import certified_gap
    from cmba_opt.certify.certify import certify_fixed, certify_selection, objective64

    B = problem.batch
    if problem.kind == "fixed":
        V = tuple(int(i) for i in np.flatnonzero(problem.cset.victims[0].cpu().numpy()))
        if not bool((problem.cset.victims.cpu() == problem.cset.victims[0].cpu()).all()):
            raise CmbaError("certification needs the same victim set on every row")
        vals = np.stack([objective64(problem, V, p) for p in points])
        best = np.stack(points)[vals.argmin(0), np.arange(B)]
        t0 = time.perf_counter()
        cert = certify_fixed(problem, V, best, **options)
        seconds = time.perf_counter() - t0
        lb, ub, f0, gaps, method = cert.lower_bound, cert.upper_bound, cert.f0, cert.certified_gap, cert.method
        viol = int(np.sum(lb[None] > vals + 1e-9 * (np.abs(vals) + 1)))
        extra: dict[str, Any] = {"methods": {m: {"ms_per_row": 1000 * t / B} for m, t in cert.seconds.items()},
                                 "milp": {k: v for k, v in (cert.milp or {}).items() if k != "binaries"}}  # fmt: skip
        if cert.milp:
            extra["milp"]["median_binaries"] = float(np.median(cert.milp["binaries"]))
        if cert.unstable:
            # what a big-M MIQP of the whole chain would need: one binary per unstable relu
            extra["unstable_relus_median"] = {k: float(np.median(v)) for k, v in cert.unstable.items()}
        if cert.converged is not None:
            extra["branch_and_bound"] = {"rows_converged": int(cert.converged.sum()),
                                         "median_leaves": float(np.median(cert.leaves)),
                                         "max_leaves": int(cert.leaves.max())}  # fmt: skip
    else:
        sets = problem.subsets()
        solver = get_solver("pgd")
        per_set, vals_all = {}, []
        for S in sets:
            sub = problem.restricted(S)
            own = solver.solve(sub, **pgd_options({"preset": resolve_preset("default", problem.norm, problem.task.name)})).dx
            cands = [own] + [np.where(np.array([vs == S for vs in _victim_sets(problem, p)])[:, None], p, 0.0)
                             for p in points]  # fmt: skip
            v = np.stack([objective64(sub, S, c) for c in cands])
            per_set[S] = np.stack(cands)[v.argmin(0), np.arange(B)]
        t0 = time.perf_counter()
        res = certify_selection(problem, per_set, **options)
        seconds = time.perf_counter() - t0
        lb, ub = res["lower_bound"], res["upper_bound"]
        f0 = next(iter(res["certificates"].values())).f0
        gaps = certified_gap(torch.as_tensor(ub), torch.as_tensor(lb), torch.as_tensor(f0)).numpy()
        which = np.stack([res["certificates"][S].lower_bound for S in sets]).argmin(0)
        method = np.array([res["certificates"][sets[k]].method[r] for r, k in enumerate(which)])
        for p in points:  # each point's value on its own victim set (rows without one: f0)
            vs = _victim_sets(problem, p)
            v = f0.copy()
            for S in set(vs) - {()}:
                rows = np.array([x == S for x in vs])
                v[rows] = objective64(problem.restricted(S), S, p)[rows]
            vals_all.append(v)
        vals = np.stack(vals_all)
        viol = int(np.sum(lb[None] > vals + 1e-9 * (np.abs(vals) + 1)))
        greedy_sets = _victim_sets(problem, points[0])
        best_sets = [sets[k] for k in res["best_set"]]
        extra = {
            "victim_sets": {",".join(map(str, S)): {"median_lower_bound": float(np.median(res["certificates"][S].lower_bound)),
                                                      "median_upper_bound": float(np.median(res["certificates"][S].upper_bound)),
                                                      "rows_best": int(sum(b == S for b in best_sets))}
                            for S in sets},
            "best_set_certified": float(np.mean(res["best_set_certified"])),
            "greedy_set_is_best": float(np.mean([g == b for g, b in zip(greedy_sets, best_sets)])),
            "greedy_set_certified_optimal": float(np.mean([g == b and c for g, b, c in
                                                          zip(greedy_sets, best_sets, res["best_set_certified"])])),
            "first_rows": [{"best_set": list(best_sets[r]), "certified": bool(res["best_set_certified"][r]),
                            "greedy_set": list(greedy_sets[r]),
                            "intervals": {",".join(map(str, S)): [float(res["certificates"][S].lower_bound[r]),
                                                                  float(res["certificates"][S].upper_bound[r])]
                                          for S in sets}} for r in range(min(3, B))],
        }  # fmt: skip
    finite = gaps[np.isfinite(gaps)]
    counts = dict(zip(*np.unique(method, return_counts=True)))
    return {
        "options": {k: v for k, v in options.items()},
        "seconds": seconds,
        "ms_per_row": 1000 * seconds / B,
        "median_certified_gap": float(np.median(finite)) if finite.size else None,
        "p90_certified_gap": float(np.percentile(finite, 90)) if finite.size else None,
        "share_within_1pct": float(np.mean(gaps <= 0.01)),
        "share_within_10pct": float(np.mean(gaps <= 0.1)),
        "bound_methods": {str(k): int(v) for k, v in counts.items()},
        "valid": {"points_checked": int(vals.size), "violations": viol},
        **extra,
        "rows": [{"lower_bound": float(lb[r]), "upper_bound": float(ub[r]), "f0": float(f0[r]),
                  "certified_gap": float(gaps[r]), "method": str(method[r])} for r in range(B)],
    }  # fmt: skip
