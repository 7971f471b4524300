"""Solver benchmarks: the frontier of PGD settings (share of the reference decrease against ms per
row), and milliseconds per attacked timestep for each backend with PGD's GFLOP/s.

    python benchmarks/solvers.py --frontier [--tasks ...] [--states 48] [--norms inf,1] [--settings a,b]
        [--objective target|deviation|value|action-match]
    python benchmarks/solvers.py [--tasks Ant-4x2,...] [--batches 1,16,256] [--threads 1] [--casadi-rows 8]

**Frontier.** For every task and eps of the paper's grids (linf: the linf-grid budgets of each
task; l1: Table 2's budgets, on Ant-4x2 where the paper has them), ``--states`` real states from
clean rollouts of the zoo team (victim agent 0, the paper's target) are solved with every setting
of :data:`SETTINGS`, timed in the same run (ms per row; ``x paper`` is the ratio to the ``paper``
preset's time measured on the same problem just before). Then the ``reference`` preset runs,
started also from every setting's answer, and each setting's share of the total decrease
``sum (f_0 - f) / sum (f_0 - f_ref)`` (and the 10th percentile of the per-row share) is printed,
with ``f_ref`` the best any setting or the reference found. ``warm`` settings start also from the
answer of the same setting on the state one step earlier in the same episode, which is what the
attack does with ``warm_start`` (that previous solve is not counted in the time). With
``--objective deviation|value|action-match`` the problems carry MAD's, the critic attack's or Lin et
al.'s objective and the settings are :data:`POLICY_SETTINGS` (the family's preset first); ``x paper``
is then the ratio to cMBA's ``paper`` preset on the target problem of the same states and budget (the
cost the defaults are held to: at most 3x).

**Speed** (without ``--frontier``):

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
from cmba_opt.solvers.presets import BASE, pgd_options, resolve_preset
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


# name -> pgd options (a preset name, or {"preset": ..., overrides}); "warm" in a name adds the answer
# on the previous state as a start
SETTINGS: dict[str, object] = {
    "paper": "paper",
    "default": "default",
    "default-l1": "default-l1",
    "default-action-l1": "default-action-l1",
    "default-target-l1": "default-target-l1",
    "default-action": "default-action",  # a name: "default" here is the drawn-start DEFAULT options, on every task
    "default-target": "default-target",
    "adam-zero-30 (solver base)": {"preset": "default", **{k: BASE[k] for k in ("update", "step", "steps", "init",
                                   "restarts", "restart_init", "schedule", "screen", "keep")}},
    "steepest 16x8 const": {"update": "steepest", "step": 0.5, "steps": 8, "restarts": 16, "restart_init": "random",
                            "init": "sign", "schedule": "constant", "screen": None},
    "steepest 32x20 cos, screen 1 keep 2": {"update": "steepest", "step": 0.5, "steps": 20, "restarts": 32,
                                            "init": "sign", "restart_init": "mixed", "schedule": "cosine",
                                            "screen": 1, "keep": 2},
    "adam 32x30 cos 0.5, screen 1 keep 2": {"preset": "default", "step": 0.5},
    "adam 16x30 cos, screen 1 keep 2": {"preset": "default", "restarts": 16},
    "adam 48x30 cos, screen 1 keep 2": {"preset": "default", "restarts": 48},
    "adam 64x30 cos, screen 1 keep 2": {"preset": "default", "restarts": 64},
    "adam 48x30 cos, screen 1 keep 3": {"preset": "default", "restarts": 48, "keep": 3},
    "adam 32x30 cos, screen 1 keep 3": {"preset": "default", "keep": 3},
    "adam 32x30 cos, screen 1 keep 1": {"preset": "default", "keep": 1},
    "adam 32x30 cos, screen 1 keep 4": {"preset": "default", "keep": 4},
    "adam 32x40 cos, screen 1 keep 2": {"preset": "default", "steps": 40},
    "adam 32x30 cos, patience 5": {"preset": "default", "screen": None, "patience": 5},
    "adam 32x30 cos, screen 0 keep 2": {"preset": "default", "screen": 0},
    "adam 32x30 cos, screen 0 keep 4": {"preset": "default", "screen": 0, "keep": 4},
    "default + warm": "default",
    "action 32x30 as4, screen 0 keep 2": {"preset": "default", "init": "zero", "restarts": 1, "action_starts": 32,
                                          "action_steps": 4, "screen": 0, "keep": 2},
    "action 32x30 as4, screen 0 keep 1": {"preset": "default", "init": "zero", "restarts": 1, "action_starts": 32,
                                          "action_steps": 4, "screen": 0, "keep": 1},
    "action 16 + drawn 16, screen 1 keep 2": {"preset": "default", "restarts": 16, "action_starts": 16,
                                              "action_steps": 4},
    "action 24x25 as4, screen 0 keep 1": {"preset": "default", "init": "zero", "restarts": 1, "action_starts": 24,
                                          "action_steps": 4, "screen": 0, "keep": 1, "steps": 25},
    "action 16x20 as4, screen 0 keep 1": {"preset": "default", "init": "zero", "restarts": 1, "action_starts": 16,
                                          "action_steps": 4, "screen": 0, "keep": 1, "steps": 20},
    # l1 on Ant-4x2: default-action-l1 with more survivors, starts, ascent steps or descent steps
    "action-l1 keep 4": {"preset": "default-action-l1", "keep": 4},
    "action-l1 64 starts": {"preset": "default-action-l1", "action_starts": 64},
    "action-l1 as8": {"preset": "default-action-l1", "action_steps": 8},
    "action-l1 64 starts keep 4": {"preset": "default-action-l1", "action_starts": 64, "keep": 4},
    "action-l1 keep 4 x30": {"preset": "default-action-l1", "keep": 4, "steps": 30},
    "action-l1 share 0.1": {"preset": "default-action-l1", "sparse_share": 0.1},
    "action-l1 share 0.4": {"preset": "default-action-l1", "sparse_share": 0.4},
    "action-l1 step 0.25": {"preset": "default-action-l1", "step": 0.25},
    "action-l1 step 1": {"preset": "default-action-l1", "step": 1.0},
    "action-l1 keep 4 as8": {"preset": "default-action-l1", "keep": 4, "action_steps": 8},
    "action-l1 + drawn 16": {"preset": "default-action-l1", "init": "sign", "restarts": 16, "restart_init": "mixed"},
    # the best one-coordinate points (the l1 ball's vertices) as starts, scored by value
    "coord 2, sparse x20 keep 2": {"preset": "default-action-l1", "action_starts": 0, "coordinate_starts": 2},
    "coord 4, sparse x20 keep 2": {"preset": "default-action-l1", "action_starts": 0, "coordinate_starts": 4,
                                   "screen": 1},
    "coord 4, sparse x20 keep 4": {"preset": "default-action-l1", "action_starts": 0, "coordinate_starts": 4,
                                   "keep": 4},
    "coord 2 + action 16, keep 2": {"preset": "default-action-l1", "action_starts": 16, "coordinate_starts": 2},
    # the best target actions of a grid over the victim's action box, realised by the action match
    "target 4 g9, keep 2": {"preset": "default-action-l1", "action_starts": 0, "target_actions": 4},
    "target 4 g9 + coord 2, keep 2": {"preset": "default-action-l1", "action_starts": 0, "target_actions": 4,
                                      "coordinate_starts": 2},
    "target 3 g7, keep 2": {"preset": "default-action-l1", "action_starts": 0, "target_actions": 3, "target_grid": 7},
    "target 3 g7 m10, keep 2": {"preset": "default-action-l1", "action_starts": 0, "target_actions": 3,
                                "target_grid": 7, "match_steps": 10},
    "target 3 g7, keep 1": {"preset": "default-action-l1", "action_starts": 0, "target_actions": 3, "target_grid": 7,
                            "keep": 1},
    "target 2 g7, keep 2": {"preset": "default-action-l1", "action_starts": 0, "target_actions": 2, "target_grid": 7},
    "target 4 g9, keep 1": {"preset": "default-action-l1", "action_starts": 0, "target_actions": 4, "keep": 1},
    # linf on Ant-4x2: the target-action starts beside or instead of default-action's starts aimed in action space
    "default-action + target 3 g7": {"preset": "default-action", "target_actions": 3, "target_grid": 7},
    "default-action, target 3 g7 instead": {"preset": "default-action", "action_starts": 0, "target_actions": 3,
                                            "target_grid": 7},
    "coord 2, sparse x30 keep 2": {"preset": "default-action-l1", "action_starts": 0, "coordinate_starts": 2,
                                   "steps": 30},
}


# the policy objectives' frontier (``--objective deviation|value|action-match``): steepest (sign for
# linf) steps, cosine-decayed, ties keep dx = 0; the families' presets first
# (``step_abs = None``: the step is ``step * eps``; until 2026-12-21 these rows inherited the paper preset's
# absolute ``step_abs = 0.5``, so the tables of docs/solvers.md measured before then ran absolute steps of 0.5)
_S = {"update": "steepest", "schedule": "cosine", "prefer_zero": True, "init": "sign", "restart_init": "mixed",
      "step": 0.5, "step_abs": None, "steps": 30, "screen": None, "keep": 1, "patience": 0}  # fmt: skip
POLICY_SETTINGS: dict[str, object] = {
    "family preset": None,  # the family's default: mad-default, critic-default or action-match-default, resolved
    "the suite's search": None,  # mad-8x30, critic-8x30 or action-match-30: what the attack suite's stored cells ran
    "search-32x30 (preset)": "search-32x30",
    "steepest 16x30 0.5": {"preset": "paper", **_S, "restarts": 16},
    "steepest 32x30 0.5": {"preset": "paper", **_S, "restarts": 32},
    "steepest 32x30 0.5, screen 1 keep 4": {"preset": "paper", **_S, "restarts": 32, "screen": 1, "keep": 4},
    "steepest 64x30 0.5, screen 1 keep 4": {"preset": "paper", **_S, "restarts": 64, "screen": 1, "keep": 4},
    "steepest 32x60 0.5, patience 15": {"preset": "paper", **_S, "restarts": 32, "steps": 60, "patience": 15},
    "steepest 64x30 0.5": {"preset": "paper", **_S, "restarts": 64},
    "steepest 96x20 0.5": {"preset": "paper", **_S, "restarts": 96, "steps": 20},
    "steepest 128x15 0.5": {"preset": "paper", **_S, "restarts": 128, "steps": 15},
    "steepest 64x15 0.5": {"preset": "paper", **_S, "restarts": 64, "steps": 15},
    "steepest 16x30 0.5 from 0": {"preset": "paper", **_S, "restarts": 16, "init": "zero", "restart_init": "alternate"},
    # l1: the sparse step (the gradient on its largest 20% of coordinates, l1-normalised) and starts aimed in action space
    "sparse 16x30 0.5": {"preset": "paper", **_S, "update": "sparse", "sparse_share": 0.2, "restarts": 16},
    "sparse 32x30 0.5": {"preset": "paper", **_S, "update": "sparse", "sparse_share": 0.2, "restarts": 32},
    "sparse 32x30 0.5, screen 1 keep 4": {"preset": "paper", **_S, "update": "sparse", "sparse_share": 0.2,
                                          "restarts": 32, "screen": 1, "keep": 4},
    "action 16 + drawn 16, sparse x30": {"preset": "paper", **_S, "update": "sparse", "sparse_share": 0.2, "restarts": 16,
                                         "action_starts": 16, "action_steps": 4},
    "action 16 + drawn 16, sparse x20": {"preset": "paper", **_S, "update": "sparse", "sparse_share": 0.2, "restarts": 16,
                                         "action_starts": 16, "action_steps": 4, "steps": 20},
    "action 8 + drawn 16, sparse x30": {"preset": "paper", **_S, "update": "sparse", "sparse_share": 0.2, "restarts": 16,
                                        "action_starts": 8, "action_steps": 4},
    "action 16 + drawn 8, sparse x30": {"preset": "paper", **_S, "update": "sparse", "sparse_share": 0.2, "restarts": 8,
                                        "action_starts": 16, "action_steps": 4},
    "action 8 + drawn 8, sparse x30": {"preset": "paper", **_S, "update": "sparse", "sparse_share": 0.2, "restarts": 8,
                                       "action_starts": 8, "action_steps": 4},
    "action 8 + drawn 16, sparse x20": {"preset": "paper", **_S, "update": "sparse", "sparse_share": 0.2, "restarts": 16,
                                        "action_starts": 8, "action_steps": 4, "steps": 20},
    "action 8 + drawn 8, sparse x30, 1/3 eps": {"preset": "paper", **_S, "update": "sparse", "sparse_share": 0.2,
                                                "restarts": 8, "action_starts": 8, "action_steps": 4,
                                                "step_abs": None, "step": 1 / 3},
    "action 8 + drawn 16, sparse x30, 1/3 eps": {"preset": "paper", **_S, "update": "sparse", "sparse_share": 0.2,
                                                 "restarts": 16, "action_starts": 8, "action_steps": 4,
                                                 "step_abs": None, "step": 1 / 3},
    "action 32, sparse x30, screen 0 keep 4": {"preset": "paper", **_S, "update": "sparse", "sparse_share": 0.2,
                                               "init": "zero", "restarts": 1, "action_starts": 32, "action_steps": 4,
                                               "screen": 0, "keep": 4},
}
# the families' defaults (which resolve by norm and task) and the settings the suite's stored cells ran
FAMILY_PRESET = {"deviation": "mad-default", "value": "critic-default", "action-match": "action-match-default"}
SUITE_SEARCH = {"deviation": "mad-8x30", "value": "critic-8x30", "action-match": "action-match-30"}


def _state_pairs(task, team, n: int, seed: int = 0):
    """``n`` (obs, state) rows from clean rollouts and the rows one step earlier (the same row at t = 0)."""
    from cmba_opt.evaluation import evaluate

    res = evaluate(task, team, None, episodes=4, seed=seed, record=True)
    idx = [(k, t) for k, length in enumerate(res.lengths) for t in range(length)]
    pick = np.sort(np.random.default_rng(seed).choice(len(idx), size=min(n, len(idx)), replace=False))
    cur = [idx[i] for i in pick]
    prev = [(k, max(t - 1, 0)) for k, t in cur]
    ob, st = res.traces["obs"], res.traces["state"]
    take = lambda kt, a: np.stack([a[k, t] for k, t in kt])  # noqa: E731
    return take(cur, ob), take(cur, st), take(prev, ob), take(prev, st)


def frontier(args) -> None:
    from cmba_opt.experiments.gap import decrease_shares, gap_objective
    from cmba_opt.report.paper_tables import TABLE2_EPS
    from cmba_opt.report.specs import LINF_EPS

    target = args.objective == "target"
    table = SETTINGS if target else POLICY_SETTINGS
    names = list(table) if not args.settings else [s.strip() for s in args.settings.split(";")]
    pgd = get_solver("pgd")
    print(f"objective {args.objective}; x paper: ms per row against cMBA's paper preset on the same states and budget")
    print(f"{'task':>16} {'norm':>4} {'eps':>6} {'setting':>40} {'share':>7} {'p10':>6} {'ms/row':>8} {'x paper':>8}")
    for name in args.tasks.split(","):
        task = get_task(name)
        team, dyn, _, _ = models(task)
        obs, st, obs_p, st_p = _state_pairs(task, team, args.states)
        critic = adversary = None
        if args.objective == "value":
            from cmba_opt.agents.critic import load_critic

            critic = load_critic("zoo", task)
        if args.objective == "action-match":
            from cmba_opt.agents.adversary import load_adversary

            try:
                adversary = load_adversary("zoo", task, agent=0)
            except CmbaError as exc:
                print(f"{name}: skipped ({exc})")
                continue
        grids = []
        if "inf" in args.norms.split(","):
            grids += [("inf", e) for e in LINF_EPS[name]]
        if "1" in args.norms.split(",") and name == "Ant-4x2":
            grids += [(1, e) for e in TABLE2_EPS]
        if args.eps:
            grids = [(n, e) for n, e in grids if e in [float(x) for x in args.eps.split(",")]]
        for norm, eps in grids:
            def build(o, s, objective=args.objective, task=task, team=team, dyn=dyn, eps=eps, norm=norm,
                      critic=critic, adversary=adversary):  # fmt: skip
                own = gap_objective(objective, task, team, o, victims=(0,), critic=critic, adversary=adversary)
                return FixedVictimProblem.build(task, team, dyn if own is None else None, o, s, eps=eps, norm=norm,
                                                victims=(0,), objective=own)  # fmt: skip

            prob, prev = build(obs, st), build(obs_p, st_p)
            f0 = prob.clean_value()
            cmba = build(obs, st, "target")
            pgd.solve(cmba, steps=1)  # warm-up
            t0 = time.perf_counter()
            pgd.solve(cmba, **pgd_options("paper"))
            paper_ms = 1000 * (time.perf_counter() - t0) / prob.batch
            res = {}
            for s in names:
                if table[s] is not None:
                    opts = pgd_options(table[s])
                elif s == "the suite's search":
                    opts = pgd_options(SUITE_SEARCH[args.objective])
                else:  # the family's default here
                    opts = pgd_options(resolve_preset(FAMILY_PRESET[args.objective], norm, name))
                initial = None
                if "warm" in s:
                    initial = pgd.solve(prev, **opts).dx[None]
                t0 = time.perf_counter()
                sol = pgd.solve(build(obs, st), initial=initial, **opts)
                res[s] = (sol, time.perf_counter() - t0)
            starts = np.stack([sol.dx for sol, _ in res.values()])
            ref = pgd.solve(prob, initial=starts, **pgd_options("reference"))
            f_ref = np.minimum(ref.objective, np.min([sol.objective for sol, _ in res.values()], 0))
            for s, (sol, wall) in [*res.items(), ("reference", (ref, float("nan")))]:
                sh = decrease_shares(f0, sol.objective, f_ref)
                ms = 1000 * wall / prob.batch
                p10 = sh["share_p10"] if sh["share_p10"] is not None else float("nan")
                print(f"{name:>16} {str(norm):>4} {eps:>6g} {s:>40} {sh['share_of_reference']:>7.3f} {p10:>6.2f} "
                      f"{ms:>8.1f} {ms / paper_ms:>8.2f}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", default=",".join(PAPER_TASKS))
    ap.add_argument("--batches", default="1,16,256")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--casadi-rows", type=int, default=8)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--frontier", action="store_true", help="share of the reference decrease against ms per row")
    ap.add_argument("--states", type=int, default=48)
    ap.add_argument("--norms", default="inf,1")
    ap.add_argument("--eps", default=None, help="only these budgets of the grids, e.g. 0.05,0.1")
    ap.add_argument("--settings", default=None, help="names of SETTINGS separated by ';' (default: all)")
    ap.add_argument("--objective", default="target", choices=("target", "deviation", "value", "action-match"),
                    help="--frontier of this objective (target: cMBA's; the others: POLICY_SETTINGS)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.frontier:
        frontier(args)
        return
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
