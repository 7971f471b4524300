"""Wall time of ``cmba reproduce table1``, with cross-cell batching against one cell at a time.

    python benchmarks/table1.py [--steps 40] [--episodes 16]      # ratio on a short horizon
    python benchmarks/table1.py --full [--workers 2] [--solver-options default|both]   # the whole table, 1000-step episodes
    python benchmarks/table1.py --presets [--steps 10]            # the default presets against the paper's

Default: the 69 cells of Table 1 (Ant-4x2, linf, shipped team and dynamics model), ``--episodes``
each, cut at ``--steps`` steps, run twice in this process with one torch thread: (a) as the sweep
runs them, in jobs of up to 1024 episode rows solved in one batch per timestep (``run_cells``),
and (b) one cell at a time (``run_cell``, a 16-row batch). Prints both wall times and their ratio,
and (a) scaled to 1000 steps per episode (an upper bound: attacked Ant episodes often end early).
``--full`` runs ``reproduce("table1")`` into a fresh store and prints its wall time, with cMBA's
pgd preset ``--solver-options`` (``paper``, the paper's settings, or the engine's ``default``;
``both``: paper, then default, in this process, and their ratio).
``--presets`` runs the table's cells batched, cut at ``--steps``, once with each preset in this
process (``paper``; ``default-drawn``, the drawn-start ``default`` options; ``default``, which on
Ant-4x2 is ``default-action``), and prints the wall times, their ratios to ``paper`` and each
scaled to the full table on 2 workers.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--full", action="store_true")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--solver-options", default="paper", choices=("paper", "default", "both"))
    ap.add_argument("--presets", action="store_true", help="the default preset's time against the paper's")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from cmba_opt.experiments.sweep import cells, plan_jobs, run_cell, run_cells, with_model_ids
    from cmba_opt.report import reproduce
    from cmba_opt.report.specs import spec

    if args.full:
        presets = ("paper", "default") if args.solver_options == "both" else (args.solver_options,)
        walls = {}
        for preset in presets:
            with tempfile.TemporaryDirectory() as d:
                t0 = time.perf_counter()
                s = reproduce("table1", episodes=args.episodes, out_dir=Path(d), workers=args.workers, progress=False,
                              preset=preset)  # fmt: skip
                walls[preset] = time.perf_counter() - t0
            print(f"full table1 (cMBA preset {preset}): {s['cells']['run']} cells x {args.episodes} episodes, "
                  f"{args.workers} workers: {walls[preset] / 60:.1f} min wall", flush=True)  # fmt: skip
        if len(walls) == 2:
            print(f"default / paper: {walls['default'] / walls['paper']:.2f} x")
        return
    if args.presets:
        walls = {}
        for preset in ("paper", "default-drawn", "default"):
            todo = [with_model_ids(c) for c in cells(spec("table1", episodes=args.episodes, max_steps=args.steps,
                                                          preset=preset))]  # fmt: skip
            t0 = time.perf_counter()
            for job in plan_jobs(todo, 1, 1024):
                run_cells(job)
            walls[preset] = time.perf_counter() - t0
            print(f"table1, cMBA preset {preset:>13}: {len(todo)} cells x {args.episodes} episodes x {args.steps} steps, "
                  f"1 thread: {walls[preset]:7.1f} s (scaled to 1000 steps on 2 workers: "
                  f"{walls[preset] * 1000 / args.steps / 2 / 60:.1f} min, an upper bound)")  # fmt: skip
        for preset in ("default-drawn", "default"):
            print(f"{preset} / paper: {walls[preset] / walls['paper']:.2f} x")
        return
    todo = [with_model_ids(c) for c in cells(spec("table1", episodes=args.episodes, max_steps=args.steps))]
    t0 = time.perf_counter()
    for job in plan_jobs(todo, 1, 1024):
        run_cells(job)
    batched = time.perf_counter() - t0
    t0 = time.perf_counter()
    for cell in todo:
        run_cell(cell)
    alone = time.perf_counter() - t0
    print(f"table1, {len(todo)} cells x {args.episodes} episodes x {args.steps} steps, 1 thread")
    print(f"  batched across cells : {batched:7.1f} s")
    print(f"  one cell at a time   : {alone:7.1f} s")
    print(f"  speed-up             : {alone / batched:7.2f} x")
    print(f"  batched, scaled to 1000 steps/episode on one core: {batched * 1000 / args.steps / 60:.1f} min "
          f"(upper bound; halve for 2 workers)")  # fmt: skip


if __name__ == "__main__":
    main()
