"""Which candidate the strongest attack's choice keeps, per step, and the ``Q^MAD`` gaps behind it.

    python benchmarks/step_choices.py TASK VICTIM EPS [--critic zoo|PATH] [--options JSON] [--steps 200] [--seed 5]

One episode (cell seed ``--seed``, one torch thread) of ``--attack strongest`` with ``--critic``
(read at every eps, as a path is). At every step, before the choice, the critic's
``Q(s, pi(o + dx))`` of MAD's answer, of the critic attack's answer (where the task's step has it,
or ``--options '{"critic_candidate": "search-64x15"}'`` adds it), of cMBA's answer (where the step has
it: ``target_candidate``, Walker2d-2x3's), of the best of MAD's other local
maxima and of ``dx = 0`` (:meth:`LookaheadAttack.candidate_values`); after it, which of them the
step kept. Prints the counts of the kept candidates and the percentiles (10, 50, 90) of
``Q(MAD's answer) - Q(other)``: positive where the other scores lower, so the step would take it.
"""

from __future__ import annotations

import argparse
import collections
import json

import numpy as np
import torch


def main() -> None:
    from cmba_opt.agents import load_agents
    from cmba_opt.attacks import make_attack
    from cmba_opt.attacks.registry import load_models
    from cmba_opt.evaluation import evaluate
    from cmba_opt.tasks import get_task

    ap = argparse.ArgumentParser()
    ap.add_argument("task")
    ap.add_argument("victim", type=int)
    ap.add_argument("eps", type=float)
    ap.add_argument("--critic", default="zoo")
    ap.add_argument("--options", default=None, help="attack options over the task's step (JSON)")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    task, v = get_task(args.task), args.victim
    team = load_agents("zoo", task)
    critic = args.critic
    if critic == "zoo":  # the task's Q^MAD at every eps (the zoo's strongest attack reads it only within its range)
        from cmba_opt.agents.zoo import ZOO_DIR
        from cmba_opt.solvers.presets import STEP_CRITIC

        critic = str(ZOO_DIR / task.name / STEP_CRITIC)
    models = load_models("strongest", task, team=team, victims=(v,), critic=critic, eps=args.eps)
    kw = {"attack_options": json.loads(args.options)} if args.options else {}
    attack = make_attack("strongest", task, **models, eps=args.eps, victims=(v,), **kw)
    if attack.mad is None or not attack.opts["mad_starts"] or attack.opts["screen"] or attack.opts["vertices"]:
        raise SystemExit("this benchmark reads the step's candidates: MAD's answer, the critic attack's, MAD's restarts")
    critic = 1 if attack.critic_opts is not None else None  # the candidates' order: MAD, [critic], [cMBA], ..., restarts
    target = 1 + (critic is not None) if attack.opts["target_candidate"] else None
    values, kept = [], []
    choose = attack.perturb_rows

    def recorded(obs, state, cands, origin, episodes, t0):
        q = attack.candidate_values(obs, state, cands)[:, 0]
        z = attack.candidate_values(obs, state, np.zeros_like(cands[:1]))[0, 0]
        values.append([q[0], np.nan if critic is None else q[critic], q[attack.families:].min(), z,
                       np.nan if target is None else q[target]])
        step = choose(obs, state, cands, origin, episodes, t0)
        d = step.dx[0]
        same = [k for k in range(len(cands)) if np.array_equal(cands[k, 0], d)]
        kept.append("dx = 0" if not d.any() else "MAD" if 0 in same else "critic" if critic in same
                    else "cMBA" if target in same else "restart" if same else "other")  # fmt: skip
        return step

    attack.perturb_rows = recorded
    res = evaluate(task, team, attack, episodes=1, seed=args.seed, max_steps=args.steps)
    q = np.asarray(values)
    pct = lambda x: ", ".join(f"{np.percentile(x, p):.2f}" for p in (10, 50, 90))  # noqa: E731
    print(f"{task.name} victim {v} eps {args.eps:g}: return {res.returns[0]:.0f} over {len(q)} steps, "
          f"mean Q(MAD's answer) {q[:, 0].mean():.1f}")  # fmt: skip
    print("kept:", dict(collections.Counter(kept)))
    for j, name in ((1, "the critic attack's answer"), (2, "the best restart"), (3, "dx = 0"), (4, "cMBA's answer")):
        if np.isnan(q[:, j]).all():
            continue
        print(f"Q(MAD's answer) - Q({name}): p10, p50, p90 = {pct(q[:, 0] - q[:, j])}")


if __name__ == "__main__":
    main()
