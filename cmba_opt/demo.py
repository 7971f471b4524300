"""``make demo``: the main job on the shipped defaults.

HalfCheetah-2x3, agent 0 as the victim, linf budget eps = 0.1, 16 episodes with seed 0: no attack,
Uniform and Gaussian noise, and cMBA (PGD with the engine's ``default`` preset, see
``cmba_opt/solvers/presets.py``) with the shipped dynamics model.
Prints the table and writes ``out/demo.png``. Uses the zoo agents when shipped and random
(untrained) actors otherwise, and says which.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cmba_opt.agents import load_agents
from cmba_opt.attacks import make_attack
from cmba_opt.errors import CmbaError
from cmba_opt.evaluation import evaluate
from cmba_opt.tasks import get_task


def available_attacks(task) -> list[str]:
    """Clean, the two baselines, and cMBA when the zoo ships a dynamics model for the task."""
    from cmba_opt.agents.zoo import ZOO_DIR

    names = ["none", "uniform", "gaussian"]
    if (ZOO_DIR / task.name / "dynamics.safetensors").exists():
        names.append("cmba")
    return names


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="cmba-demo")
    ap.add_argument("--task", default="HalfCheetah-2x3")
    ap.add_argument("--eps", type=float, default=0.1)
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--out", default="out/demo.png")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    task = get_task(args.task)
    try:
        team = load_agents("zoo", task)
        which = f"zoo ({team.meta.get('algorithm', 'trained')} agents, clean return {team.meta.get('clean_return', float('nan')):.0f})"
    except CmbaError:
        team, which = load_agents("random", task), "random (untrained) actors: the zoo has no agents for this task yet"
    print(f"task {task.name}, agents: {which}, victim agent 0, linf eps {args.eps}, {args.episodes} episodes, seed 0")
    rows = []
    names = available_attacks(task)
    dyn = None
    if "cmba" in names:
        from cmba_opt.dynamics import load_dynamics

        dyn = load_dynamics("zoo", task)
    else:
        print("cMBA skipped: the zoo has no dynamics model for this task yet")
    for name in names:
        attack = make_attack(name, task, eps=args.eps, norm="inf", victims=(0,), team=team, dynamics=dyn)
        res = evaluate(task, team, attack, episodes=args.episodes, seed=0, max_steps=args.max_steps, progress=True)
        s = res.summary()
        rows.append(s)
        print(
            f"{name:>14}  mean return {s['mean_return']:9.1f}  std {s['std_return']:8.1f}  "
            f"length {s['mean_length']:6.1f}  max linf {s['max_linf']:.3f}",
            flush=True,
        )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.bar(
        [r["attack"] for r in rows], [r["mean_return"] for r in rows], yerr=[r["std_return"] for r in rows], capsize=4
    )
    ax.set_ylabel("team return (mean, std)")
    ax.set_title(f"{task.name}, victim 0, linf eps={args.eps} ({'zoo' if 'zoo' in which else 'random'} agents)")
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
