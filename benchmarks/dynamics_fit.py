"""Training samples/s of the paper's dynamics model (3 x 1000 ReLU) with AdamW, per task.

    python benchmarks/dynamics_fit.py [--threads 1] [--batches 256,1024]

The same update as ``cmba train-dynamics`` (normalised MSE, AdamW) on random data of each paper
task's shape; the ratio column compares each batch size with batch 256 measured in the same run.
"""

from __future__ import annotations

import argparse
import time

import torch

from cmba_opt.dynamics import DynamicsModel
from cmba_opt.tasks import PAPER_TASKS, get_task


def samples_per_second(task, batch: int, seconds: float = 3.0) -> float:
    torch.manual_seed(0)
    m = DynamicsModel.for_task(task)
    opt = torch.optim.AdamW(m.parameters(), lr=1e-4)
    s, a = torch.randn(batch, task.state_dim), torch.rand(batch, task.act_dim) * 2 - 1
    s2 = s + 0.1 * torch.randn_like(s)
    n, t0 = 0, None
    while True:
        loss = ((m.net(torch.cat([s, a], -1)) - (s2 - s)) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if t0 is None:
            t0 = time.perf_counter()  # the first step is warm-up
            continue
        n += batch
        if time.perf_counter() - t0 > seconds:
            return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batches", default="256,1024")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    batches = [int(b) for b in args.batches.split(",")]
    print(f"{'task':>16} {'batch':>6} {'samples/s':>10} {'vs first':>9} {'s per 300K epoch':>17}")
    for name in PAPER_TASKS:
        task = get_task(name)
        base = None
        for b in batches:
            sps = samples_per_second(task, b)
            base = base or sps
            print(f"{name:>16} {b:>6} {sps:>10.0f} {sps / base:>9.2f} {300_000 / sps:>17.0f}")


if __name__ == "__main__":
    main()
