"""``cmba reproduce NAME``: run an experiment of the paper into the results store and write its report.

Names: ``linf-grid`` (issue 6's claim, every task and single victim), ``attack-suite`` (every
attack family on the linf grid's cells, judged by paired intervals: :func:`tables.attack_suite_table`), ``table1`` / ``table2``
(the paper's Ant-4x2 tables, beside the paper's numbers), ``figure1``, ``figure4``, ``figure11``
(the Lin et al. baseline), ``timed`` (the timed attack's return against the share of attacked steps,
:func:`tables.timed_curve`), ``traces`` (Figures 3, 6, 7) and ``frames`` (Figure 2). Sweep-based
reports compute only the cells their store lacks (kill and rerun to resume) and read every number
back from the store; ``--quick`` runs 2 episodes of 30 steps into a store of its own, to check the
pipeline, never to report.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from cmba_opt.errors import CmbaError
from cmba_opt.report import specs
from cmba_opt.report.paper_tables import TABLE1, TABLE1_EPS, TABLE2, TABLE2_EPS


def strongest_recipes(tasks=None) -> str:
    """Which recipe ``--attack strongest`` runs on each of ``tasks`` (the paper tasks by default), in words."""
    from cmba_opt.attacks.lookahead import StrongestAttack
    from cmba_opt.report.specs import PAPER_TASKS

    tasks = list(tasks or PAPER_TASKS)
    step = [t for t in tasks if StrongestAttack.zoo_critic(t) != "critic"]
    rest = [t for t in tasks if t not in step]
    out = "The strongest attack (`--attack strongest`) is "
    if step:
        from cmba_opt.report.robustness import step_at_text
        from cmba_opt.solvers.presets import STEP_EPS_MAX, strongest_options

        named = [t + (f" (up to linf eps {STEP_EPS_MAX[t]:g}{step_at_text(t)}, the clean-critic preset above"
                      + (" otherwise)" if step_at_text(t) else ")") if t in STEP_EPS_MAX else "")
                 + (" with the critic attack's answer on `Q^MAD` as a candidate"
                    if strongest_options(t, conditioned=True)["critic_candidate"] else "")
                 for t in step]  # fmt: skip
        out += (f"the improvement step over MAD on the zoo's `Q^MAD` (`critic-mad`) on {', '.join(named)}"
                + (" and " if rest else "."))  # fmt: skip
    if rest:
        from cmba_opt.report.robustness import alone_text

        out += f"the lookahead with its frozen preset and the clean critic on {', '.join(t + alone_text(t) for t in rest)}."
    return out


NAMES = ("linf-grid", "attack-suite", "cmba-d", "timed", "table1", "table2", "figure1", "figure4", "figure11", "traces", "frames")
DEFAULT_OUT = Path("docs/results")
QUICK = {"episodes": 2, "max_steps": 30}


def _sweep(name: str, store_path: Path, episodes: int, max_steps: int, workers: int, progress: bool, tasks=None,
           batch_rows: int | None = None, run: bool = True, horizon: int = 1, preset: str = "paper",
           device: str = "cpu"):  # fmt: skip
    from cmba_opt.experiments.store import ResultStore
    from cmba_opt.experiments.sweep import run_sweep
    from cmba_opt.report.tables import summarise

    spec = specs.spec(name, episodes=episodes, max_steps=max_steps, tasks=tasks, horizon=horizon, preset=preset)
    spec["sweep"]["device"] = device  # kept out of the cells' configs when cpu
    store = ResultStore(store_path)
    try:
        counts = (run_sweep(spec, store, workers=workers, progress=progress, batch_rows=batch_rows) if run
                  else {"run": 0, "skipped": 0, "failed": 0, "report_only": True})  # fmt: skip
        records = summarise(store, spec)
    finally:
        store.close()
    return counts, records


def _suffix(horizon: int, episodes: int, quick: bool) -> str:
    """The linf-grid report's file-name suffix: ``_T{T}`` for a horizon, ``_E{n}`` for a full run at
    other than the paper's 16 episodes (so neither overwrites the paper's ``linf_grid.md``)."""
    return (f"_T{horizon}" if horizon != 1 else "") + (f"_E{episodes}" if episodes != 16 and not quick else "")


def reproduce(
    name: str,
    *,
    episodes: int = 16,
    quick: bool = False,
    out_dir: Path | None = None,
    db: Path | None = None,
    workers: int = 2,
    progress: bool = True,
    tasks: tuple[str, ...] | None = None,
    batch_rows: int | None = None,
    run: bool = True,
    horizon: int = 1,
    preset: str = "paper",
    device: str = "cpu",
) -> dict[str, Any]:
    """Run experiment ``name`` and write its files under ``out_dir``; returns the summary it writes as JSON.

    ``run=False`` computes nothing: the report is written from the cells the store already has
    (missing cells show as n/a), e.g. for a sweep that is still running or was stopped.
    ``horizon`` (linf-grid only): cMBA's target over T predicted steps; the report goes to
    ``linf_grid_T{T}.md`` / ``.csv`` beside the paper's one-step ``linf_grid.md``; episodes other than 16 add
    ``_E{n}`` (:func:`_suffix`). ``preset``: the cmba attack's pgd preset (``paper``, the authors'
    settings, by default; the engine's ``default`` writes its files with the suffix ``_default``).
    """
    from cmba_opt.report import figures, tables, traces
    from cmba_opt.solvers.presets import split_preset

    preset, _ = split_preset(preset)
    tag = "" if preset == "paper" else f"_{preset}"

    if name not in NAMES:
        raise CmbaError(f"unknown experiment {name!r}: choose one of {', '.join(NAMES)}")
    if horizon != 1 and name != "linf-grid":
        raise CmbaError(f"a cMBA horizon is an option of linf-grid only, not of {name!r}")
    if tasks is not None:
        bad = [t for t in tasks if t not in specs.PAPER_TASKS]
        if bad:
            raise CmbaError(f"--tasks {bad[0]!r} is not a paper task: choose from {', '.join(specs.PAPER_TASKS)}")
    out_dir = Path(out_dir or (DEFAULT_OUT / "quick" if quick else DEFAULT_OUT))
    out_dir.mkdir(parents=True, exist_ok=True)
    db = Path(db or out_dir / "store.sqlite")
    E, T = (QUICK["episodes"], QUICK["max_steps"]) if quick else (episodes, 1000)
    t0 = time.perf_counter()
    summary: dict[str, Any] = {"name": name, "episodes": E, "max_steps": T, "quick": quick, "store": str(db),
                               "solver_preset": preset}  # fmt: skip

    if name == "attack-suite":  # the linf grid under both presets, and the suite's other attacks
        parts = {}
        for part, (spec_name, part_preset) in {"extra": ("attack-suite", "paper"), "paper": ("linf-grid", "paper"),
                                              "default": ("linf-grid", "default")}.items():  # fmt: skip
            t_part = time.perf_counter()
            counts, parts[part] = _sweep(spec_name, db, E, T, workers, progress, tasks, batch_rows, run, 1, part_preset,
                                         device=device)  # fmt: skip
            summary.setdefault("cells", {})[part] = {**counts, "wall_s": time.perf_counter() - t_part}
        md, rows, stats = tables.attack_suite_table(parts["paper"], parts["default"], parts["extra"])
        head = (f"# The attack suite: linf, every paper task and single victim, {E} episodes per cell (seed 0)\n\n"
                "The strongest cMBA is the `default` preset (cmba_opt/solvers/presets.py), one-step target "
                "(Appendix A); cMBA paper is the authors' settings. The critic is the fitted Q-function of the "
                "frozen team (`cmba fit-critic`, cmba_opt/agents/critic.py); Lin et al. only on the seat the zoo "
                f"has an adversary for. {strongest_recipes(tasks)}\n\n")  # fmt: skip
        stem = "attack_suite" + (f"_E{E}" if E != 64 and not quick else "")
        (out_dir / f"{stem}.md").write_text(head + md)
        tables.write_csv(out_dir / f"{stem}.csv", rows)
        summary.update(stats)
    elif name == "cmba-d":
        counts, records = _sweep(name, db, E, T, workers, progress, tasks, batch_rows, run, 1, preset, device=device)
        _, grid = _sweep("linf-grid", db, E, T, workers, progress, tasks, batch_rows, False, 1, preset, device=device)
        summary["cells"] = counts
        md, rows = tables.target_comparison(records, grid)
        head = (f"# cMBA-D: the data-driven failure state against the paper's target ({E} episodes, cMBA preset "
                f"`{preset}`, seed 0)\n\nThe failure states and their rule: cmba_opt/formulations/failure.py, "
                "cmba_opt/data/failure/. Paired over the same reset seeds.\n\n")  # fmt: skip
        stem = f"cmba_d_E{E}{tag}"
        (out_dir / f"{stem}.md").write_text(head + md)
        tables.write_csv(out_dir / f"{stem}.csv", rows)
        summary["rows"] = rows
    elif name == "timed":
        if tasks is not None and (bad := [t for t in tasks if t not in specs.TIMED_EPS]):
            raise CmbaError(f"--tasks {bad[0]!r} has no timed-attack cells: choose from {', '.join(specs.TIMED_EPS)}")
        counts, records = _sweep(name, db, E, T, workers, progress, tasks, batch_rows, run, 1, preset, device=device)
        summary["cells"] = counts
        md, rows = tables.timed_curve(records)
        head = (f"# The timed attack: cMBA (preset `{preset}`) on a share k of the steps ({E} episodes, seed 0)\n\n"
                "Steps chosen online by the predicted decrease of problem (1) (cmba_opt/attacks/timed.py), or at "
                "random with the same cap (the blind baseline); k = 1 is the linf grid's cell of the same preset. "
                "Paired over the same reset seeds.\n\n")  # fmt: skip
        stem = f"timed_E{E}{tag}"
        (out_dir / f"{stem}.md").write_text(head + md)
        tables.write_csv(out_dir / f"{stem}.csv", rows)
        summary["rows"] = rows
    elif name in ("linf-grid", "figure1", "figure4", "table1", "table2", "figure11"):
        counts, records = _sweep(name, db, E, T, workers, progress, tasks, batch_rows, run, horizon, preset, device=device)
        summary["cells"] = counts
        if name == "linf-grid":
            stem = "linf_grid" + _suffix(horizon, E, quick) + tag
            cmba_label = "cMBA" if horizon == 1 else f"cMBA [T={horizon}]"  # as tables.label names the cells
            md, rows, wins, total = tables.grid_check(records, cmba_label)
            med = sum(r["cmba_lowest_median"] for r in rows)
            worse = sum(r["diff_ci_low"] > 0 for r in rows)
            head = (f"cMBA's mean return is below both Uniform's and Gaussian's in **{wins} of {total}** cells "
                    f"({E} episodes each, seed 0, linf budget); its median return is the lowest in {med} of {total}. "
                    f"In {worse} of the {total - wins} other cells the 95% bootstrap interval of cMBA's mean minus "
                    f"the lower baseline's lies above 0.\n\n")  # fmt: skip
            head = f"cMBA solver preset: `{preset}` (cmba_opt/solvers/presets.py).\n\n" + head
            if horizon != 1:
                head = f"cMBA with its target over a horizon of T = {horizon} predicted steps.\n\n" + head
            if E > 16 and not quick:  # the grid's own 16-episode verdict, replicated (tables.replicate_check)
                _, grid16 = _sweep(name, db, 16, T, workers, progress, tasks, batch_rows, False, horizon, preset, device=device)
                text, rep = tables.replicate_check(records, grid16, cmba_label)
                head += text
                summary.update(rep)
            if preset != "paper" and not quick:  # beside the paper-settings grid: paired, the same reset seeds
                _, paper_recs = _sweep(name, db, E, T, workers, progress, tasks, batch_rows, False, horizon, "paper", device=device)
                cmp_md, cmp_rows = tables.preset_comparison(records, paper_recs, preset, cmba_label)
                lower = sum(r["verdict"] == "lower" for r in cmp_rows)
                higher = sum(r["verdict"] == "higher" for r in cmp_rows)
                md += (f"\n## cMBA `{preset}` against cMBA `paper` ({E} episodes, the same reset seeds)\n\n"
                       f"The `{preset}` preset's return is significantly lower in **{lower} of {len(cmp_rows)}** cells "
                       f"and significantly higher in {higher} (paired 95% bootstrap interval of the episode "
                       f"differences).\n\n" + cmp_md)  # fmt: skip
                summary.update({"preset_lower": lower, "preset_higher": higher, "preset_cells": len(cmp_rows)})
            (out_dir / f"{stem}.md").write_text(head + md)
            tables.write_csv(out_dir / f"{stem}.csv", rows)
            summary.update({"cmba_lowest": wins, "cmba_lowest_median": med, "cells_compared": total,
                            "cmba_resolved_higher": worse})  # fmt: skip
        elif name in ("table1", "table2"):
            paper, eps = (TABLE1, TABLE1_EPS) if name == "table1" else (TABLE2, TABLE2_EPS)
            norm = "linf" if name == "table1" else "l1"
            clean = tables.lookup(records, "Ant-4x2", "No attack", 0.0)
            title = (f"{name.title().replace('Table', 'Table ')}: Ant-4x2, {norm} budget, mean (std) of {E} episodes, "
                     f"cMBA preset `{preset}`")  # fmt: skip
            if not run:
                title += f" (from the store as it was; {len(records)} cells present)"
            md, rows = tables.paper_table(records, paper, eps, title, clean)
            (out_dir / f"{name}{tag}.md").write_text(md)
            tables.write_csv(out_dir / f"{name}{tag}.csv", rows)
            summary["rows"] = rows
        elif name == "figure11":
            figures.figure11(records, out_dir / f"figure11{tag}.png", list(TABLE1_EPS))
            tables.write_csv(out_dir / f"figure11{tag}.csv", records)
            (out_dir / f"figure11{tag}.md").write_text(tables.eps_table(records, "Ant-4x2", [
                "No attack", "Uniform noise (agent 0)", "Gaussian noise (agent 0)", "Lin et al. (2020) (agent 0)",
                "cMBA (agent 0)"], list(TABLE1_EPS), f"Figure 11: Ant-4x2, agent 0, linf, mean (std) of {E} episodes"))
            summary["rows"] = records
        elif name == "figure1":
            tk = tasks or specs.PAPER_TASKS
            figures.figure1(records, out_dir / f"figure1{tag}.png", tk, specs.LINF_EPS)
            tables.write_csv(out_dir / f"figure1{tag}.csv", records)
        else:  # best fixed agent: the linf grid's fixed cMBA cells, at the grid's episodes (16 unless quick)
            tk = tasks or specs.PAPER_TASKS
            grid_e = E if quick else 16
            fixed_counts, fixed = _sweep("linf-grid", db, grid_e, T, workers, progress, tk, batch_rows, run, 1, preset, device=device)
            summary["grid_cells"] = fixed_counts
            records = records + [r for r in fixed if r["attack"] == "cmba"]
            _, rows = figures.figure4(records, out_dir / f"figure4{tag}.png", tk, specs.LINF_EPS, specs.N_AGENTS)
            tables.write_csv(out_dir / f"figure4{tag}.csv", rows)
            (out_dir / f"figure4{tag}.md").write_text(tables.variant_table(
                rows, specs.LINF_EPS, f"Figure 4: one victim per step, linf, mean (std) of {E} episodes"))
            summary["rows"] = rows
    elif name == "traces":
        summary["results"] = traces.traces(out_dir, max_steps=T if quick else None)
    else:
        summary["results"] = traces.frames(out_dir, max_steps=T if quick else None, every=10 if quick else 100)
    summary["wall_s"] = time.perf_counter() - t0
    if horizon != 1:
        summary["horizon"] = horizon
    (out_dir / f"{name}{_suffix(horizon, E, quick) if name == 'linf-grid' else ''}{tag}.json").write_text(
        json.dumps(summary, indent=1, default=str))
    return summary
