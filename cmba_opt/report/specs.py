"""The sweep specs of the paper's experiments (Section 4, Appendix B), as :mod:`~cmba_opt.experiments.sweep` dicts.

Every report reads its numbers from the results store through these specs, so a report never mixes
in rows of other models (the cells carry the SHA-256 of the agent and dynamics files) and an
experiment that shares cells with another (figure1 with the linf grid, table1 with both) computes
them once.
"""

from __future__ import annotations

from typing import Any

from cmba_opt.errors import CmbaError
from cmba_opt.report.paper_tables import TABLE1_EPS, TABLE2_EPS

PAPER_TASKS = ("Walker2d-2x3", "HalfCheetah-2x3", "HalfCheetah-6x1", "Ant-4x2")
N_AGENTS = {"Walker2d-2x3": 2, "HalfCheetah-2x3": 2, "HalfCheetah-6x1": 6, "Ant-4x2": 4}
# issue 6's linf budgets (the paper's Figure 1 range for each task)
LINF_EPS = {"Walker2d-2x3": [0.05, 0.1, 0.2], "HalfCheetah-2x3": [0.05, 0.1, 0.2],
            "HalfCheetah-6x1": [0.05, 0.1, 0.2], "Ant-4x2": list(TABLE1_EPS)}  # fmt: skip
BASELINES = ["uniform", "gaussian", "cmba"]
SELECTION_VARIANTS = ["random", "greedy", "learned"]  # figure4, besides best-fixed


def _singles(task: str) -> list[list[int]]:
    return [[i] for i in range(N_AGENTS[task])]


def linf_grid(tasks=PAPER_TASKS, horizon: int = 1) -> list[dict[str, Any]]:
    """Uniform, Gaussian and cMBA on every single victim of every task, at the linf budgets
    (cMBA's target summed over ``horizon`` predicted steps; 1 is the paper's problem (1))."""
    blocks = [{"tasks": [t], "attacks": BASELINES[:2], "eps": LINF_EPS[t], "norms": ["inf"], "victims": _singles(t)}
              for t in tasks]  # fmt: skip
    blocks += [{"tasks": [t], "attacks": ["cmba"], "eps": LINF_EPS[t], "norms": ["inf"], "victims": _singles(t),
                "horizons": [horizon]} for t in tasks]  # fmt: skip
    return blocks + [{"tasks": list(tasks), "attacks": ["none"]}]


def figure1(tasks=PAPER_TASKS) -> list[dict[str, Any]]:
    """The linf grid's cells on the fixed agent 0 (paper Figure 1) and the clean runs."""
    return [{"tasks": [t], "attacks": BASELINES, "eps": LINF_EPS[t], "norms": ["inf"], "victims": [[0]]}
            for t in tasks] + [{"tasks": list(tasks), "attacks": ["none"]}]  # fmt: skip


def _ant_table(norm: str, eps: list[float]) -> list[dict[str, Any]]:
    t = "Ant-4x2"
    return [
        {"tasks": [t], "attacks": BASELINES, "eps": eps, "norms": [norm], "victims": [*_singles(t), [0, 1, 2, 3]]},
        {"tasks": [t], "attacks": ["cmba"], "eps": eps, "norms": [norm], "selection": ["learned"], "n_victims": [1, 2]},
        {"tasks": [t], "attacks": ["none"]},
    ]


def table1() -> list[dict[str, Any]]:
    """Paper Table 1: Ant-4x2, linf, single agents and all four, learned selection of 1 and 2 agents."""
    return _ant_table("inf", list(TABLE1_EPS))


def table2() -> list[dict[str, Any]]:
    """Paper Table 2: the same rows under an l1 budget."""
    return _ant_table("1", list(TABLE2_EPS))


def figure4(tasks=PAPER_TASKS) -> list[dict[str, Any]]:
    """Paper Figure 4's random, greedy and learned victim selection (n_a = 1); its best fixed agent
    comes from the fixed single-victim cells of :func:`linf_grid`."""
    return [{"tasks": [t], "attacks": ["cmba"], "eps": LINF_EPS[t], "norms": ["inf"],
             "selection": SELECTION_VARIANTS, "n_victims": [1]} for t in tasks]  # fmt: skip


def figure11() -> list[dict[str, Any]]:
    """Paper Figure 11: Uniform, Gaussian, Lin et al.'s adversarial policy and cMBA on Ant-4x2 agent 0."""
    t = "Ant-4x2"
    return [{"tasks": [t], "attacks": BASELINES, "eps": list(TABLE1_EPS), "norms": ["inf"], "victims": [[0]]},
            {"tasks": [t], "attacks": ["adversarial-policy"], "eps": list(TABLE1_EPS), "norms": ["inf"], "victims": [[0]],
             "attack_options": LEGACY_SEARCH["adversarial-policy"]},
            {"tasks": [t], "attacks": ["none"]}]  # fmt: skip


SUITE_EXTRA = ["mad", "critic", "strongest"]  # the suite's attacks beyond the linf grid's, on every single victim
# the searches the suite's (and Figure 11's) stored cells of the model-free families ran: their defaults before
# the families got the frontier's (``mad-default`` ...); a block names them, so those cells keep their hashes
LEGACY_SEARCH = {"mad": "mad-8x30", "critic": "critic-8x30", "adversarial-policy": "action-match-30"}


def adversary_seat(task: str) -> int | None:
    """The seat of the zoo's adversarial policy of ``task`` (None when none is shipped)."""
    import json

    from cmba_opt.agents.zoo import ZOO_DIR

    path = ZOO_DIR / task / "adversary.json"
    return int(json.loads(path.read_text())["agent"]) if path.exists() else None


def attack_suite(tasks=PAPER_TASKS) -> list[dict[str, Any]]:
    """The attack suite's cells beyond the linf grid's (whose Uniform, Gaussian and cMBA cells, under
    the ``paper`` and the ``default`` presets, the suite reads from the two linf-grid specs): MAD,
    the critic attack and the strongest attack on every single victim at the linf budgets, Lin et
    al.'s adversarial policy on the seat the zoo has an adversary for, and the clean runs."""
    blocks = [{"tasks": [t], "attacks": [a], "eps": LINF_EPS[t], "norms": ["inf"], "victims": _singles(t),
               **({"attack_options": LEGACY_SEARCH[a]} if a in LEGACY_SEARCH else {})}
              for t in tasks for a in SUITE_EXTRA]  # fmt: skip
    for t in tasks:
        seat = adversary_seat(t)
        if seat is not None:
            blocks.append({"tasks": [t], "attacks": ["adversarial-policy"], "eps": LINF_EPS[t], "norms": ["inf"],
                           "victims": [[seat]], "attack_options": LEGACY_SEARCH["adversarial-policy"]})  # fmt: skip
    return blocks + [{"tasks": list(tasks), "attacks": ["none"]}]


CMBA_D_EPS = {"Walker2d-2x3": 0.1, "HalfCheetah-2x3": 0.1, "HalfCheetah-6x1": 0.1, "Ant-4x2": 0.05}


def cmba_d(tasks=PAPER_TASKS) -> list[dict[str, Any]]:
    """cMBA-D: cMBA with the data-driven failure state (``--target data``) on agent 0 of every task
    at one linf eps of the grid (:data:`CMBA_D_EPS`), each beside the linf grid's cell of the paper's
    target (same preset, episodes and reset seeds)."""
    return [{"tasks": [t], "attacks": ["cmba"], "eps": [CMBA_D_EPS[t]], "norms": ["inf"], "victims": [[0]],
             "targets": ["data"]} for t in tasks]  # fmt: skip


TIMED_EPS = {"Walker2d-2x3": 0.1, "Ant-4x2": 0.05}  # the timed attack's cells: agent 0 at one linf eps of the grid
TIMED_FRACTIONS = [0.1, 0.25, 0.5]


def timed(tasks=tuple(TIMED_EPS)) -> list[dict[str, Any]]:
    """The timed attack's curve: cMBA on agent 0 of each task at :data:`TIMED_EPS`, attacking a share
    ``k`` of :data:`TIMED_FRACTIONS` of the steps, chosen by the predicted decrease and at random;
    ``k = 1`` (every step) is the linf grid's cell of the same preset, and the clean runs."""
    return [{"tasks": [t], "attacks": ["cmba"], "eps": [TIMED_EPS[t]], "norms": ["inf"], "victims": [[0]],
             "fractions": [*TIMED_FRACTIONS, 1.0], "timings": ["decrease", "random"]} for t in tasks] + [
        {"tasks": list(tasks), "attacks": ["none"]}]  # fmt: skip


SPECS = {"linf-grid": linf_grid, "attack-suite": attack_suite, "cmba-d": cmba_d, "timed": timed, "figure11": figure11,
         "figure1": figure1, "table1": table1, "table2": table2, "figure4": figure4}  # fmt: skip


def spec(name: str, *, episodes: int = 16, max_steps: int = 1000, tasks=None, horizon: int = 1,
         preset: str = "paper") -> dict[str, Any]:
    """The sweep spec of experiment ``name`` with ``episodes`` per cell (``horizon``: linf-grid only),
    cMBA solved with the pgd ``preset`` (the paper's settings by default: these are its experiments)."""
    if name not in SPECS:
        raise CmbaError(f"no sweep spec for {name!r}: choose one of {', '.join(SPECS)}")
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise CmbaError(f"episodes must be a positive integer, got {episodes!r}")
    if horizon != 1 and name != "linf-grid":
        raise CmbaError(f"a cMBA horizon is an option of linf-grid only, not of {name!r}")
    build = SPECS[name]
    if name == "linf-grid":
        grid = linf_grid(tasks if tasks is not None else PAPER_TASKS, horizon)
    else:
        grid = build(tasks) if tasks is not None and name in ("figure1", "figure4", "attack-suite", "cmba-d", "timed") else build()
    if preset == "default":
        grid = pin_legacy_default(grid)
    return {"sweep": {"episodes": episodes, "max_steps": max_steps, "solver_options": preset}, "grid": grid}


# What ``default`` meant for cMBA under linf when the experiments' stored cells ran, where it has moved
# since (``solvers/presets.py:TASK_DEFAULTS``): Ant-4x2's ``default-action`` until 2026-12-21, now
# ``default-target`` (docs/solvers.md). The experiments' specs name it, so their cells keep their hashes
# and say which preset they ran.
LEGACY_DEFAULT = {"Ant-4x2": "default-action"}


def pin_legacy_default(grid: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``grid`` with every cMBA block's linf cells on a task of :data:`LEGACY_DEFAULT` in a block of their
    own that names the preset they ran (the others unchanged)."""
    out = []
    for g in grid:
        tasks, norms = g.get("tasks", ["HalfCheetah-2x3"]), g.get("norms", ["inf"])
        pinned = [t for t in tasks if t in LEGACY_DEFAULT]
        if "cmba" not in g.get("attacks", []) or "solver_options" in g or not pinned or "inf" not in norms:
            out.append(g)
            continue
        sel = g.get("selection", ["fixed"])
        if "learned" in sel:  # learned selection's default is the paper's one start: nothing to pin
            out.append({**g, "selection": ["learned"]})
            if len(sel) == 1:
                continue
            g = {**g, "selection": [x for x in sel if x != "learned"]}
        rest_tasks, rest_norms = [t for t in tasks if t not in LEGACY_DEFAULT], [n for n in norms if n != "inf"]
        if rest_tasks:
            out.append({**g, "tasks": rest_tasks})
        for t in pinned:
            if rest_norms:
                out.append({**g, "tasks": [t], "norms": rest_norms})
            out.append({**g, "tasks": [t], "norms": ["inf"], "solver_options": LEGACY_DEFAULT[t]})
    return out
