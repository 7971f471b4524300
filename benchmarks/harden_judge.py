"""A hardened team against the team it came from, before the full judgement (``cmba report``):

    python benchmarks/harden_judge.py --task Walker2d-2x3 --hardened RUN/agents [--baseline zoo]
        [--eps 0.1] [--episodes 16] [--families uniform,gaussian,mad,cmba]

For both teams, every single victim and every family (the noise baselines, MAD with its default
search, cMBA with its default preset and the zoo's dynamics model), and no attack, the returns of
the same reset seeds (``0 .. episodes-1``); then per victim the worst family's mean (the
"worst over the suite" of this subset: the critic attack, Lin et al.'s and the strongest attack
need a critic fitted for the hardened team and are left to ``cmba report``), the share of the
baseline's gap ``clean - worst`` the hardened team recovers,

    recovered = (worst_h - worst_b) / (clean_b - worst_b),

and paired 95% bootstrap intervals of hardened minus baseline for the clean return and for every
family (same reset seeds). One evaluator batch per team (every cell in lockstep).

Then per agent, on ``--bound-states`` clean states of the baseline team (the same states for both
teams), the certified bound on ``max_{dx} ||pi_i(o_i + dx) - pi_i(o_i)||_inf``
(:func:`cmba_opt.report.hardening.deviation_estimates`: linear relaxations) and MAD's estimate of
it (the deviation its search reaches), both means over the states. ``cmba report --agents RUN/agents
--baseline zoo`` is the full judgement (every family, a critic fitted for the hardened team).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from cmba_opt.agents import load_agents
from cmba_opt.attacks import make_attack
from cmba_opt.dynamics import load_dynamics
from cmba_opt.evaluation.evaluator import evaluate_many
from cmba_opt.report.bootstrap import paired_difference_ci
from cmba_opt.report.hardening import deviation_estimates
from cmba_opt.tasks import get_task


def returns(task, team, families, eps, episodes):
    dyn = load_dynamics("zoo", task) if "cmba" in families else None
    cells = [("none", None, None)]
    for v in range(task.n_agents):
        for f in families:
            models = {"team": team, "dynamics": dyn} if f == "cmba" else {"team": team}
            cells.append((f, v, make_attack(f, task, eps=eps, victims=(v,), **models)))
    res = evaluate_many(task, team, [c[2] for c in cells], episodes=episodes, seeds=0)
    return {(f, v): np.asarray(r.returns, dtype=np.float64) for (f, v, _), r in zip(cells, res)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", required=True)
    ap.add_argument("--hardened", required=True)
    ap.add_argument("--baseline", default="zoo")
    ap.add_argument("--eps", type=float, default=0.1)
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--families", default="uniform,gaussian,mad,cmba")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--bound-states", type=int, default=100)
    ap.add_argument("--json", default=None, help="also write the returns and the summary here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    task = get_task(args.task)
    fams = [f.strip() for f in args.families.split(",") if f.strip()]
    got = {}
    for name, spec in (("baseline", args.baseline), ("hardened", args.hardened)):
        got[name] = returns(task, load_agents(spec, task), fams, args.eps, args.episodes)
    b, h = got["baseline"], got["hardened"]
    d = paired_difference_ci(h[("none", None)], b[("none", None)])
    print(f"{task.name}, eps {args.eps:g}, {args.episodes} episodes (reset seeds 0..{args.episodes - 1})")
    print(f"clean: baseline {b[('none', None)].mean():.0f}, hardened {h[('none', None)].mean():.0f} "
          f"({h[('none', None)].mean() / b[('none', None)].mean():.3f}; paired difference {d[0]:.0f} [{d[1]:.0f}, {d[2]:.0f}])")  # fmt: skip
    summary = {}
    for v in range(task.n_agents):
        wb = min(fams, key=lambda f: b[(f, v)].mean())
        wh = min(fams, key=lambda f: h[(f, v)].mean())
        cb, worst_b, worst_h = b[("none", None)].mean(), b[(wb, v)].mean(), h[(wh, v)].mean()
        rec = (worst_h - worst_b) / (cb - worst_b) if cb > worst_b else float("nan")
        line = [f"victim {v}: worst baseline {wb} {worst_b:.0f}, worst hardened {wh} {worst_h:.0f}, recovered {rec:.2f};"]
        for f in fams:
            lo_hi = paired_difference_ci(h[(f, v)], b[(f, v)])
            line.append(f"{f} {b[(f, v)].mean():.0f} -> {h[(f, v)].mean():.0f} [{lo_hi[1]:.0f}, {lo_hi[2]:.0f}]")
        print(" ".join(line))
        summary[v] = {"worst_baseline": [wb, worst_b], "worst_hardened": [wh, worst_h], "recovered": rec}
    from cmba_opt.experiments.gap import sample_states

    base = load_agents(args.baseline, task)
    obs, st = sample_states(task, base, args.bound_states, seed=0, episodes=2)
    bounds = {k: deviation_estimates(task, load_agents(spec, task), obs, st, args.eps)
              for k, spec in (("baseline", args.baseline), ("hardened", args.hardened))}  # fmt: skip
    for i in range(task.n_agents):
        (bb, fb), (bh, fh) = bounds["baseline"][i], bounds["hardened"][i]
        print(f"agent {i}: certified deviation bound {bb:.3f} -> {bh:.3f}; MAD's estimate {fb:.3f} -> {fh:.3f} "
              f"(linf, mean over {len(obs)} clean states)")
        summary.setdefault("bounds", {})[i] = {"baseline": [bb, fb], "hardened": [bh, fh]}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"args": vars(args), "summary": summary,
                       "returns": {k: {f"{f}:{v}": r.tolist() for (f, v), r in t.items()} for k, t in got.items()}},
                      fh, indent=1)  # fmt: skip


if __name__ == "__main__":
    main()
