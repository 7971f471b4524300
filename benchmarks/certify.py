"""Certified lower bounds on every paper task (``cmba gap --certify``): run the cells, print the table.

    python benchmarks/certify.py [--run] [--dir docs/results/certify] [--tasks ...] [--eps 0.025,0.05]

``--run`` computes each missing cell (a JSON file per task and eps; an existing file is kept, so an
interrupted run resumes in whole cells) with

    cmba gap --task T --states 100 --eps E --norm inf --victims 0 --backends pgd,pgd:paper,miqp
             --certify --certify-time 60 [--certify-milp-time 3 on Ant-4x2] --json

and, for problem (5) with one victim, HalfCheetah-6x1 (30 states, eps 0.05) and Ant-4x2 (12 states,
eps 0.025). Then the tables of ``docs/solvers.md`` are printed from the files: per task and eps the
median and 90th percentile of the certified gap ``(f_best - LB) / max(f0 - LB, tiny)``, the share
of rows within 1% and 10%, which method gave each row's bound, ms per row of each method, and the
validity check (rows where a bound exceeds a found objective: must be 0).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

TASKS = ("HalfCheetah-2x3", "HalfCheetah-6x1", "Walker2d-2x3", "Ant-4x2")
SELECTION = {"HalfCheetah-6x1": (30, 0.05), "Ant-4x2": (12, 0.025)}


def _run(out: Path, task: str, args: list[str]) -> None:
    if out.exists() and out.stat().st_size:
        return
    cmd = [sys.executable, "-m", "cmba_opt.cli", "gap", "--task", task, "--norm", "inf", "--certify",
           "--certify-time", "60", "--json", *args]  # fmt: skip
    if task == "Ant-4x2":
        cmd += ["--certify-milp-time", "3"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed: {res.stderr.strip().splitlines()[-1]}")
    out.write_text(res.stdout)


def fixed_table(files: list[Path]) -> str:
    head = ("| task | eps | median gap | p90 gap | within 1% | within 10% | bound from (rows) | ms/row: interval, linear, "
            "split, milp (total) | bound > found | reference share of: default, paper |")  # fmt: skip
    lines = [head, "|" + " --- |" * 10]
    for f in files:
        d = json.loads(f.read_text())
        c = d["certificate"]
        ms = c["methods"]
        used = ", ".join(f"{k} {v}" for k, v in sorted(c["bound_methods"].items()))
        b = d["backends"]
        lines.append(
            f"| {d['task']} | {d['eps']:g} | {c['median_certified_gap']:.2g} | {c['p90_certified_gap']:.2g} | "
            f"{100 * c['share_within_1pct']:.0f}% | {100 * c['share_within_10pct']:.0f}% | {used} | "
            f"{ms.get('interval', {}).get('ms_per_row', 0):.1f}, {ms.get('linear', {}).get('ms_per_row', 0):.0f}, "
            f"{ms.get('split', {}).get('ms_per_row', 0):.0f}, "
            f"{ms.get('milp', {}).get('ms_per_row', 0):.0f} ({c['ms_per_row']:.0f}) | "
            f"{c['valid']['violations']} of {c['valid']['points_checked']} | "
            f"{b['pgd']['share_of_reference']:.3f}, {b['pgd:paper']['share_of_reference']:.3f} |"
        )
    return "\n".join(lines)


def selection_table(files: list[Path]) -> str:
    lines = ["| task | eps | states | best set certified optimal | greedy's set is the best | greedy's set certified "
             "optimal | median certified gap | ms/row |", "|" + " --- |" * 8]  # fmt: skip
    for f in files:
        d = json.loads(f.read_text())
        c = d["certificate"]
        lines.append(f"| {d['task']} | {d['eps']:g} | {d['states']} | {100 * c['best_set_certified']:.0f}% | "
                     f"{100 * c['greedy_set_is_best']:.0f}% | {100 * c['greedy_set_certified_optimal']:.0f}% | "
                     f"{c['median_certified_gap']:.2g} | {c['ms_per_row']:.0f} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", default="docs/results/certify")
    ap.add_argument("--tasks", default=",".join(TASKS))
    ap.add_argument("--eps", default="0.025,0.05")
    ap.add_argument("--run", action="store_true", help="compute the missing cells first")
    a = ap.parse_args(argv)
    root = Path(a.dir)
    tasks = [t.strip() for t in a.tasks.split(",") if t.strip()]
    eps = [e.strip() for e in a.eps.split(",") if e.strip()]
    if a.run:
        root.mkdir(parents=True, exist_ok=True)
        for t in tasks:
            for e in eps:
                _run(root / f"{t}_eps{e}.json", t, ["--states", "100", "--eps", e, "--victims", "0",
                                                    "--backends", "pgd,pgd:paper,miqp"])  # fmt: skip
            if t in SELECTION:
                n, e = SELECTION[t]
                _run(root / f"{t}_choose1_eps{e}.json", t, ["--states", str(n), "--eps", str(e), "--victims",
                                                             "choose:1", "--backends", "pgd,miqp"])  # fmt: skip
    fixed = [root / f"{t}_eps{e}.json" for t in tasks for e in eps if (root / f"{t}_eps{e}.json").exists()]
    sel = sorted(p for p in root.glob("*_choose1_*.json") if p.name.split("_")[0] in tasks)
    print(fixed_table(fixed))
    if sel:
        print()
        print(selection_table(sel))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
