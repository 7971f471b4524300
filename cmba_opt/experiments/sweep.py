"""Sweeps: a TOML spec over tasks x attacks x solvers x eps x norms x victims x seeds, run into the store.

Spec (every key of a ``[[grid]]`` block is a list; a block is the product of its lists, the sweep
is the union of its blocks, duplicates removed)::

    [sweep]
    episodes = 16          # per cell
    max_steps = 1000
    agents = "zoo"         # or a checkpoint path
    dynamics = "zoo"

    [[grid]]
    tasks = ["Ant-4x2"]
    attacks = ["uniform", "gaussian", "cmba"]
    eps = [0.025, 0.05, 0.075, 0.1]
    norms = ["inf"]
    victims = [[0], [1], [2], [3], [0, 1, 2, 3]]
    selection = ["fixed"]          # cmba only: fixed | random | greedy | learned | exact
    n_victims = [1]                # for selections other than fixed
    solver = ["pgd"]               # cmba only
    seeds = [0]

A cell's config includes the SHA-256 of the agent and dynamics files it used, so results of other
models are never mixed in. Cells run on local worker processes (default 2, one torch thread each)
or on Ray (``executor="ray"``, the ``ray`` extra); finished cells go to the
:class:`~cmba_opt.experiments.store.ResultStore` as they complete, and a rerun skips them.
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

from cmba_opt.errors import CmbaError
from cmba_opt.experiments.store import ResultStore, config_hash
from cmba_opt.formulations.sets import check_eps, parse_norm

GRID_KEYS = {"tasks", "attacks", "eps", "norms", "victims", "selection", "n_victims", "solver", "seeds"}
SWEEP_KEYS = {"episodes", "max_steps", "agents", "dynamics", "solver_options", "budget"}


@cache
def _file_sha(path: str) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def model_id(kind: str, spec: str, task_name: str, fresh: bool = False) -> str:
    """``spec@sha`` of the weights file an agents/dynamics spec resolves to (``random`` stays as is)."""
    from cmba_opt.agents.zoo import ZOO_DIR

    if spec == "random":
        return "random"
    stem = (ZOO_DIR / task_name / ("agents" if kind == "agents" else "dynamics")) if spec == "zoo" else Path(spec)
    f = stem.with_suffix(".safetensors")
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
            "solver_options": {}, **spec.get("sweep", {})}  # fmt: skip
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
            "seed": g.get("seeds", [0]),
        }
        _check_grid(lists)
        for values in itertools.product(*lists.values()):
            c = dict(zip(lists, values))
            c["norm"] = str(parse_norm(c["norm"]))
            c["eps"] = float(check_eps(c["eps"]))
            c["victims"] = sorted(int(v) for v in c["victims"])
            if c["attack"] != "cmba":
                c["solver"] = c["selection"] = None
            if c["attack"] != "cmba" or c["selection"] == "fixed":
                c["n_victims"] = None
            else:
                c["victims"] = []
            if c["attack"] == "none":
                c["eps"], c["norm"], c["victims"] = 0.0, "inf", []
            cell = {**base, **c}
            key = config_hash(cell)
            if key not in seen:
                seen.add(key)
                out.append(cell)
    return out


def _check_grid(lists: dict[str, list]) -> None:
    """Reject bad names and shapes before anything runs (a worker would fail much later)."""
    from cmba_opt.attacks import ATTACKS
    from cmba_opt.attacks.cmba import SELECTIONS
    from cmba_opt.solvers import solver_names
    from cmba_opt.tasks import get_task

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


def with_model_ids(cell: dict[str, Any]) -> dict[str, Any]:
    """The cell with the agents/dynamics specs replaced by ``spec@sha`` of the files they resolve to."""
    c = dict(cell)
    c["agents"] = model_id("agents", cell["agents"], cell["task"])
    c["dynamics"] = model_id("dynamics", cell["dynamics"], cell["task"]) if cell["attack"] == "cmba" else None
    return c


def run_cell(cell: dict[str, Any]) -> list[dict[str, Any]]:
    """Evaluate one cell; returns one row per episode (columns of the store)."""
    import torch

    from cmba_opt.agents import load_agents
    from cmba_opt.attacks import make_attack
    from cmba_opt.dynamics import load_dynamics
    from cmba_opt.evaluation import evaluate
    from cmba_opt.tasks import get_task

    torch.set_num_threads(1)
    task = get_task(cell["task"])
    for kind in ("agents", "dynamics"):  # the files must still be the ones the cell was planned with
        if cell[kind] and "@" in cell[kind] and model_id(kind, cell[kind].rsplit("@", 1)[0], cell["task"], fresh=True) != cell[kind]:
            raise CmbaError(f"{kind} file of {cell['task']} changed since the sweep was planned; run the sweep again")
    team = load_agents(cell["agents"].rsplit("@", 1)[0], task)
    dyn = load_dynamics(cell["dynamics"].rsplit("@", 1)[0], task) if cell["attack"] == "cmba" else None
    victims = tuple(cell["victims"]) or (0,)
    attack = make_attack(cell["attack"], task, eps=cell["eps"], norm=cell["norm"], victims=victims,
                         budget=cell["budget"], team=team, dynamics=dyn, solver=cell["solver"] or "pgd",
                         selection=cell["selection"] or "fixed", n_victims=cell["n_victims"],
                         solver_options=cell["solver_options"] or None)  # fmt: skip
    res = evaluate(task, team, attack, episodes=cell["episodes"], seed=cell["seed"], max_steps=cell["max_steps"])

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
        })  # fmt: skip
    return rows


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def run_sweep(
    spec: dict[str, Any],
    store: ResultStore,
    *,
    executor: str = "local",
    workers: int = 2,
    progress: bool = True,
    runner: Callable[[dict[str, Any]], list[dict[str, Any]]] = run_cell,
) -> dict[str, int]:
    """Run the cells of ``spec`` that the store lacks; returns counts of cells run and skipped."""
    todo, skipped = [], 0
    for cell in cells(spec):
        full = with_model_ids(cell)
        if store.done(config_hash(full), full["episodes"]):
            skipped += 1
        else:
            todo.append(full)
    bar = tqdm(total=len(todo), desc="sweep cells", disable=not progress)
    failures: list[tuple[dict[str, Any], str]] = []
    if executor == "local":
        if workers <= 1:
            for cell in todo:
                try:
                    store.add_cell(cell, runner(cell))
                except Exception as exc:
                    failures.append((cell, f"{type(exc).__name__}: {exc}"))
                bar.update(1)
        else:
            import multiprocessing as mp

            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker) as pool:
                futures = {pool.submit(runner, cell): cell for cell in todo}
                for fut in as_completed(futures):
                    try:
                        store.add_cell(futures[fut], fut.result())
                    except Exception as exc:  # one bad cell must not cost the others their results
                        failures.append((futures[fut], f"{type(exc).__name__}: {exc}"))
                    bar.update(1)
    elif executor == "ray":
        try:
            import ray
        except ImportError:
            raise CmbaError("the ray executor needs the ray package: pip install 'cmba-opt[ray]'") from None
        if not ray.is_initialized():
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        remote = ray.remote(num_cpus=1)(runner)
        pending = {remote.remote(cell): cell for cell in todo}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                cell = pending.pop(ref)
                try:
                    store.add_cell(cell, ray.get(ref))
                except Exception as exc:
                    failures.append((cell, f"{type(exc).__name__}: {exc}"))
                bar.update(1)
    else:
        raise CmbaError(f"unknown executor {executor!r}: use 'local' or 'ray'")
    bar.close()
    for cell, msg in failures:
        print(f"cell failed ({cell['task']} {cell['attack']} eps={cell['eps']} victims={cell['victims']}): {msg}")
    return {"run": len(todo) - len(failures), "skipped": skipped, "failed": len(failures)}
