"""Cost per attacked timestep of a whole evaluation (MuJoCo, the team and cMBA's solve), ``default``
preset against ``paper``, on every paper task, measured in one run.

    python benchmarks/step_cost.py [--tasks ...] [--eps 0.1] [--episodes 64] [--short 10] [--long 60]
                                   [--families mad,lookahead] [--options '{"lookahead": {...}}'] [--repeats 1]

For each task: the linf-grid's cMBA cell of victim 0 at ``--eps`` (``--episodes`` reset seeds, the
grid's batch of 64 rows), evaluated by :func:`run_cells` as the sweep runs it, cut at ``--short``
and at ``--long`` steps, once with each preset, in this process with one torch thread. Fixed costs
(environments, models) cancel in the difference: the cost per episode-step is
``(t_long - t_short) / (steps_long - steps_short)`` with the steps the episodes actually ran
(attacked Walker2d and Ant episodes end early). Prints both presets' ms per episode-step and
``default / paper``, the ratio the solver issue bounds by 3x. ``--families`` times the cells of other
attack families (their default options) in the same run, each against the default cMBA and MAD.
Beside other jobs the machine's speed drifts within a run: ``--repeats R`` times every cell in R rounds
(the order reversed every other round) and prints each cost's median and each ratio's median over the
rounds, a ratio taken within a round, with its range.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def _timed(cell: dict) -> tuple[float, int]:
    from cmba_opt.experiments.sweep import run_cells

    t0 = time.perf_counter()
    (rows,) = run_cells([cell])
    return time.perf_counter() - t0, sum(int(r["length"]) for r in rows)


def _cells(task: str, args) -> dict[str, dict[int, dict]]:
    """The cells to time, by label, each at ``--short`` and ``--long`` steps."""
    from cmba_opt.experiments.sweep import cells, with_model_ids
    from cmba_opt.report.specs import spec

    out: dict[str, dict[int, dict]] = {}
    options = json.loads(args.options)
    for steps in (args.short, args.long):
        for preset in ("paper", "default"):
            (cell,) = [with_model_ids(c) for c in cells(spec("linf-grid", episodes=args.episodes, max_steps=steps,
                                                             tasks=[task], preset=preset))
                       if c["attack"] == "cmba" and c["eps"] == args.eps and c["victims"] == [0]]  # fmt: skip
            out.setdefault(f"cMBA {preset}", {})[steps] = cell
        for fam in filter(None, args.families.split(",")):
            grid = [{"tasks": [task], "attacks": [fam], "eps": [args.eps], "victims": [[0]]}]
            sweep = {"episodes": args.episodes, "max_steps": steps}
            if fam in options:
                sweep["attack_options"] = options[fam]
            (cell,) = cells({"sweep": sweep, "grid": grid})
            out.setdefault(fam, {})[steps] = with_model_ids(cell)
    return out


def main() -> None:
    from cmba_opt.tasks import PAPER_TASKS

    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", default=",".join(PAPER_TASKS))
    ap.add_argument("--eps", type=float, default=0.1)
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--short", type=int, default=10)
    ap.add_argument("--long", type=int, default=60)
    ap.add_argument("--families", default="", help="other attack families to time beside cMBA (e.g. mad,lookahead)")
    ap.add_argument("--options", default="{}", help='JSON {family: attack options}, e.g. {"lookahead": {"terminal": true}}')
    ap.add_argument("--repeats", type=int, default=1,
                    help="time every cell this many rounds, the order reversed every other round; print the medians "
                         "and each ratio's median (and range) over the rounds")  # fmt: skip
    args = ap.parse_args()
    if args.repeats < 1:
        ap.error(f"--repeats must be at least 1, got {args.repeats}")
    torch.set_num_threads(1)
    print(f"victim 0, linf eps {args.eps}, {args.episodes} episodes, steps {args.short} and {args.long}, 1 thread, "
          f"{args.repeats} round(s); ms per episode-step, and each against the paper preset, the default cMBA and "
          "MAD (when timed)")  # fmt: skip
    bases = ("cMBA paper", "cMBA default", "mad")
    for task in args.tasks.split(","):
        cells = _cells(task, args)
        rounds: list[dict[str, float]] = []
        for r in range(args.repeats):
            per_step = {}
            for label in (list(cells) if r % 2 == 0 else list(cells)[::-1]):
                (t_s, n_s), (t_l, n_l) = (_timed(cells[label][k]) for k in (args.short, args.long))
                per_step[label] = 1e3 * (t_l - t_s) / max(n_l - n_s, 1)
            rounds.append(per_step)
        for label in cells:
            ms = float(np.median([p[label] for p in rounds]))
            ratios = []
            for b in bases:
                if b in cells and b != label:
                    each = [p[label] / p[b] for p in rounds]
                    spread = f" [{min(each):.2f}-{max(each):.2f}]" if len(each) > 1 else ""
                    ratios.append(f"{float(np.median(each)):.2f}x{spread} {b}")
            print(f"{task:<16} {label:<14} {ms:>8.2f} ms/step  {'  '.join(ratios)}", flush=True)


if __name__ == "__main__":
    main()
