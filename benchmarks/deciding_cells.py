"""The cheap comparison before a 64-episode grid: one attack on the attack suite's cells that decide,
at ``--episodes`` reset seeds, paired against the suite's stored 64-episode cells of every family.

    python benchmarks/deciding_cells.py --family strongest [--options JSON] [--cells T:V:EPS,...]
                                        [--episodes 16] [--label NAME] [--out results.jsonl]

For each cell (task, single victim, linf eps; default :data:`DECIDING`: where MAD or the critic
attack beats the default cMBA in the suite, and the Walker2d-2x3 cells where cMBA beats MAD) the
attack runs ``--episodes`` episodes of a cell seeded ``--seed`` (0: the suite's reset seeds, their
first E; another seed: E held-out reset seeds, for judging a recipe chosen on seed 0) with one torch
thread, and each family's stored cell of the suite (``docs/results/store.sqlite``: MAD, the critic attack, cMBA
``default`` and ``paper`` and, once stored, ``strongest``; the cells of the attack-suite and
linf-grid specs at 64 episodes, found by their config hashes) gives its first E episodes, the same
reset seeds: the paired difference ``attack - family`` with its 95% bootstrap interval. Prints one
Markdown row per cell and appends a JSON line with the returns to ``--out``. The attack's own
random starts differ from the stored cells' (their generators are the cells'), the reset seeds do
not. With ``--seed`` other than 0 the stored cells have none of its reset seeds: the attack is paired
instead against the runs of other labels already in ``--out`` on the same cell, seed and episode count
(run ``--family mad --label mad`` first, then the recipes).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

DECIDING = ("HalfCheetah-2x3:1:0.2,HalfCheetah-6x1:3:0.1,Ant-4x2:2:0.1,Ant-4x2:1:0.025,HalfCheetah-2x3:0:0.05,"
            "HalfCheetah-2x3:0:0.1,Walker2d-2x3:1:0.05,Walker2d-2x3:0:0.1,Ant-4x2:0:0.075,HalfCheetah-6x1:3:0.2,"
            "HalfCheetah-6x1:4:0.2,Ant-4x2:3:0.05")  # fmt: skip


def stored_families(store, task: str, victim: int, eps: float, episodes: int) -> dict[str, np.ndarray]:
    """The first ``episodes`` returns of each family's 64-episode suite cell (task, [victim], eps)."""
    from cmba_opt.experiments.store import config_hash
    from cmba_opt.experiments.sweep import cells, with_model_ids
    from cmba_opt.report.specs import spec

    found = {}
    plans = {"paper": spec("attack-suite", episodes=64, preset="paper", tasks=[task]),
             "cmba default": spec("linf-grid", episodes=64, preset="default", tasks=[task]),
             "cmba paper": spec("linf-grid", episodes=64, preset="paper", tasks=[task])}  # fmt: skip
    for plan, sp in plans.items():
        for c in cells(sp):
            if c["victims"] != [victim] or abs(c["eps"] - eps) > 1e-12 or c["norm"] != "inf":
                continue
            name = plan if plan.startswith("cmba") else c["attack"]
            if (plan.startswith("cmba")) != (c["attack"] == "cmba"):
                continue
            rows = store.rows("WHERE config_hash = ?", (config_hash(with_model_ids(c)),))
            ret = {r["episode"]: r["return"] for r in rows}
            if all(k in ret for k in range(episodes)):
                found[name] = np.array([ret[k] for k in range(episodes)])
    return found


def earlier_runs(out: str | None, task: str, victim: int, eps: float, seed: int, episodes: int,
                 label: str) -> dict[str, np.ndarray]:
    """The returns of the other labels' runs in ``out`` on this cell, cell seed and episode count."""
    import os

    found: dict[str, np.ndarray] = {}
    if not out or not os.path.exists(out):
        return found
    with open(out) as fh:
        for line in fh:
            d = json.loads(line)
            if (d["task"], d["victim"], d.get("seed", 0), len(d["returns"])) == (task, victim, seed, episodes) \
                    and abs(d["eps"] - eps) < 1e-12 and d["label"] != label:
                found[d["label"]] = np.asarray(d["returns"], dtype=float)
    return found


def main() -> None:
    from cmba_opt.agents import load_agents
    from cmba_opt.attacks import make_attack
    from cmba_opt.attacks.registry import load_models
    from cmba_opt.evaluation import evaluate
    from cmba_opt.experiments.store import ResultStore
    from cmba_opt.report.bootstrap import paired_difference_ci
    from cmba_opt.tasks import get_task

    ap = argparse.ArgumentParser()
    ap.add_argument("--family", default="strongest")
    ap.add_argument("--options", default=None, help="the family's attack_options (JSON)")
    ap.add_argument("--cells", default=DECIDING, help="TASK:VICTIM:EPS, comma-separated")
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0, help="the cell seed (0: the suite's reset seeds; else held out)")
    ap.add_argument("--label", default=None)
    ap.add_argument("--out", default=None, help="append one JSON line per cell here")
    ap.add_argument("--db", default="docs/results/store.sqlite")
    ap.add_argument("--adversary", default="zoo", help="the adversary of the adversarial-policy family: zoo | PATH")
    ap.add_argument("--critic", default="zoo", help="the critic of the critic and lookahead families: zoo | PATH; "
                    "'{task}', '{victim}' and '{eps}' in it are filled per cell")
    args = ap.parse_args()
    torch.set_num_threads(1)
    opts = json.loads(args.options) if args.options else None
    label = args.label or args.family
    store = ResultStore(args.db)
    against = "the suite's cells" if args.seed == 0 else f"the runs in {args.out} on the same cell seed"
    print(f"{label}: {args.episodes} episodes of cell seed {args.seed}, paired against {against}")
    print("| task | victim | eps | family means | attack | mean | - each family [95% CI] | wall s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for spec in args.cells.split(","):
        tname, v, eps = spec.split(":")
        task, v, eps = get_task(tname), int(v), float(eps)
        team = load_agents("zoo", task)
        kw = {} if opts is None else {"attack_options": opts}
        critic = args.critic.format(task=tname, victim=v, eps=f"{eps:g}")
        models = load_models(args.family, task, team=team, victims=(v,), adversary=args.adversary, critic=critic,
                             eps=eps)
        attack = make_attack(args.family, task, **models, eps=eps, victims=(v,), **kw)
        t0 = time.perf_counter()
        ret = np.asarray(evaluate(task, team, attack, episodes=args.episodes, seed=args.seed).returns, dtype=float)
        wall = time.perf_counter() - t0
        if args.seed == 0:
            fams = stored_families(store, tname, v, eps, args.episodes)
        else:
            fams = earlier_runs(args.out, tname, v, eps, args.seed, args.episodes, label)
        diffs = {f: paired_difference_ci(ret, r) for f, r in fams.items()}
        means = ", ".join(f"{f} {r.mean():.0f}" for f, r in fams.items())
        cis = "; ".join(f"{f} {d:+.0f} [{lo:+.0f}, {hi:+.0f}]" for f, (d, lo, hi) in diffs.items())
        print(f"| {tname} | {v} | {eps:g} | {means} | {label} | {ret.mean():.0f} | {cis} | {wall:.0f} |", flush=True)
        if args.out:
            with open(args.out, "a") as fh:
                fh.write(json.dumps({"label": label, "family": args.family, "options": opts, "critic": critic,
                                     "task": tname, "victim": v,
                                     "eps": eps, "seed": args.seed, "returns": ret.tolist(), "wall_s": wall,
                                     "families": {f: r.tolist() for f, r in fams.items()}}) + "\n")  # fmt: skip
    store.close()


if __name__ == "__main__":
    main()
