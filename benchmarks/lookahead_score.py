"""How well the model's H-step return ranks the lookahead attack's candidates, against the simulator.

    python benchmarks/lookahead_score.py --task HalfCheetah-6x1 --eps 0.2 --victim 3 [--states 40] [--horizons 5,20,40]

On ``--states`` states of clean episodes of the shipped team (one every 25 steps of reset seeds
0, 1, ...), the lookahead attack's stage-1 candidates (MAD's answer and the action-box vertices'
action matches) are scored by :class:`~cmba_opt.formulations.objectives.PredictedReturn` (the
dynamics model and the task's reward) and by
:class:`~cmba_opt.formulations.objectives.SimulatedReturn` (the episode's own MuJoCo, restored),
over each horizon. Prints per horizon: the mean Spearman correlation of the two scores over the
candidates of a state, how often both pick the same candidate, and the mean absolute error of the
model's return. ``--truth T`` also ranks every score (the model's, the model's over 5 steps with
the critic's value beyond them, the critic alone, the simulator's 5 steps) against the
simulator's return over ``T`` steps, and says how often MAD's answer is the candidate of the lowest
``T``-step return.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def main() -> None:
    from cmba_opt.agents import load_agents
    from cmba_opt.attacks import make_attack
    from cmba_opt.attacks.registry import load_models
    from cmba_opt.formulations.objectives import PredictedReturn, SimulatedReturn, TeamValue
    from cmba_opt.tasks import Simulator, get_task

    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="HalfCheetah-6x1")
    ap.add_argument("--eps", type=float, default=0.2)
    ap.add_argument("--victim", type=int, default=3)
    ap.add_argument("--states", type=int, default=40)
    ap.add_argument("--horizons", default="5,20,40")
    ap.add_argument("--truth", type=int, default=0,
                    help="also rank every score against the simulator's return over this many steps (0: no)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    task = get_task(args.task)
    team = load_agents("zoo", task)
    models = load_models("lookahead", task, team=team, victims=(args.victim,))
    attack = make_attack("lookahead", task, **models, eps=args.eps, victims=(args.victim,))
    V, dyn, rew, critic = attack.victims, attack.dynamics, attack.reward, models["critic"]
    gamma = float(critic.meta.get("fit", {}).get("gamma", 0.99))
    horizons = [int(h) for h in args.horizons.split(",")]
    # name -> (the model's score, the simulator's score of the same horizon or None)
    scores = {f"model H={h}": (lambda sim, h=h: PredictedReturn(dyn, rew, V, h), lambda sim, h=h: SimulatedReturn((sim,), V, h))
              for h in horizons}  # fmt: skip
    if args.truth:
        scores["model H=5 + critic"] = (lambda sim: PredictedReturn(dyn, rew, V, 5, fall_value=0.0, terminal=critic,
                                                                    gamma=gamma), None)  # fmt: skip
        scores["critic Q(s, a)"] = (lambda sim: TeamValue(critic, V), None)
        scores["simulator H=5"] = (lambda sim: SimulatedReturn((sim,), V, 5), None)
    stats = {k: {"rho": [], "same": [], "mae": [], "rho_truth": [], "same_truth": []} for k in scores}
    rng, seen, seed, n_cands = np.random.default_rng(0), 0, 0, 0
    mad_best: list[float] = []
    mad_gap: list[float] = []
    while seen < args.states:
        env = task.make_env()
        o, _ = env.reset(seed=seed)
        sim = Simulator(task, env)
        for t in range(1000):
            obs = np.concatenate([o[a] for a in task.agents])[None]
            if t % 25 == 10 and seen < args.states:
                st = np.asarray(env.state())[None]
                cands = attack.candidates(obs, st, rng)
                n_cands = len(cands)

                def values(objective, obs=obs, st=st, cands=cands):
                    p = attack.problem(obs, st, objective)
                    return np.array([p.value(c)[0] for c in cands])

                truth = values(SimulatedReturn((sim,), V, args.truth)) if args.truth else None
                if truth is not None:  # candidate 0 is MAD's answer
                    mad_best.append(float(np.argmin(truth) == 0))
                    mad_gap.append(float(truth[0] - truth.min()))
                for name, (model, simulated) in scores.items():
                    m = values(model(sim))
                    if simulated is not None:
                        s_ = values(simulated(sim))
                        stats[name]["rho"].append(_spearman(m, s_))
                        stats[name]["same"].append(float(np.argmin(m) == np.argmin(s_)))
                        stats[name]["mae"].append(float(np.abs(m - s_).mean()))
                    if truth is not None:
                        stats[name]["rho_truth"].append(_spearman(m, truth))
                        stats[name]["same_truth"].append(float(np.argmin(m) == np.argmin(truth)))
                seen += 1
            a = team.act_numpy(obs.astype(np.float32))[0]
            o, _, term, trunc, _ = env.step({x: a[sl].astype(np.float32) for x, sl in zip(task.agents, task.act_slices)})
            if any(term.values()) or any(trunc.values()) or seen >= args.states:
                break
        env.close()
        seed += 1

    def mean(x):
        return f"{np.nanmean(x):.3f}" if len(x) else "-"

    print(f"{args.task} victim {args.victim} eps {args.eps}: {seen} states, {n_cands} candidates each")
    head = f"{'score':<20} {'spearman vs simulator (same H)':>30} {'same choice':>12} {'|error| of return':>18}"
    if args.truth:
        head += f" {'spearman vs simulator H=' + str(args.truth):>26} {'same choice':>12}"
    print(head)
    if args.truth:
        print(f"the simulator's {args.truth}-step return is lowest at MAD's answer on {np.mean(mad_best):.2f} of the "
              f"states; MAD's answer is above the lowest candidate by {np.mean(mad_gap):.2f} on average")  # fmt: skip
    for name, st_ in stats.items():
        line = f"{name:<20} {mean(st_['rho']):>30} {mean(st_['same']):>12} {mean(st_['mae']):>18}"
        if args.truth:
            line += f" {mean(st_['rho_truth']):>26} {mean(st_['same_truth']):>12}"
        print(line)


if __name__ == "__main__":
    main()
