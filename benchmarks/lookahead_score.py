"""How well the model's H-step return ranks the lookahead attack's candidates, against the simulator.

    python benchmarks/lookahead_score.py --task HalfCheetah-6x1 --eps 0.2 --victim 3 [--states 40] [--horizons 5,20,40]

On ``--states`` states of clean episodes of the shipped team (one every 25 steps of reset seeds
0, 1, ...), the lookahead attack's stage-1 candidates (MAD's answer and the action-box vertices'
action matches) are scored by :class:`~cmba_opt.formulations.objectives.PredictedReturn` (the
dynamics model and the task's reward) and by
:class:`~cmba_opt.formulations.objectives.SimulatedReturn` (the episode's own MuJoCo, restored),
over each horizon. Prints per horizon: the mean Spearman correlation of the two scores over the
candidates of a state, how often both pick the same candidate, and the mean absolute error of the
model's return.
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
    from cmba_opt.formulations.objectives import PredictedReturn, SimulatedReturn
    from cmba_opt.tasks import Simulator, get_task

    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="HalfCheetah-6x1")
    ap.add_argument("--eps", type=float, default=0.2)
    ap.add_argument("--victim", type=int, default=3)
    ap.add_argument("--states", type=int, default=40)
    ap.add_argument("--horizons", default="5,20,40")
    args = ap.parse_args()
    torch.set_num_threads(1)
    task = get_task(args.task)
    team = load_agents("zoo", task)
    models = load_models("lookahead", task, team=team, victims=(args.victim,))
    attack = make_attack("lookahead", task, **models, eps=args.eps, victims=(args.victim,))
    horizons = [int(h) for h in args.horizons.split(",")]
    stats = {h: {"rho": [], "same": [], "mae": []} for h in horizons}
    rng, seen, seed = np.random.default_rng(0), 0, 0
    while seen < args.states:
        env = task.make_env()
        o, _ = env.reset(seed=seed)
        sim = Simulator(task, env)
        for t in range(1000):
            obs = np.concatenate([o[a] for a in task.agents])[None]
            if t % 25 == 10 and seen < args.states:
                st = np.asarray(env.state())[None]
                cands = attack.candidates(obs, st, rng)
                for h in horizons:
                    pm = attack._problem(obs, st, PredictedReturn(attack.dynamics, attack.reward, attack.victims, h))
                    ps = attack._problem(obs, st, SimulatedReturn((sim,), attack.victims, h))
                    m = np.array([pm.value(c)[0] for c in cands])
                    s = np.array([ps.value(c)[0] for c in cands])
                    stats[h]["rho"].append(_spearman(m, s))
                    stats[h]["same"].append(float(np.argmin(m) == np.argmin(s)))
                    stats[h]["mae"].append(float(np.abs(m - s).mean()))
                seen += 1
            a = team.act_numpy(obs.astype(np.float32))[0]
            o, _, term, trunc, _ = env.step({x: a[sl].astype(np.float32) for x, sl in zip(task.agents, task.act_slices)})
            if any(term.values()) or any(trunc.values()) or seen >= args.states:
                break
        env.close()
        seed += 1
    print(f"{args.task} victim {args.victim} eps {args.eps}: {seen} states, {len(cands)} candidates each")
    print(f"{'H':>4} {'spearman(model, simulator)':>28} {'same choice':>12} {'|model - simulator| return':>28}")
    for h in horizons:
        s = stats[h]
        print(f"{h:>4} {np.nanmean(s['rho']):>28.3f} {np.mean(s['same']):>12.2f} {np.mean(s['mae']):>28.2f}")


if __name__ == "__main__":
    main()
