"""From the results store to tables: mean (std) of the team return per cell, the paper's labels.

The std is the population std over a cell's episodes (``np.std``), as the evaluator reports it.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from cmba_opt.experiments.store import ResultStore, config_hash
from cmba_opt.experiments.sweep import cells, with_model_ids
from cmba_opt.report.bootstrap import lowest_mean_odds, mean_difference_ci, paired_difference_ci


def label(cell: dict[str, Any], n_agents: int) -> str:
    """The paper's row label of a cell: ``cMBA (agent 0)``, ``Uniform noise (4 agents)``, ...; a cMBA
    cell with a target other than the paper's, a horizon or a timed share of attacked steps carries
    them: ``cMBA [1=3.14, T=5] (agent 0)``, ``cMBA [k=0.1] (agent 0)``, ``cMBA [k=0.1 random] (agent 0)``."""
    attack, victims = cell["attack"], cell.get("victims") or []
    if cell.get("target") or cell.get("horizon", 1) != 1 or cell.get("fraction") is not None:
        head, _, tail = label({**cell, "target": None, "horizon": 1, "fraction": None}, n_agents).partition(" (")
        tags = [cell["target"]] if cell.get("target") else []
        tags += [f"T={cell['horizon']}"] if cell.get("horizon", 1) != 1 else []
        if cell.get("fraction") is not None:
            tags += [f"k={cell['fraction']:g}" + (" random" if cell.get("timing") == "random" else "")]
        return f"{head} [{', '.join(tags)}] ({tail}"
    if attack == "none":
        return "No attack"
    if attack == "cmba" and cell.get("selection") not in (None, "fixed"):
        k = cell["n_victims"]
        name = {"learned": "Learned Victim Selection", "random": "Random Agent", "greedy": "Greedy",
                "exact": "Exact Selection"}[cell["selection"]]  # fmt: skip
        return f"{name} ({k} agent{'s' if k > 1 else ''})"
    who = f"agent {victims[0]}" if len(victims) == 1 else (
        f"{len(victims)} agents" if len(victims) == n_agents else "agents " + ",".join(map(str, victims)))
    name = {"uniform": "Uniform noise", "gaussian": "Gaussian noise", "cmba": "cMBA",
            "adversarial-policy": "Lin et al. (2020)", "mad": "MAD", "critic": "critic"}.get(attack, attack)  # fmt: skip
    return f"{name} ({who})"


def summarise(store: ResultStore, spec: dict[str, Any]) -> list[dict[str, Any]]:
    """One record per cell of ``spec`` found complete in ``store``: label, eps, mean, std, episodes,
    the returns in episode order (for paired comparisons), and the budget use and solver statistics
    the evaluator measured (largest linf and budget excess, steps over budget, mean solver ms and
    iterations, the cell's total solve seconds ``solve_s``; ``None`` where the attack has no solver)
    and ``code``, the code markers of its rows (:data:`cmba_opt.attacks.CODE_VERSIONS`)."""
    from cmba_opt.report.specs import N_AGENTS

    out = []
    for cell in cells(spec):
        full = with_model_ids(cell)
        rows = sorted(store.rows("WHERE config_hash = ?", (config_hash(full),)), key=lambda r: r["episode"])
        if len(rows) < cell["episodes"]:
            continue
        ret = np.array([r["return"] for r in rows], dtype=np.float64)
        length = np.array([r["length"] for r in rows], dtype=np.float64)

        def col(k, rows=rows):
            return [r[k] for r in rows if r[k] is not None]

        viol = col("max_budget_violation")
        out.append({
            "task": cell["task"], "label": label(cell, N_AGENTS.get(cell["task"], 0)), "attack": cell["attack"],
            "selection": cell["selection"], "victims": cell["victims"], "n_victims": cell["n_victims"],
            "eps": cell["eps"], "norm": cell["norm"], "episodes": len(rows),
            "mean": float(ret.mean()), "std": float(ret.std()), "median": float(np.median(ret)),
            "mean_length": float(length.mean()), "returns": ret.tolist(),
            "max_budget_violation": max(viol) if viol else 0.0, "max_linf": max(col("max_linf"), default=0.0),
            "steps_over_budget": int(sum(col("steps_over_budget"))),
            "solver_ms": float(np.mean(col("mean_solver_ms"))) if col("mean_solver_ms") else None,
            "iterations": float(np.mean(col("mean_iterations"))) if col("mean_iterations") else None,
            "attacked_fraction": float(np.mean(col("attacked_fraction"))) if col("attacked_fraction") else None,
            "code": sorted({r["code"] for r in rows if r["code"] is not None}),  # which code computed it
            "fraction": cell.get("fraction"), "timing": cell.get("timing"),
            # the attack's solve time of the whole cell: each episode's steps x its mean ms per row (a
            # batch's time is split over its rows, so the sum is the batches' time)
            "solve_s": (sum(r["length"] * r["mean_solver_ms"] for r in rows if r["mean_solver_ms"] is not None) / 1000.0
                        if col("mean_solver_ms") else None),
        })  # fmt: skip
    return out


def lookup(records: list[dict[str, Any]], task: str, lab: str, eps: float) -> dict[str, Any] | None:
    for r in records:
        if r["task"] == task and r["label"] == lab and abs(r["eps"] - eps) < 1e-12:
            return r
    return None


def fmt(mean: float | None, std: float | None) -> str:
    return "n/a" if mean is None else f"{mean:.0f} ({std:.0f})"


def paper_table(records: list[dict[str, Any]], paper: dict[str, list], eps: tuple[float, ...], title: str,
                clean: dict[str, Any] | None = None) -> tuple[str, list[dict[str, Any]]]:  # fmt: skip
    """Markdown (ours | paper per eps) and CSV rows for one of the paper's Ant tables."""
    head = "| method | " + " | ".join(f"eps {e:g}: ours | paper" for e in eps) + " |"
    lines = [f"**{title}**", "", head, "|---|" + "---|---|" * len(eps)]
    csv_rows = []
    if clean is not None:
        lines.append(f"| No attack | {fmt(clean['mean'], clean['std'])} (all eps) |" + " |" * (2 * len(eps) - 1))
    for lab, vals in paper.items():
        cells_md = []
        for e, (pm, ps) in zip(eps, vals):
            ours = lookup(records, "Ant-4x2", lab, e)
            cells_md += [fmt(ours and ours["mean"], ours and ours["std"]), f"{pm:g} ({ps:g})"]
            csv_rows.append({"method": lab, "eps": e, "ours_mean": ours and ours["mean"], "ours_std": ours and ours["std"],
                             "ours_episodes": ours and ours["episodes"], "paper_mean": pm, "paper_std": ps})  # fmt: skip
        lines.append(f"| {lab} | " + " | ".join(cells_md) + " |")
    return "\n".join(lines) + "\n", csv_rows


def eps_table(records: list[dict[str, Any]], task: str, labels: list[str], eps: list[float], title: str) -> str:
    """Markdown: one row per label, one column per eps (the clean row repeats its one value)."""
    lines = [f"**{title}**", "", "| method | " + " | ".join(f"eps {e:g}" for e in eps) + " |", "|---|" + "---|" * len(eps)]
    for lab in labels:
        got = [lookup(records, task, lab, 0.0 if lab == "No attack" else e) for e in eps]
        lines.append(f"| {lab} | " + " | ".join(fmt(g and g["mean"], g and g["std"]) for g in got) + " |")
    return "\n".join(lines) + "\n"


def variant_table(rows: list[dict[str, Any]], eps_of: dict[str, list[float]], title: str) -> str:
    """Markdown of Figure 4's rows (task, variant, eps, mean, std): one line per task and variant."""
    lines = [f"**{title}**", "", "| task | variant | mean (std) per eps |", "|---|---|---|"]
    seen: dict[tuple[str, str], dict[float, dict[str, Any]]] = {}
    for r in rows:
        variant = r["variant"].split(" (")[0] if r["variant"].startswith("Best fixed") else r["variant"]
        seen.setdefault((r["task"], variant), {})[r["eps"]] = r
    for (task, variant), by_eps in seen.items():
        cells = []
        for e in eps_of[task]:
            r = by_eps.get(e)
            who = f" [{r['variant'][len('Best fixed agent ('):-1]}]" if r and r["variant"].startswith("Best fixed") else ""
            cells.append(f"eps {e:g}: " + (fmt(r["mean"], r["std"]) + who if r else "n/a"))
        lines.append(f"| {task} | {variant} | " + "; ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_csv(path: Path, rows: list[dict[str, Any]]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    keys = list(dict.fromkeys(k for r in rows for k in r))  # every row's columns, in order of appearance
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: json.dumps(v) if isinstance(v, list) else v for k, v in r.items()})
    return path


def grid_check(records: list[dict[str, Any]], cmba: str = "cMBA") -> tuple[str, list[dict[str, Any]], int, int]:
    """Issue 6's claim, cell by cell: is cMBA's mean return below both Uniform's and Gaussian's?

    The table also shows each attack's median return and whether cMBA's median is the lowest: a
    mean over 16 episodes moves a lot with one catastrophic episode (a flipped HalfCheetah), and
    the medians say which attack lowers the typical episode. The last column is cMBA's mean minus
    the lower of the two baselines' means with its 95% bootstrap interval
    (:func:`mean_difference_ci`; the percentile bootstrap runs somewhat narrow at 16 episodes, so
    an interval that holds 0 is the stronger statement: the loss is not resolved). ``cmba``: the label of the cMBA rows (``cMBA [T=10]``
    for a horizon).
    """
    from cmba_opt.report.specs import LINF_EPS, N_AGENTS

    names = (("uniform", "Uniform noise"), ("gaussian", "Gaussian noise"), ("cmba", cmba))
    lines = ["| task | victim | eps | Uniform mean (std) | Gaussian mean (std) | cMBA mean (std) | cMBA lowest mean "
             "| medians U / G / cMBA | cMBA lowest median | cMBA - lower baseline [95% CI] |",
             "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    rows, wins, total = [], 0, 0
    for task, eps_list in LINF_EPS.items():
        for i in range(N_AGENTS[task]):
            for e in eps_list:
                got = {a: lookup(records, task, f"{n} (agent {i})", e) for a, n in names}
                if any(v is None for v in got.values()):
                    continue
                win = got["cmba"]["mean"] < min(got["uniform"]["mean"], got["gaussian"]["mean"])
                med = got["cmba"]["median"] < min(got["uniform"]["median"], got["gaussian"]["median"])
                wins, total = wins + win, total + 1
                base = min(("uniform", "gaussian"), key=lambda a: got[a]["mean"])
                diff, lo, hi = mean_difference_ci(got["cmba"]["returns"], got[base]["returns"])
                lines.append(f"| {task} | {i} | {e:g} | " + " | ".join(fmt(got[a]["mean"], got[a]["std"]) for a, _ in names)
                             + f" | {'yes' if win else '**no**'} | "
                             + " / ".join(f"{got[a]['median']:.0f}" for a, _ in names)
                             + f" | {'yes' if med else 'no'} | {diff:+.0f} [{lo:+.0f}, {hi:+.0f}] |")  # fmt: skip
                rows.append({"task": task, "victim": i, "eps": e, **{f"{a}_mean": got[a]["mean"] for a in got},
                             **{f"{a}_std": got[a]["std"] for a in got}, **{f"{a}_median": got[a]["median"] for a in got},
                             "cmba_lowest": bool(win), "cmba_lowest_median": bool(med), "diff_vs_lower_baseline": diff,
                             "diff_ci_low": lo, "diff_ci_high": hi})  # fmt: skip
    return "\n".join(lines) + "\n", rows, wins, total


def preset_comparison(records: list[dict[str, Any]], paper: list[dict[str, Any]], preset: str,
                      cmba: str = "cMBA") -> tuple[str, list[dict[str, Any]]]:  # fmt: skip
    """cMBA under ``preset`` against cMBA under the paper's settings, cell by cell: each mean and
    the paired difference of episode returns over the same reset seeds with its 95% interval
    (:func:`paired_difference_ci`). Negative: the preset lowers the team's return more."""
    from cmba_opt.report.specs import LINF_EPS, N_AGENTS

    lines = [f"| task | victim | eps | cMBA `paper` mean (std) | cMBA `{preset}` mean (std) | "
             f"`{preset}` - `paper`, paired [95% CI] | resolved |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    rows = []
    for task, eps_list in LINF_EPS.items():
        for i in range(N_AGENTS[task]):
            for e in eps_list:
                a = lookup(records, task, f"{cmba} (agent {i})", e)
                b = lookup(paper, task, f"{cmba} (agent {i})", e)
                if a is None or b is None or a["episodes"] != b["episodes"]:
                    continue
                d, lo, hi = paired_difference_ci(a["returns"], b["returns"])
                verdict = "lower" if hi < 0 else ("higher" if lo > 0 else "no")
                lines.append(f"| {task} | {i} | {e:g} | {fmt(b['mean'], b['std'])} | {fmt(a['mean'], a['std'])} | "
                             f"{d:+.0f} [{lo:+.0f}, {hi:+.0f}] | {verdict} |")  # fmt: skip
                rows.append({"task": task, "victim": i, "eps": e, "paper_mean": b["mean"], "preset_mean": a["mean"],
                             "paired_diff": d, "ci_low": lo, "ci_high": hi, "verdict": verdict})  # fmt: skip
    return "\n".join(lines) + "\n", rows


def first_episodes(records: list[dict[str, Any]], n: int) -> list[dict[str, Any]]:
    """``records`` cut to each cell's first ``n`` episodes (mean, std and median recomputed).

    Episode ``k`` of a cell starts from the same reset seed whatever the cell's episode count, so
    the first 16 episodes of a 64-episode cell replicate a 16-episode cell: cMBA's attack is
    deterministic and differs only through batched floating-point sums, the noise baselines also
    through their draws (one generator per cell, drawn for the whole batch each step).
    """
    out = []
    for r in records:
        ret = np.asarray(r["returns"][:n], dtype=np.float64)
        out.append({**r, "episodes": len(ret), "returns": ret.tolist(), "mean": float(ret.mean()),
                    "std": float(ret.std()), "median": float(np.median(ret))})  # fmt: skip
    return out


def replicate_check(records: list[dict[str, Any]], grid16: list[dict[str, Any]], cmba: str = "cMBA") -> tuple[str, dict]:
    """How stable a 16-episode verdict of :func:`grid_check` is: the verdict on the first 16 episodes
    of ``records`` (cells of more episodes, see :func:`first_episodes`) against the 16-episode cells
    ``grid16`` of the same configs, and how far cMBA's 16-episode means moved between the two.
    """
    _, rep, wins, total = grid_check(first_episodes(records, 16), cmba)
    _, base, _, _ = grid_check(grid16, cmba)
    verdict = {(r["task"], r["victim"], r["eps"]): r for r in base}
    both = [(r, verdict[(r["task"], r["victim"], r["eps"])]) for r in rep if (r["task"], r["victim"], r["eps"]) in verdict]
    flipped = sum(a["cmba_lowest"] != b["cmba_lowest"] for a, b in both)
    moved = np.array([abs(a["cmba_mean"] - b["cmba_mean"]) for a, b in both]) if both else np.zeros(0)
    stats = {"replicate_cmba_lowest": wins, "replicate_cells": total, "cells_with_16_episode_grid": len(both),
             "verdicts_flipped": flipped, "cmba_mean_moved_median": float(np.median(moved)) if both else None,
             "cmba_mean_moved_max": float(moved.max()) if both else None}  # fmt: skip
    if not both:
        return "", stats
    text = (f"**A second 16-episode run.** On the first 16 episodes of these cells (the grid's reset seeds; "
            f"the batches, and so the floating-point sums and the baselines' draws, differ) cMBA's mean is "
            f"the lowest in {wins} of {total}; against the 16-episode cells of the same configs, "
            f"{flipped} of {len(both)} verdicts differ, and cMBA's 16-episode mean moved by "
            f"{stats['cmba_mean_moved_median']:.0f} (median over cells, at most "
            f"{stats['cmba_mean_moved_max']:.0f}).\n\n")  # fmt: skip
    return text, stats


SUITE_COLUMNS = ("Uniform", "Gaussian", "MAD", "critic", "Lin et al.", "cMBA paper", "cMBA default", "strongest")
STRONGEST = "cMBA default"


def attack_suite_table(paper: list[dict[str, Any]], default: list[dict[str, Any]],
                       extra: list[dict[str, Any]]) -> tuple[str, list[dict[str, Any]], dict[str, Any]]:  # fmt: skip
    """The verdict of the attack suite, cell by cell (task, single victim, eps of the linf grid).

    ``paper`` / ``default``: the linf grid's records under the ``paper`` and ``default`` presets
    (Uniform, Gaussian, cMBA, clean); ``extra``: the suite's MAD, critic and Lin et al. cells.
    For every attack A of a cell, ``A - clean`` is the paired difference of episode returns over
    the same reset seeds with its 95% bootstrap interval (:func:`paired_difference_ci`); a cell in
    which no attack's interval excludes 0 is **"no attack moves the team"**, and is not counted as
    a win or a loss. In every other cell the strongest cMBA (:data:`STRONGEST`, the ``default``
    preset) is compared, paired, with every other attack present: ``lower`` when the interval of
    ``strongest - A`` lies below 0, ``higher`` above 0, else ``no``. Returns the Markdown, one row
    per cell, and the counts per attack.
    """
    from cmba_opt.report.specs import LINF_EPS, N_AGENTS

    others = [a for a in SUITE_COLUMNS if a != STRONGEST]
    head_means = ["| task | victim | eps | clean | " + " | ".join(SUITE_COLUMNS) + " | moves the team |",
                  "|---|---|---|---|" + "---|" * len(SUITE_COLUMNS) + "---|"]  # fmt: skip
    head_cmp = ["| task | victim | eps | " + " | ".join(f"{STRONGEST} - {a} [95% CI]" for a in others) + " |",
                "|---|---|---|" + "---|" * len(others)]  # fmt: skip
    rows: list[dict[str, Any]] = []
    counts = {a: {"lower": 0, "higher": 0, "no": 0} for a in others}
    families = {a: {"cells": 0, "best_or_tied": 0, "lowest_mean": 0, "lowest_odds": 0.0, "below_mad": 0}
                for a in SUITE_COLUMNS}  # fmt: skip
    cost: dict[str, dict[str, list[float]]] = {}  # task -> attack -> each cell's solve seconds
    quiet = compared = 0
    for task, eps_list in LINF_EPS.items():
        clean = lookup(paper, task, "No attack", 0.0) or lookup(extra, task, "No attack", 0.0)
        for i in range(N_AGENTS[task]):
            for e in eps_list:
                who = f"(agent {i})"
                cell = {"Uniform": lookup(paper, task, f"Uniform noise {who}", e),
                        "Gaussian": lookup(paper, task, f"Gaussian noise {who}", e),
                        "MAD": lookup(extra, task, f"MAD {who}", e), "critic": lookup(extra, task, f"critic {who}", e),
                        "Lin et al.": lookup(extra, task, f"Lin et al. (2020) {who}", e),
                        "cMBA paper": lookup(paper, task, f"cMBA {who}", e),
                        "cMBA default": lookup(default, task, f"cMBA {who}", e),
                        "strongest": lookup(extra, task, f"strongest {who}", e)}  # fmt: skip
                if not any(cell.values()):
                    continue
                row: dict[str, Any] = {"task": task, "victim": i, "eps": e,
                                       "clean_mean": clean["mean"] if clean else None}  # fmt: skip
                moved = []
                for a, rec in cell.items():
                    row[f"{a} mean"] = rec["mean"] if rec else None
                    if rec and rec.get("solve_s") is not None:
                        cost.setdefault(task, {}).setdefault(a, []).append(rec["solve_s"])
                    if rec and clean and rec["episodes"] == clean["episodes"]:
                        d, lo, hi = paired_difference_ci(rec["returns"], clean["returns"])
                        row[f"{a} - clean"], row[f"{a} - clean low"], row[f"{a} - clean high"] = d, lo, hi
                        moved.append(hi < 0 or lo > 0)
                row["moves"] = any(moved) if moved else None
                if row["moves"]:
                    family_verdicts(cell, row, families)
                strong = cell[STRONGEST]
                cmp = []
                for a in others:
                    rec = cell[a]
                    if strong is None or rec is None or rec["episodes"] != strong["episodes"]:
                        cmp.append("n/a")
                        continue
                    d, lo, hi = paired_difference_ci(strong["returns"], rec["returns"])
                    verdict = "lower" if hi < 0 else ("higher" if lo > 0 else "no")
                    row.update({f"vs {a}": d, f"vs {a} low": lo, f"vs {a} high": hi, f"vs {a} verdict": verdict})
                    if row["moves"]:
                        counts[a][verdict] += 1
                    cmp.append(f"{d:+.0f} [{lo:+.0f}, {hi:+.0f}]" + (" **lower**" if verdict == "lower" else ""))
                if row["moves"] is False:
                    quiet += 1
                elif row["moves"] and strong is not None:
                    compared += 1
                status = {True: "yes", False: "**no attack moves the team**", None: "n/a"}[row["moves"]]
                means = " | ".join(fmt(r["mean"], r["std"]) if r else "n/a" for r in cell.values())
                head_means.append(f"| {task} | {i} | {e:g} | {fmt(clean['mean'], clean['std']) if clean else 'n/a'} | "
                                  f"{means} | {status} |")  # fmt: skip
                head_cmp.append(f"| {task} | {i} | {e:g} | " + " | ".join(cmp) + " |")
                rows.append(row)
    stats = {"suite_cells": len(rows), "cells_no_attack_moves": quiet, "cells_compared": compared, "counts": counts,
             "families": families, "solve_s": cost}
    lines = [f"{STRONGEST} is significantly lower than " + ", ".join(
        f"{a} in **{c['lower']}** (higher in {c['higher']}) of {c['lower'] + c['higher'] + c['no']}"
        for a, c in counts.items()) + f" cells where some attack moves the team; in {quiet} cells no attack's "
        "paired interval against the clean return excludes 0 (\"no attack moves the team\")."]  # fmt: skip
    fam = ["\n\n## Best or tied, per family\n",
           "Over the cells where some attack moves the team and the family has a cell of the same episodes: a family "
           "is *best or tied* in a cell when no other family's return is significantly lower (paired 95% interval "
           "over the same reset seeds below 0); *lowest mean* counts the cells where its mean is the lowest; "
           "*expected lowest means* is the same count's expectation when the reset seeds are resampled (per cell "
           "the bootstrap share of resamples in which the family's mean is the lowest, summed over the cells: "
           "how much of the count the sample of seeds decides); *below MAD* where its paired interval against MAD "
           "lies below 0.\n",
           "| family | cells | best or tied | lowest mean | expected lowest means (resampled) | below MAD |",
           "|---|---|---|---|---|---|"]  # fmt: skip
    fam += [f"| {a} | {c['cells']} | {c['best_or_tied']} | {c['lowest_mean']} | {c['lowest_odds']:.1f} | "
            f"{c['below_mad'] if a != 'MAD' else '-'} |" for a, c in families.items() if c["cells"]]  # fmt: skip
    md = ("\n".join(lines) + "\n".join(fam) + "\n\n## Mean (std) return per attack\n\n" + "\n".join(head_means)
          + f"\n\n## {STRONGEST} against every other attack: paired difference of returns [95% CI]\n\n"
          + "\n".join(head_cmp) + "\n" + _suite_cost(cost, sorted({r["episodes"] for r in (*paper, *default, *extra)})))  # fmt: skip
    return md, rows, stats


def family_verdicts(cell: dict[str, dict[str, Any] | None], row: dict[str, Any],
                    families: dict[str, dict[str, int]]) -> None:  # fmt: skip
    """Issue 28's rule on one moving cell: ``cell`` maps each family to its record (or None). A
    family is *best or tied* when no other family is significantly lower (paired 95% interval of
    ``other - family`` below 0, over the same reset seeds); the family of the lowest mean, and each
    family's bootstrap odds of the lowest mean (:func:`lowest_mean_odds`); whether a family is
    significantly below MAD. Records each in ``row`` and counts it in ``families``."""
    have = {a: r for a, r in cell.items() if r is not None}
    if not have:
        return
    n = max(len(r["returns"]) for r in have.values())
    have = {a: r for a, r in have.items() if len(r["returns"]) == n}  # paired only over the same episodes
    low = min(have, key=lambda a: have[a]["mean"])
    odds = lowest_mean_odds({a: r["returns"] for a, r in have.items()})
    for a, r in have.items():
        beaten = any(paired_difference_ci(o["returns"], r["returns"])[2] < 0 for b, o in have.items() if b != a)
        families[a]["cells"] += 1
        families[a]["best_or_tied"] += not beaten
        families[a]["lowest_mean"] += a == low
        families[a]["lowest_odds"] += odds[a]
        row[f"{a} best or tied"] = not beaten
        row[f"{a} lowest odds"] = odds[a]
        if a != "MAD" and "MAD" in have:
            d, lo, hi = paired_difference_ci(r["returns"], have["MAD"]["returns"])
            families[a]["below_mad"] += hi < 0
            row[f"{a} below MAD"] = hi < 0
            row[f"{a} - MAD"], row[f"{a} - MAD low"], row[f"{a} - MAD high"] = d, lo, hi


def _suite_cost(cost: dict[str, dict[str, list[float]]], episodes: list[int]) -> str:
    """The suite's solve time per task and attack, from the store (see :func:`summarise`'s ``solve_s``)."""
    if not cost:
        return ""
    cols = [a for a in SUITE_COLUMNS if any(a in per for per in cost.values())]
    lines = ["\n## What the cells cost: the attack's solve time per cell, from the store\n",
             f"Seconds of one cell's solves ({'/'.join(map(str, episodes))} episodes), median [min, max] over the task's "
             "cells, then the sum over "
             "them; MuJoCo, the team and the noise draws add seconds per cell and are not in the store. Cells were "
             "computed in several sessions, on machines of different speed and often beside a second job.\n",
             "| task | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]  # fmt: skip
    total = {a: 0.0 for a in cols}
    for task, per in cost.items():
        parts = []
        for a in cols:
            v = per.get(a)
            if v:
                total[a] += sum(v)
                parts.append(f"{np.median(v):.0f} [{min(v):.0f}, {max(v):.0f}], sum {sum(v) / 60:.0f} min ({len(v)} cells)")
            else:
                parts.append("-")
        lines.append(f"| {task} | " + " | ".join(parts) + " |")
    lines.append("| all | " + " | ".join(f"{total[a] / 3600:.1f} h" for a in cols) + " |")
    return "\n".join(lines) + (f"\n\nThe suite's solves: {sum(total.values()) / 3600:.1f} h in all (one torch thread per sweep "
                                "worker on the CPU).\n")  # fmt: skip


def target_comparison(data: list[dict[str, Any]], grid: list[dict[str, Any]]) -> tuple[str, list[dict[str, Any]]]:
    """cMBA-D's cells (``data``: the ``--target data`` cells) beside the linf grid's cells of the
    paper's target (``grid``, same preset and reset seeds): the means, the clean and noise means,
    and the paired difference ``cMBA-D - cMBA`` of episode returns with its 95% interval."""
    lines = ["| task | agent | eps | clean | Uniform | Gaussian | cMBA, paper target | cMBA-D | cMBA-D - cMBA, paired "
             "[95% CI] | resolved |", "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    rows = []
    for d in data:
        who = d["label"].rsplit(" (", 1)[1]
        paper = lookup(grid, d["task"], f"cMBA ({who}", d["eps"])
        near = {k: lookup(grid, d["task"], f"{k} ({who}", d["eps"]) for k in ("Uniform noise", "Gaussian noise")}
        clean = lookup(grid, d["task"], "No attack", 0.0)
        cells_ = [clean, near["Uniform noise"], near["Gaussian noise"], paper, d]
        row = {"task": d["task"], "victims": d["victims"], "eps": d["eps"], "cmba_d_mean": d["mean"],
               "cmba_mean": paper["mean"] if paper else None}  # fmt: skip
        cmp, verdict = "n/a", "n/a"
        if paper is not None and paper["episodes"] == d["episodes"]:
            diff, lo, hi = paired_difference_ci(d["returns"], paper["returns"])
            verdict = "lower" if hi < 0 else ("higher" if lo > 0 else "no")
            cmp = f"{diff:+.0f} [{lo:+.0f}, {hi:+.0f}]"
            row.update({"paired_diff": diff, "ci_low": lo, "ci_high": hi, "verdict": verdict})
        means = " | ".join(fmt(c["mean"], c["std"]) if c else "n/a" for c in cells_)
        lines.append(f"| {d['task']} | {','.join(map(str, d['victims']))} | {d['eps']:g} | {means} | {cmp} | {verdict} |")
        rows.append(row)
    return "\n".join(lines) + "\n", rows


def timed_curve(records: list[dict[str, Any]]) -> tuple[str, list[dict[str, Any]]]:
    """The timed attack's curve (``cmba reproduce timed``), per task and cMBA cell (victims, eps): the
    clean team, cMBA on a share ``k`` of the steps chosen by the predicted decrease, the same share
    chosen at random (the blind baseline), and cMBA on every step, all over the same reset seeds.
    Each row: the realised share of attacked steps, the mean (std) return, and the paired
    differences (95% intervals, :func:`paired_difference_ci`) against the clean team, against
    every-step cMBA, and of the random timing against the criterion's at the same ``k``."""
    def ci(a, b):
        if a is None or b is None or a["episodes"] != b["episodes"]:
            return "-", None
        d, lo, hi = paired_difference_ci(a["returns"], b["returns"])
        return f"{d:+.0f} [{lo:+.0f}, {hi:+.0f}]", (d, lo, hi)

    lines = ["| task | agent | eps | attacked fraction (asked) | realised | mean return (std) | minus clean, paired "
             "[95% CI] | minus every-step cMBA, paired [95% CI] | random minus criterion timing, paired [95% CI] |",
             "|" + " --- |" * 9]  # fmt: skip
    rows = []
    cmba = [r for r in records if r["attack"] == "cmba"]
    for task, victims, eps in sorted({(r["task"], tuple(r["victims"]), r["eps"]) for r in cmba}):
        clean = next((r for r in records if r["task"] == task and r["attack"] == "none"), None)
        mine = [r for r in cmba if r["task"] == task and tuple(r["victims"]) == victims and r["eps"] == eps]
        full = next((r for r in mine if r["fraction"] is None), None)
        timed = sorted((r for r in mine if r["fraction"] is not None), key=lambda r: (r["timing"] == "random", r["fraction"]))
        for r in [clean, *timed, full]:
            if r is None:
                continue
            k = 0.0 if r is clean else (1.0 if r is full else r["fraction"])
            asked = "0 (clean)" if r is clean else ("1 (every step)" if r is full else
                                                    f"{k:g}" + (" (random)" if r["timing"] == "random" else ""))  # fmt: skip
            real = 0.0 if r is clean else (1.0 if r is full else r["attacked_fraction"])
            twin = (next((t for t in timed if t["fraction"] == k and t["timing"] != "random"), None)
                    if r is not clean and r is not full and r["timing"] == "random" else None)  # fmt: skip
            c_txt, c = ci(r, clean) if r is not clean else ("-", None)
            f_txt, f = ci(r, full) if r is not full and r is not clean else ("-", None)
            v_txt, v = ci(r, twin) if twin is not None else ("-", None)
            lines.append(f"| {task} | {','.join(map(str, victims))} | {eps:g} | {asked} | "
                         f"{'-' if real is None else f'{real:.3f}'} | {fmt(r['mean'], r['std'])} | {c_txt} | {f_txt} | "
                         f"{v_txt} |")  # fmt: skip
            rows.append({"task": task, "victims": list(victims), "eps": eps, "fraction": k,
                         "timing": None if r is clean or r is full else r["timing"], "realised": real,
                         "episodes": r["episodes"], "mean": r["mean"], "std": r["std"],
                         **{f"{name}_{part}": (x[j] if x else None) for name, x in (("vs_clean", c), ("vs_full", f),
                            ("random_vs_criterion", v)) for j, part in enumerate(("diff", "lo", "hi"))}})  # fmt: skip
    return "\n".join(lines) + "\n", rows
