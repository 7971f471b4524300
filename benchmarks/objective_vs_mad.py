"""What limits cMBA where MAD lowers the return more: each attack's answers on the same states,
scored by both objectives.

    python benchmarks/objective_vs_mad.py --task HalfCheetah-2x3 --eps 0.1 [--states 200]

For every single victim: ``--states`` states of clean rollouts (seed 3), cMBA's problem (1) solved
by the ``default`` preset and MAD's ascent (``cmba_opt/attacks/mad.py``) on the same states. Prints
a Markdown row per victim: the total decrease ``sum (f_0 - f)`` of problem (1)'s objective that
each answer reaches, the share of rows where MAD's answer raises it, and the mean action deviation
``sum_V ||pi(o + dx) - pi(o)||^2`` of each answer. If MAD's answers barely decrease (1) yet lower
the return more (the attack suite), the formulation, not its optimiser, limits cMBA there.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", required=True)
    ap.add_argument("--eps", type=float, required=True)
    ap.add_argument("--states", type=int, default=200)
    args = ap.parse_args()
    torch.set_num_threads(1)
    from cmba_opt.agents import load_agents
    from cmba_opt.attacks import make_attack
    from cmba_opt.dynamics import load_dynamics
    from cmba_opt.experiments.gap import sample_states
    from cmba_opt.formulations.problems import FixedVictimProblem
    from cmba_opt.solvers import get_solver
    from cmba_opt.solvers.presets import pgd_options
    from cmba_opt.tasks import get_task

    task = get_task(args.task)
    team, dyn = load_agents("zoo", task), load_dynamics("zoo", task)
    obs, st = sample_states(task, team, args.states, seed=3, episodes=4)
    print("| task | eps | victim | decrease of (1): cMBA default | decrease of (1): MAD | rows where MAD raises (1) "
          "| action deviation: cMBA | action deviation: MAD |\n|---|---|---|---|---|---|---|---|")  # fmt: skip
    for v in range(task.n_agents):
        p = FixedVictimProblem.build(task, team, dyn, obs, st, eps=args.eps, victims=(v,))
        sol = get_solver("pgd").solve(p, **pgd_options("default"))
        mad = make_attack("mad", task, eps=args.eps, victims=(v,), team=team)
        step = mad.perturb(obs, st, np.random.default_rng(0))
        f0, f_mad = p.clean_value(), p.value(step.dx)
        pm = mad.problem(obs, st)
        dev_c = pm.objective.quantity(pm.value(sol.dx))
        print(f"| {task.name} | {args.eps:g} | {v} | {np.sum(f0 - sol.objective):.4g} | {np.sum(f0 - f_mad):.4g} | "
              f"{np.mean(f_mad > f0):.2f} | {dev_c.mean():.3f} | {step.objective.mean():.3f} |")  # fmt: skip


if __name__ == "__main__":
    main()
