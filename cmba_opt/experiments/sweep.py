"""Sweeps: a TOML spec over tasks x attacks x solvers x eps x norms x victims x seeds, run into the store.

Spec (every key of a ``[[grid]]`` block is a list; a block is the product of its lists, the sweep
is the union of its blocks, duplicates removed)::

    [sweep]
    episodes = 16          # per cell
    max_steps = 1000
    agents = "zoo"         # or a checkpoint path
    dynamics = "zoo"
    batch_rows = 1024      # episode rows batched together in one job (not part of a cell's config)
    device = "cpu"         # torch device of the models and solves; part of a cell's config unless cpu
    solver_options = "default"   # cmba's pgd preset (name or JSON table); attack_options: MAD's, the critic
                                 # attack's and Lin et al.'s search (a pgd preset name or overrides of theirs)

    [[grid]]
    tasks = ["Ant-4x2"]
    attacks = ["uniform", "gaussian", "cmba"]
    eps = [0.025, 0.05, 0.075, 0.1]
    norms = ["inf"]
    victims = [[0], [1], [2], [3], [0, 1, 2, 3]]
    selection = ["fixed"]          # cmba only: fixed | random | greedy | learned | exact
    n_victims = [1]                # for selections other than fixed
    solver = ["pgd"]               # cmba only
    targets = ["paper"]            # cmba only: paper (Appendix A) or KEY=VALUE pairs, e.g. "1=3.14"
    horizons = [1]                 # cmba only: predicted steps the target distance is summed over
    fractions = [1.0]              # attack only this share of each episode's steps (the timed attack; every
                                   # family that solves a problem: cmba, mad, critic, adversarial-policy)
    timings = ["decrease"]         # with fractions < 1: choose the steps by the predicted decrease, or "random"
    seeds = [0]
    # attack_options / solver_options here: this block's, over [sweep]'s (e.g. a spec that pins the preset
    # its stored cells ran)

A cell's config includes the SHA-256 of the agent and dynamics files it used, so results of other
models are never mixed in. Cells of one task, agents, episodes, max_steps and dynamics are batched
into jobs (:func:`plan_jobs`): a job runs its cells in lockstep with
:func:`~cmba_opt.evaluation.evaluate_many`, so the cMBA problems of all its episodes are solved in
one batch per timestep. Jobs run on local worker processes (default 2, one torch thread each) or
on Ray (``executor="ray"``, the ``ray`` extra); finished cells go to the
:class:`~cmba_opt.experiments.store.ResultStore` as their job completes, and a rerun skips them.
A cell's returns do not depend on which cells share its job except through floating-point
differences of batched matrix products, which the chaotic MuJoCo dynamics can amplify over an
episode (the same spec run the same way gives the same rows bit for bit).
"""

from __future__ import annotations

import hashlib
import itertools
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import tomllib
from tqdm.auto import tqdm

from cmba_opt.attacks import ATTACKS, code_marker, family, load_models
from cmba_opt.errors import CmbaError
from cmba_opt.experiments.store import ResultStore, config_hash
from cmba_opt.formulations.problems import Target
from cmba_opt.formulations.sets import check_eps, parse_norm
from cmba_opt.nn import weights_path
from cmba_opt.solvers.presets import PRESETS, preset_named
from cmba_opt.tasks import get_task

GRID_KEYS = {"tasks", "attacks", "eps", "norms", "victims", "selection", "n_victims", "solver", "targets", "horizons",
             "fractions", "timings", "seeds", "attack_options", "solver_options"}  # fmt: skip
SWEEP_KEYS = {"episodes", "max_steps", "agents", "dynamics", "critic", "solver_options", "attack_options", "budget",
              "batch_rows", "device"}  # fmt: skip


@cache
def _file_sha(path: str) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def model_id(kind: str, spec: str, task_name: str, fresh: bool = False, stem: str | None = None) -> str:
    """``spec@sha`` of the weights file an agents / dynamics / adversary / critic spec resolves to
    (``random`` stays); ``zoo`` is the zoo's file ``stem`` (default: ``kind``)."""
    from cmba_opt.agents.zoo import ZOO_DIR

    if spec == "random":
        return "random"
    if kind not in ("agents", "dynamics", "adversary", "critic"):
        raise CmbaError(f"unknown model kind {kind!r}")
    if kind == "agents":
        from cmba_opt.agents.libraries import is_library_spec, library_files
        from cmba_opt.agents.outside import is_outside_spec, outside_files

        if is_library_spec(spec) or is_outside_spec(spec):  # a library's or TorchScript files, a factory's source
            h = hashlib.sha256()
            files = library_files(spec) if is_library_spec(spec) else outside_files(spec, get_task(task_name))
            for f in files:
                h.update(f.read_bytes())
            return f"{spec}@{h.hexdigest()[:16]}"
    f = weights_path((ZOO_DIR / task_name / (stem or kind)) if spec == "zoo" else Path(spec))
    if not f.exists():
        raise CmbaError(f"{kind} {spec!r} for {task_name}: {f} does not exist")
    sha = hashlib.sha256(f.read_bytes()).hexdigest()[:16] if fresh else _file_sha(str(f))
    return f"{spec}@{sha}"


def load_spec(path: str | Path) -> dict[str, Any]:
    try:
        spec = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise CmbaError(f"sweep spec {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise CmbaError(f"sweep spec {path} is not valid TOML: {exc}") from None
    if "grid" not in spec:
        raise CmbaError(f"sweep spec {path} has no [[grid]] block")
    bad = set(spec.get("sweep", {})) - SWEEP_KEYS
    if bad:
        raise CmbaError(f"unknown [sweep] key {sorted(bad)[0]!r}; known keys: {', '.join(sorted(SWEEP_KEYS))}")
    for g in spec["grid"]:
        bad = set(g) - GRID_KEYS
        if bad:
            raise CmbaError(f"unknown [[grid]] key {sorted(bad)[0]!r}; known keys: {', '.join(sorted(GRID_KEYS))}")
    return spec


def cells(spec: dict[str, Any]) -> list[dict[str, Any]]:
    """The distinct cell configs of a spec, in a stable order."""
    base = {"episodes": 16, "max_steps": 1000, "agents": "zoo", "dynamics": "zoo", "budget": "shared",
            "solver_options": {}, **{k: v for k, v in spec.get("sweep", {}).items() if k != "batch_rows"}}  # fmt: skip
    if base.get("device", "cpu") == "cpu":  # cells computed on the CPU keep the hashes they had before --device
        base.pop("device", None)
    out, seen = [], set()
    for g in spec["grid"]:
        lists = {
            "task": g.get("tasks", ["HalfCheetah-2x3"]),
            "attack": g.get("attacks", ["none"]),
            "eps": g.get("eps", [0.1]),
            "norm": g.get("norms", ["inf"]),
            "victims": g.get("victims", [[0]]),
            "selection": g.get("selection", ["fixed"]),
            "n_victims": g.get("n_victims", [1]),
            "solver": g.get("solver", ["pgd"]),
            "target": g.get("targets", ["paper"]),
            "horizon": g.get("horizons", [1]),
            "fraction": g.get("fractions", [1.0]),
            "timing": g.get("timings", ["decrease"]),
            "seed": g.get("seeds", [0]),
        }
        _check_grid(lists)
        for values in itertools.product(*lists.values()):
            c = dict(zip(lists, values))
            c["norm"] = str(parse_norm(c["norm"]))
            c["eps"] = float(check_eps(c["eps"]))
            c["victims"] = sorted(int(v) for v in c["victims"])
            own = {k: g[k] for k in ("attack_options", "solver_options") if k in g}  # the block's, over [sweep]'s
            cell = family(c["attack"]).cell_config({**base, **own, **c})  # what the family reads, as it records it
            key = config_hash(cell)
            if key not in seen:
                seen.add(key)
                out.append(cell)
    return out


def _check_grid(lists: dict[str, list]) -> None:
    """Reject bad names and shapes before anything runs (a worker would fail much later)."""
    from cmba_opt.attacks.cmba import SELECTIONS
    from cmba_opt.solvers import solver_names

    for key, value in lists.items():
        if not isinstance(value, list):
            raise CmbaError(f"[[grid]] {key} must be a list, got {value!r}")
    for v in lists["victims"]:
        if not isinstance(v, list):
            raise CmbaError(f"[[grid]] victims must be a list of lists of agent indices, e.g. [[0], [1, 2]]; got {v!r}")
    for t in lists["task"]:
        get_task(t)
    for a in lists["attack"]:
        if a not in ATTACKS:
            raise CmbaError(f"unknown attack {a!r} in the sweep spec: choose from {', '.join(ATTACKS)}")
    for sel in lists["selection"]:
        if sel not in SELECTIONS:
            raise CmbaError(f"unknown selection {sel!r} in the sweep spec: choose from {', '.join(SELECTIONS)}")
    for sol in lists["solver"]:
        if sol not in solver_names():
            raise CmbaError(f"unknown solver {sol!r} in the sweep spec: choose from {', '.join(solver_names())}")
    for tgt in lists["target"]:
        if not isinstance(tgt, str):
            raise CmbaError(f"[[grid]] targets are strings such as \"paper\" or \"1=3.14,8=0\"; got {tgt!r}")
    for f in lists["fraction"]:
        if isinstance(f, bool) or not isinstance(f, (int, float)) or not 0.0 < f <= 1.0:
            raise CmbaError(f"[[grid]] fractions are attacked shares of the steps in (0, 1], got {f!r} (for no attack "
                            "use attacks = [\"none\"])")  # fmt: skip
    for tm in lists["timing"]:
        if tm not in ("decrease", "random"):
            raise CmbaError(f"[[grid]] timings are \"decrease\" (the predicted decrease) or \"random\", got {tm!r}")
    for h in lists["horizon"]:
        if isinstance(h, bool) or not isinstance(h, int) or h < 1:
            raise CmbaError(f"cMBA horizons are integers >= 1 (grid key horizons, --horizon), got {h!r}")
    if "cmba" not in lists["attack"]:
        return  # targets and horizons are cmba's options; other attacks ignore them
    for tgt in lists["target"]:
        for t in lists["task"]:
            try:
                Target.parse(tgt, get_task(t))
            except CmbaError as exc:
                raise CmbaError(f"[[grid]] target {tgt!r} on {t}: {exc} (set targets = [\"KEY=VALUE\"])") from None
    if any(h != 1 for h in lists["horizon"]):
        if any(s not in ("pgd", "casadi") for s in lists["solver"]):
            raise CmbaError("[[grid]] horizons > 1 need solver = [\"pgd\"] or [\"casadi\"] (the MIQP checker "
                            "linearises the one-step objective)")  # fmt: skip
        if "exact" in lists["selection"]:
            raise CmbaError("[[grid]] horizons > 1 do not go with selection \"exact\" (the MIQP checker is one-step)")


def with_model_ids(cell: dict[str, Any]) -> dict[str, Any]:
    """The cell with the agents/dynamics specs replaced by ``spec@sha`` of the files they resolve to."""
    c = dict(cell)
    c["agents"] = model_id("agents", cell["agents"], cell["task"])
    needs = family(cell["attack"]).needs
    c["dynamics"] = model_id("dynamics", cell["dynamics"], cell["task"]) if "dynamics" in needs else None
    if "adversary" in needs:  # the adversary's weights are part of the cell
        c["adversary"] = model_id("adversary", "zoo", cell["task"])
    if "critic" in needs:  # so is the fitted critic's (the family's zoo critic unless the sweep names one)
        c["critic"] = model_id("critic", cell.get("critic") or "zoo", cell["task"],
                               stem=family(cell["attack"]).zoo_critic(cell["task"], cell.get("eps"), cell.get("norm", "inf"),
                                                                      cell.get("victims")))  # fmt: skip
    return c


def run_cell(cell: dict[str, Any]) -> list[dict[str, Any]]:
    """Evaluate one cell; returns one row per episode (columns of the store)."""
    return run_cells([cell])[0]


def run_cells(group: list[dict[str, Any]]) -> list[list[dict[str, Any]]]:
    """Evaluate cells of one task, agents, episodes and max_steps in lockstep (:func:`evaluate_many`).

    Their cMBA problems are solved in one batch per timestep; returns each cell's episode rows.
    """
    import torch

    from cmba_opt.agents import load_agents
    from cmba_opt.attacks import make_attack
    from cmba_opt.evaluation import evaluate_many

    torch.set_num_threads(1)
    head = group[0]
    if any(_job_key(c)[:4] != _job_key(head)[:4] or c.get("device") != head.get("device") for c in group):
        raise CmbaError("run_cells takes cells of one task, agents, episodes, max_steps and device")
    task = get_task(head["task"])
    for cell in group:
        for kind in ("agents", "dynamics", "adversary", "critic"):  # the files must still be the ones the cell was planned with
            spec = cell.get(kind)
            stem = (family(cell["attack"]).zoo_critic(cell["task"], cell.get("eps"), cell.get("norm", "inf"), cell.get("victims"))
                    if kind == "critic" else None)  # fmt: skip
            if spec and "@" in spec and model_id(kind, spec.rsplit("@", 1)[0], cell["task"], fresh=True, stem=stem) != spec:
                raise CmbaError(f"{kind} file of {cell['task']} changed since the sweep was planned; run the sweep again")
    device = head.get("device")
    team = load_agents(head["agents"].rsplit("@", 1)[0], task, device=device)
    loaded: dict[tuple, Any] = {}  # each model once per job: the cells' problems batch by the models' identity
    attacks = []
    for cell in group:
        models = load_models(cell["attack"], task, team=team, dynamics=(cell.get("dynamics") or "zoo").rsplit("@", 1)[0],
                             critic=(cell.get("critic") or "zoo").rsplit("@", 1)[0],
                             victims=tuple(cell["victims"]) or (0,), device=device, cache=loaded,
                             eps=cell.get("eps"), norm=cell.get("norm", "inf"))  # fmt: skip
        attack = make_attack(cell["attack"], task, **models, **settings_of(cell))
        ran = PRESETS[attack.preset] if getattr(attack, "preset", None) and cell["attack"] == "cmba" else {}
        if cell["attack"] == "cmba" and ran != (cell.get("solver_defaults") or {}):
            raise CmbaError(f"a {cell['task']} cell planned with solver defaults {cell.get('solver_defaults')} would run "
                            f"preset {attack.preset!r}: plan the sweep again")  # fmt: skip
        attacks.append(attack)
    results = evaluate_many(task, team, attacks, episodes=[c["episodes"] for c in group],
                            seeds=[c["seed"] for c in group], max_steps=head["max_steps"])  # fmt: skip
    return [_rows(cell, res) for cell, res in zip(group, results)]


def settings_of(cell: dict[str, Any]) -> dict[str, Any]:
    """The :class:`~cmba_opt.attacks.AttackSettings` of a planned cell, only those its family reads:
    cMBA's solver options are its preset (from ``solver_defaults``) and overrides."""
    cls = family(cell["attack"])
    out: dict[str, Any] = {"eps": cell["eps"], "norm": cell["norm"], "victims": tuple(cell["victims"]) or (0,),
                           "budget": cell["budget"], "fraction": cell.get("fraction"),
                           "timing": cell.get("timing", "decrease")}  # fmt: skip
    if "solver_options" in cls.reads:
        opts = cell["solver_options"] or None
        if cell.get("solver_defaults"):
            opts = {"preset": preset_named(cell["solver_defaults"], cell["norm"], cell["task"]), **cell["solver_options"]}
        out.update(solver=cell["solver"] or "pgd", selection=cell["selection"] or "fixed", n_victims=cell["n_victims"],
                   solver_options=opts, target=cell.get("target"), horizon=cell.get("horizon", 1))  # fmt: skip
    if "attack_options" in cls.reads:
        out["attack_options"] = cls.settings_options(cell)
    return out


def _rows(cell: dict[str, Any], res) -> list[dict[str, Any]]:
    def per_ep(a: np.ndarray, f) -> list[float | None]:
        return [None if np.all(np.isnan(r)) else float(f(r[~np.isnan(r)])) for r in a]

    eps_tol = 1e-9 * max(1.0, cell["eps"])
    rows = []
    stats = {k: per_ep(v, np.mean) for k, v in res.solver_stats.items()}
    mx = {k: per_ep(v, np.max) for k, v in res.norms.items()}
    viol, obj = per_ep(res.budget_violation, np.max), per_ep(res.objective, np.mean)
    for k in range(cell["episodes"]):
        rows.append({
            "episode": k, "task": cell["task"], "attack": cell["attack"], "solver": cell["solver"],
            "selection": cell["selection"], "eps": cell["eps"], "norm": cell["norm"], "victims": cell["victims"],
            "n_victims": cell["n_victims"], "seed": cell["seed"], "agents": cell["agents"], "dynamics": cell["dynamics"],
            "return": float(res.returns[k]), "length": int(res.lengths[k]),
            "max_l1": mx["l1"][k], "max_l2": mx["l2"][k], "max_linf": mx["linf"][k],
            "max_budget_violation": viol[k],
            "steps_over_budget": int(np.nansum(res.budget_violation[k] > eps_tol)),
            "mean_objective": obj[k],
            "mean_solver_ms": stats.get("solver_ms", [None] * cell["episodes"])[k],
            "mean_iterations": stats.get("iterations", [None] * cell["episodes"])[k],
            "attacked_fraction": stats["attacked"][k] if "attacked" in stats else None,
            "code": code_marker(cell["attack"]),
        })  # fmt: skip
    return rows


def _job_key(cell: dict[str, Any]) -> tuple:
    return (cell["task"], cell["agents"], cell["episodes"], cell["max_steps"], cell.get("dynamics"), cell.get("device"))


# A rough cost of one attacked step of a cell, per family (relative; ms per step of 4 HalfCheetah-2x3
# rows, the demo's cells, measured 2026-12-18: cMBA default 185-215, strongest 90, critic 55, MAD 37,
# the noise baselines and no attack about 1). It only balances the jobs of a sweep; greedy and exact
# victim selection solve one problem per subset.
STEP_COST: dict[str, float] = {"cmba": 8.0, "strongest": 4.0, "lookahead": 4.0, "critic": 1.5, "mad": 1.0,
                               "adversarial-policy": 0.5}  # fmt: skip


def step_cost(cell: dict[str, Any]) -> float:
    """:data:`STEP_COST` of the cell's family (0.05 for those not listed), times the victim subsets
    a greedy or exact selection tries."""
    w = STEP_COST.get(cell["attack"], 0.05)
    if cell["attack"] == "cmba" and cell.get("selection") in ("greedy", "exact"):
        w *= 1.2
    return w


def plan_jobs(todo: list[dict[str, Any]], workers: int, batch_rows: int) -> list[list[dict[str, Any]]]:
    """Group cells that can run in lockstep (same task, agents, episodes, max_steps, dynamics) into jobs.

    A job holds at most ``batch_rows`` episode rows (one cell always fits); a group is split into at
    least ``workers`` jobs when it has that many cells, so every worker gets work, and its cells are
    dealt out by their :func:`step_cost`, the dearest first to the cheapest job with room (longest
    processing time first), so the jobs of one group take about as long. A killed sweep loses only
    the jobs in flight; their cells run again on the next call.
    """
    if batch_rows < 1:
        raise CmbaError(f"batch_rows must be >= 1, got {batch_rows}")
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for cell in todo:
        groups.setdefault(_job_key(cell), []).append(cell)
    jobs = []
    for group in groups.values():
        room = max(1, batch_rows // group[0]["episodes"])  # whole cells per job
        n_jobs = max(-(-len(group) // room), min(max(workers, 1), len(group)))
        parts: list[list[dict[str, Any]]] = [[] for _ in range(n_jobs)]
        load = [0.0] * n_jobs
        for cell in sorted(group, key=step_cost, reverse=True):  # stable: equal costs keep the planned order
            j = min((k for k in range(n_jobs) if len(parts[k]) < room), key=lambda k: load[k])
            parts[j].append(cell)
            load[j] += step_cost(cell)
        jobs.extend(p for p in parts if p)
    return jobs


def init_worker() -> None:
    """A sweep worker's setup: one torch thread, and (on Linux) a SIGTERM when the sweep's process
    dies, however it dies, so a killed sweep leaves no worker computing cells nobody will store
    (the store holds every finished cell already; a rerun resumes)."""
    import torch

    torch.set_num_threads(1)
    die_with_parent()


def die_with_parent() -> None:
    """Ask the kernel to send this process SIGTERM when its parent exits (``prctl(PR_SET_PDEATHSIG)``;
    Linux only, a no-op elsewhere). If the parent is already gone, exit now."""
    import ctypes
    import os
    import signal
    import sys

    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # no libc prctl: keep the default (orphans run to the job's end)
        return
    import multiprocessing as mp

    parent = mp.parent_process()
    if parent is not None and os.getppid() != parent.pid:  # it died before the call: nobody reads our results
        os._exit(1)


def run_sweep(
    spec: dict[str, Any],
    store: ResultStore,
    *,
    executor: str = "local",
    workers: int = 2,
    progress: bool = True,
    runner: Callable[[list[dict[str, Any]]], list[list[dict[str, Any]]]] = run_cells,
    batch_rows: int | None = None,
) -> dict[str, int]:
    """Run the cells of ``spec`` that the store lacks, in jobs of cells batched together
    (:func:`plan_jobs`, ``batch_rows`` from the spec's ``[sweep]`` or 1024); returns counts of cells
    run, skipped and failed."""
    batch_rows = int(batch_rows or spec.get("sweep", {}).get("batch_rows", 1024))
    todo, skipped = [], 0
    for cell in cells(spec):
        full = with_model_ids(cell)
        if store.done(config_hash(full), full["episodes"]):
            skipped += 1
        else:
            todo.append(full)
    jobs = plan_jobs(todo, workers, batch_rows)
    bar = tqdm(total=len(todo), desc="sweep cells", disable=not progress)
    failures: list[tuple[dict[str, Any], str]] = []

    def finished(job: list[dict[str, Any]], get) -> None:
        try:
            results = get()
            for cell, rows in zip(job, results):
                store.add_cell(cell, rows)
        except Exception as exc:  # one bad job must not cost the others their results
            failures.extend((cell, f"{type(exc).__name__}: {exc}") for cell in job)
        bar.update(len(job))

    if executor == "local":
        if workers <= 1:
            for job in jobs:
                finished(job, lambda job=job: runner(job))
        else:
            import multiprocessing as mp

            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=init_worker) as pool:
                futures = {pool.submit(runner, job): job for job in jobs}
                for fut in as_completed(futures):
                    finished(futures[fut], fut.result)
    elif executor == "ray":
        try:
            import ray
        except ImportError:
            raise CmbaError("the ray executor needs the ray package: pip install 'cmba-opt[ray]'") from None
        if not ray.is_initialized():
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        remote = ray.remote(num_cpus=1)(runner)
        pending = {remote.remote(job): job for job in jobs}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                job = pending.pop(ref)
                finished(job, lambda ref=ref: ray.get(ref))
    else:
        raise CmbaError(f"unknown executor {executor!r}: use 'local' or 'ray'")
    bar.close()
    for cell, msg in failures:
        print(f"cell failed ({cell['task']} {cell['attack']} eps={cell['eps']} victims={cell['victims']}): {msg}")
    return {"run": len(todo) - len(failures), "skipped": skipped, "failed": len(failures)}
