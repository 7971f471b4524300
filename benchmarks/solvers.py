"""Milliseconds per attacked timestep for each solver backend, and PGD's GFLOP/s against a matmul peak.

    python benchmarks/solvers.py [--tasks Ant-4x2,...] [--batches 1,16,256] [--threads 1] [--casadi-rows 8]

For each task: real states from clean rollouts of the zoo agents (random actors when the zoo has
none), the zoo dynamics model (a random paper-sized 3 x 1000 model when none is shipped; the cost
does not depend on the weights), linf, eps = 0.1, victim agent 0, K = 30 PGD steps. A timestep of
a batch of B episodes costs (batch wall time) / B. CasADi and the MIQP checker solve row by row,
so they are timed on at most ``--casadi-rows`` rows and reported per row. PGD's useful FLOPs per
iteration are counted from the layer shapes (forward 2 MACs, input-gradient backward 2 MACs per
weight per row); the peak is a float32 (1024 x 1000) @ (1000 x 1000) matmul timed in the same run
with the same thread count, and the ratio is what the table reports.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from cmba_opt.agents import Team, load_agents
from cmba_opt.dynamics import DynamicsModel, load_dynamics
from cmba_opt.errors import CmbaError
from cmba_opt.experiments.gap import sample_states
from cmba_opt.formulations.problems import FixedVictimProblem
from cmba_opt.solvers import get_solver
from cmba_opt.tasks import PAPER_TASKS, get_task


def matmul_peak_gflops(n: int = 1024, repeats: int = 20) -> float:
    a, b = torch.randn(n, 1000), torch.randn(1000, 1000)
    a @ b
    t0 = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * n * 1000 * 1000 * repeats / (time.perf_counter() - t0) / 1e9


def macs_per_row(team: Team, dyn: DynamicsModel) -> int:
    m = sum(layer.weight.numel() for a in team.actors for layer in a.layers)
    return m + sum(layer.weight.numel() for layer in dyn.net.layers)


def models(task):
    try:
        team, which = load_agents("zoo", task), "zoo"
    except CmbaError:
        team, which = Team.random(task), "random"
    try:
        dyn, dwhich = load_dynamics("zoo", task), "zoo"
    except CmbaError:
        torch.manual_seed(0)
        dyn, dwhich = DynamicsModel.for_task(task), "random 3x1000"
        dyn.requires_grad_(False)
    return team, dyn, which, dwhich


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", default=",".join(PAPER_TASKS))
    ap.add_argument("--batches", default="1,16,256")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--casadi-rows", type=int, default=8)
    ap.add_argument("--steps", type=int, default=30)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    batches = [int(b) for b in args.batches.split(",")]
    peak = matmul_peak_gflops()
    print(f"matmul peak (float32, {args.threads} thread(s)): {peak:.1f} GFLOP/s")
    print(f"{'task':>16} {'models':>22} {'backend':>8} {'batch':>6} {'ms/timestep':>12} {'GFLOP/s':>8} {'of peak':>8}")
    for name in args.tasks.split(","):
        task = get_task(name)
        team, dyn, which, dwhich = models(task)
        obs, st = sample_states(task, team, max(batches), seed=0, episodes=2)
        reps = int(np.ceil(max(batches) / len(obs)))
        obs, st = np.tile(obs, (reps, 1))[: max(batches)], np.tile(st, (reps, 1))[: max(batches)]
        label = f"{which}/{dwhich}"
        for B in batches:
            prob = FixedVictimProblem.build(task, team, dyn, obs[:B], st[:B], eps=0.1, norm="inf", victims=(0,))
            pgd = get_solver("pgd")
            pgd.solve(prob, steps=2)  # warm-up
            t0 = time.perf_counter()
            pgd.solve(prob, steps=args.steps)
            wall = time.perf_counter() - t0
            flops = 4 * macs_per_row(team, dyn) * B * args.steps + 2 * macs_per_row(team, dyn) * B
            gf = flops / wall / 1e9
            print(f"{name:>16} {label:>22} {'pgd':>8} {B:>6} {1000 * wall / B:>12.2f} {gf:>8.1f} {gf / peak:>8.0%}")
        rows = min(args.casadi_rows, max(batches))
        prob = FixedVictimProblem.build(task, team, dyn, obs[:rows], st[:rows], eps=0.1, norm="inf", victims=(0,))
        for backend in ("casadi", "miqp"):
            solver = get_solver(backend)
            solver.solve(FixedVictimProblem.build(task, team, dyn, obs[:1], st[:1], eps=0.1, norm="inf", victims=(0,)))
            t0 = time.perf_counter()
            solver.solve(prob)
            wall = time.perf_counter() - t0
            print(f"{name:>16} {label:>22} {backend:>8} {rows:>6} {1000 * wall / rows:>12.2f} {'-':>8} {'-':>8}")


if __name__ == "__main__":
    main()
