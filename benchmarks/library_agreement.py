"""A TorchRL or skrl team through the engine against the same policy in the library's own loop.

    python benchmarks/library_agreement.py --task HalfCheetah-2x3 --torchrl runs/torchrl-hc/policy.pt \\
        --skrl runs/skrl-hc/agent.pt --episodes 4

For each team, whole episodes: the returns of the library's own deterministic evaluation (the
examples' ``own_evaluation``) and of the engine's evaluator one episode at a time on the same
reset seeds (``evaluate(episodes=1, seed=k)``: the networks see the same batch shapes, so the
trajectories are the same and the returns differ by the rounding of the summed rewards), the
largest difference between the engine's actions and the library's on the library's own
trajectories (:func:`cmba_opt.agents.libraries.action_agreement`), and the E episodes of one
``cmba evaluate --episodes E`` cell in one batch against the library on the same resets: there the
matrix shapes differ, the actions by float32 rounding, and 1000 chaotic steps amplify it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cmba_opt.agents import load_agents  # noqa: E402
from cmba_opt.agents.libraries import action_agreement  # noqa: E402
from cmba_opt.evaluation import evaluate  # noqa: E402
from cmba_opt.tasks import get_task  # noqa: E402


def own(kind: str, task, path: str, episodes: int, max_steps: int | None, seed: int = 0):
    """The library's own evaluation of the saved team on ``cmba evaluate --seed seed``'s resets: ``(returns, traces)``."""
    if kind == "torchrl":
        import torch

        from examples import torchrl_mappo

        return torchrl_mappo.own_evaluation(task, torch.load(path, weights_only=False), seed, episodes, max_steps,
                                            trace=True)
    from examples import skrl_ippo

    env = skrl_ippo.make_env(task)
    layout = json.loads((Path(path).parent / "cmba_layout.json").read_text())
    agent = skrl_ippo.make_agent(env, int(layout["model_kwargs"]["hidden"]), 16, 3e-4)
    env.close()
    agent.load(path)  # skrl's own loader: the policies and their observation scalers
    return skrl_ippo.own_evaluation(task, agent, seed, episodes, max_steps, trace=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="HalfCheetah-2x3")
    p.add_argument("--torchrl", default=None)
    p.add_argument("--skrl", default=None)
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    task = get_task(args.task)
    rows = []
    for kind in ("torchrl", "skrl"):
        path = getattr(args, kind)
        if not path:
            continue
        spec = f"{kind}:{path}"
        team = load_agents(spec, task)
        # one episode at a time (seeds 0..E-1), as the library's loop runs: the same batch shapes
        theirs, traces = [], []
        for k in range(args.episodes):
            r, tr = own(kind, task, path, 1, None, seed=k)
            theirs.append(r[0])
            traces += tr
        ours = [float(evaluate(task, team, None, episodes=1, seed=k).returns[0]) for k in range(args.episodes)]
        # the E episodes of one cmba cell (seed 0) in one batch, against the library's loop on the same resets
        batched_theirs, _ = own(kind, task, path, args.episodes, None)
        batched = evaluate(task, team, None, episodes=args.episodes, seed=0).returns
        rows.append({"team": kind, "steps": task.max_episode_steps, "library": theirs, "cmba": ours,
                     "max_rel_diff": float(np.max(np.abs(np.asarray(theirs) - ours) / np.abs(theirs))),
                     "action_agreement": action_agreement(team, traces),
                     "batched_library": batched_theirs, "batched_cmba": [float(x) for x in batched],
                     "batched_max_abs_diff": float(np.max(np.abs(np.asarray(batched_theirs) - batched)))})  # fmt: skip
        print(json.dumps(rows[-1]), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
