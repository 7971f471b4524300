"""The timed attack's curve: the team's return against the attacked fraction (``--fraction``).

    python benchmarks/timed_attack.py --task Walker2d-2x3 --eps 0.1 --episodes 16 [--fractions 0.1,0.25,0.5]

Runs the clean team, cMBA (``default`` preset, victim 0, linf) on every step, and the timed attack at
each fraction (``--timing random``: the blind baseline at the same fractions, added to the same file),
all on the same reset seeds ``0 .. episodes-1`` (paired). Results go to
``docs/results/timed/<task>_eps<eps>_E<episodes>.json``. A finished row is kept, so a rerun resumes.
The script then prints the table of ``docs/experiments.md``: the realised share of attacked steps,
the mean return, and the paired difference to the clean team and to every-step cMBA with 95%
bootstrap intervals.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from cmba_opt.agents import load_agents
from cmba_opt.attacks import make_attack
from cmba_opt.dynamics import load_dynamics
from cmba_opt.evaluation import evaluate
from cmba_opt.report.tables import paired_difference_ci
from cmba_opt.solvers.presets import resolve_preset
from cmba_opt.tasks import get_task


def run(task_name: str, eps: float, episodes: int, fractions: list[float], out: Path, timing: str = "decrease") -> dict:
    task = get_task(task_name)
    team, dyn = load_agents("zoo", task), load_dynamics("zoo", task)
    res = json.loads(out.read_text()) if out.exists() else {}
    # the preset `default` means on this task (default-action on Ant-4x2); a row kept from a run under
    # another preset (rows without the field were computed with the drawn-start default) is run again
    preset = resolve_preset("default", "inf", task.name)
    for frac in ["clean", *fractions, None]:
        key = f"random {frac}" if timing == "random" and isinstance(frac, float) else str(frac)
        if key in res and (frac == "clean" or res[key].get("solver_preset", "default") == preset):
            continue
        t0 = time.time()
        if frac == "clean":
            r, att = evaluate(task, team, None, episodes=episodes, seed=0), None
        else:
            a = make_attack("cmba", task, eps=eps, victims=(0,), team=team, dynamics=dyn,
                            solver_options={"preset": "default"}, fraction=frac, timing=timing)  # fmt: skip
            r = evaluate(task, team, a, episodes=episodes, seed=0)
            att = float(np.nanmean(r.solver_stats["attacked"])) if "attacked" in r.solver_stats else 1.0
        res[key] = {"returns": r.returns.tolist(), "lengths": r.lengths.tolist(), "attacked_fraction": att,
                    "seconds": time.time() - t0}  # fmt: skip
        if frac != "clean":
            res[key]["solver_preset"] = preset
        out.write_text(json.dumps(res, indent=1))
    return res


def table(res: dict) -> str:
    clean, full = res["clean"]["returns"], res.get("None", {}).get("returns")

    def fmt(x):
        return "-" if x is None else f"{x[0]:+.0f} [{x[1]:+.0f}, {x[2]:+.0f}]"

    lines = ["| attacked fraction (asked) | realised | mean return (std) | minus clean, paired [95% CI] | "
             "minus every-step cMBA, paired [95% CI] | random minus criterion timing, paired [95% CI] | s |",
             "|" + " --- |" * 7]  # fmt: skip
    timed = sorted((k for k in res if k not in ("clean", "None") and not k.startswith("random")), key=float)
    blind = sorted((k for k in res if k.startswith("random")), key=lambda k: float(k.split()[1]))
    for key in (k for k in ["clean", *timed, *blind, "None"] if k in res):
        r, real = res[key]["returns"], res[key]["attacked_fraction"]
        asked = {"clean": "0 (clean)", "None": "1 (every step)"}.get(key, key.replace("random ", "") + " (random)"
                                                                     if key.startswith("random") else key)  # fmt: skip
        c = paired_difference_ci(r, clean) if key != "clean" else None
        f = paired_difference_ci(r, full) if full is not None and key not in ("None", "clean") else None
        same = key.split()[1] if key.startswith("random") else None
        v = paired_difference_ci(r, res[same]["returns"]) if same in res else None
        lines.append(f"| {asked} | {'-' if real is None else f'{real:.3f}'} | {np.mean(r):.0f} ({np.std(r):.0f}) | "
                     f"{fmt(c)} | {fmt(f)} | {fmt(v)} | {res[key]['seconds']:.0f} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="Walker2d-2x3")
    ap.add_argument("--eps", type=float, default=0.1)
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--fractions", default="0.1,0.25,0.5")
    ap.add_argument("--dir", default="docs/results/timed")
    ap.add_argument("--timing", default="decrease", choices=("decrease", "random"),
                    help="random: the blind baseline at the same fractions (rows 'K (random)')")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(a.dir) / f"{a.task}_eps{a.eps:g}_E{a.episodes}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    fractions = [float(f) for f in a.fractions.split(",") if f.strip()]
    print(table(run(a.task, a.eps, a.episodes, fractions, out, a.timing)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
