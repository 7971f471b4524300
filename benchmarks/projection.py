"""The l1 projection onto C_t^1: the sorted solve against the bisection it replaced, in one run.

    python benchmarks/projection.py [--threads 1] [--repeats 20]

For each shape an l1 solve meets (Ant-4x2, 4 agents x 42 coordinates: one victim's 42 free, or all
168; HalfCheetah-6x1's one victim of 9 among 52; rows: one batch of 16 episodes, and 32 starts x 100
states as in the frontier) the same random points are projected onto the same sets (the observation
box of real half-widths 0.1-1, Table 2's eps 1.5 and 3) by ``ConstraintSet.project`` (sorted
threshold, the masked columns left out) and by :func:`cmba_opt.formulations.sets.bisect_projection`
on all columns (the code before the sorted solve); prints ms per call of each, their ratio, and the
largest difference between the two answers.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from cmba_opt.formulations.sets import ConstraintSet, bisect_projection, lp_norm

SHAPES = [  # (name, obs dims, victims, rows)
    ("Ant-4x2, 1 victim", (42, 42, 42, 42), (True, False, False, False), 16),
    ("Ant-4x2, 1 victim", (42, 42, 42, 42), (True, False, False, False), 3200),
    ("Ant-4x2, 4 victims", (42, 42, 42, 42), (True, True, True, True), 16),
    ("Ant-4x2, 4 victims", (42, 42, 42, 42), (True, True, True, True), 3200),
    ("HalfCheetah-6x1, 1 victim", (9, 9, 8, 9, 9, 8), (False, False, False, True, False, False), 3200),
]


def per_call_ms(f, repeats: int) -> float:
    f()
    t0 = time.perf_counter()
    for _ in range(repeats):
        f()
    return (time.perf_counter() - t0) / repeats * 1e3


def old_projection(cs: ConstraintSet, y: torch.Tensor) -> torch.Tensor:
    """The l1 projection before the sorted solve: bisection on every column, clipped rows inside kept."""
    x0 = torch.minimum(torch.maximum(y, cs.lo), cs.hi)
    inside = lp_norm(x0, 1) <= cs.eps
    return torch.where(inside.unsqueeze(-1), x0, bisect_projection(y, cs.lo, cs.hi, cs.eps, 1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    print("| shape | rows | eps | bisection ms | sorted ms | speed-up | max difference |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, dims, victims, rows in SHAPES:
        D = sum(dims)
        obs = rng.normal(size=(rows, D))
        half = rng.uniform(0.1, 1.0, D)
        for eps in (1.5, 3.0):
            cs = ConstraintSet.build(obs, obs.min(0) - half, obs.max(0) + half, eps, 1, np.array(victims), dims)
            y = torch.from_numpy(rng.normal(size=(rows, D)) * eps / 4)
            old = per_call_ms(lambda cs=cs, y=y: old_projection(cs, y), args.repeats)
            new = per_call_ms(lambda cs=cs, y=y: cs.project(y), args.repeats)
            diff = float((cs.project(y) - old_projection(cs, y)).abs().max())
            print(f"| {name} | {rows} | {eps:g} | {old:.3f} | {new:.3f} | {old / new:.1f}x | {diff:.1e} |")


if __name__ == "__main__":
    main()
