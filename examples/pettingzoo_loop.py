"""An attack inside a plain PettingZoo loop, with a team exported to TorchScript.

    python examples/pettingzoo_loop.py [--episodes 2] [--max-steps 1000] [--attack cmba] [--eps 0.1]

The zoo team of HalfCheetah-2x3 is exported to one TorchScript file per agent and loaded back as
an outside team would be; the loop below is what a user writes around their own environment and
agents, with :class:`cmba_opt.evaluation.AttackWrapper` the only line that changes. It prints each
episode's return beside ``evaluate`` of the same cell (same attack, budget and seeds) on the zoo
team, and the largest linf norm the wrapper measured.
"""

from __future__ import annotations

import argparse
import tempfile

import numpy as np
import torch

from cmba_opt.agents import export_torchscript, load_agents
from cmba_opt.attacks import make_attack
from cmba_opt.dynamics import load_dynamics
from cmba_opt.evaluation import AttackWrapper, episode_seeds, evaluate
from cmba_opt.tasks import get_task


def run_episode(env, actors, agents, max_steps: int) -> tuple[float, float]:
    """One episode of a user's loop: ``(return, largest linf norm of the perturbation)``."""
    obs, infos = env.reset(seed=env.reset_seed)
    total, worst = 0.0, 0.0
    for _ in range(max_steps):
        worst = max(worst, infos[agents[0]]["attack"]["linf"])
        with torch.no_grad():
            actions = {a: actors[i](torch.as_tensor(obs[a], dtype=torch.float32)[None])[0].numpy()
                       for i, a in enumerate(agents)}  # fmt: skip
        obs, rewards, terms, truncs, infos = env.step(actions)
        total += float(rewards[agents[0]])
        if any(terms.values()) or any(truncs.values()):
            break
    return total, worst


def main(argv: list[str] | None = None) -> list[tuple[float, float]]:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="HalfCheetah-2x3")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--max-steps", type=int, default=1000)
    ap.add_argument("--attack", default="cmba")
    ap.add_argument("--eps", type=float, default=0.1)
    args = ap.parse_args(argv)
    task = get_task(args.task)
    zoo = load_agents("zoo", task)
    with tempfile.TemporaryDirectory() as d:
        export_torchscript(zoo, d)
        team = load_agents(d, task)  # an outside team: TorchScript files, layout checked
    dyn = load_dynamics("zoo", task)

    def attack_on(agents):
        return make_attack(args.attack, task, eps=args.eps, victims=(0,), team=agents, dynamics=dyn)

    out = []
    for k in range(args.episodes):
        attack = attack_on(team)
        env = AttackWrapper(task.make_env(), attack, seed=k)
        env.reset_seed = episode_seeds(k, 1)[0]  # the evaluator's reset seed of cell seed k
        ret, worst = run_episode(env, list(team.actors), task.agents, args.max_steps)
        env.close()
        ref = evaluate(task, zoo, attack_on(zoo), episodes=1, seed=k, max_steps=args.max_steps).returns[0]
        print(f"episode {k}: wrapper loop {ret:.3f}   evaluate {ref:.3f}   max linf {worst:.4f}")
        out.append((ret, float(ref)))
    return out


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
