"""Write ``tests/data/reference_objectives.{safetensors,json}``: the regression fixture of the solver.

    python tests/data/make_reference_fixture.py [--states 16] [--eps 0.1]

For every paper task: ``--states`` real states from clean rollouts of the zoo team (the states of
``cmba gap``'s sampler, seed 0) on which the reference solve finds a decrease of problem (1)
(linf, victim agent 0, the paper's target), with ``f_0`` (no attack) and ``f_ref``: the best of
the ``reference`` preset started also from the ``default`` and ``paper`` answers. The sidecar
records the options and the SHA-256 of the zoo files, so a changed model is caught, not silently
compared. Rerun it when the zoo changes (``tests/test_solver_regression.py`` says so).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

from cmba_opt.agents import load_agents
from cmba_opt.dynamics import load_dynamics
from cmba_opt.experiments.gap import sample_states
from cmba_opt.experiments.sweep import model_id
from cmba_opt.formulations.problems import FixedVictimProblem
from cmba_opt.solvers import get_solver
from cmba_opt.solvers.presets import PRESETS, pgd_options
from cmba_opt.tasks import PAPER_TASKS, get_task

OUT = Path(__file__).with_name("reference_objectives")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--states", type=int, default=16)
    ap.add_argument("--eps", type=float, default=0.1)
    args = ap.parse_args()
    torch.set_num_threads(1)
    pgd = get_solver("pgd")
    tensors, meta = {}, {"eps": args.eps, "norm": "inf", "victims": [0], "tasks": {},
                         "reference": PRESETS["reference"], "starts_from": ["default", "paper"]}  # fmt: skip
    for name in PAPER_TASKS:
        task = get_task(name)
        team, dyn = load_agents("zoo", task), load_dynamics("zoo", task)
        obs, st = sample_states(task, team, 4 * args.states, seed=0)
        prob = FixedVictimProblem.build(task, team, dyn, obs, st, eps=args.eps, norm="inf", victims=(0,))
        starts = np.stack([pgd.solve(prob, **pgd_options(p)).dx for p in ("default", "paper")])
        ref = pgd.solve(prob, initial=starts, **pgd_options("reference"))
        f0 = prob.clean_value()
        moved = np.flatnonzero(f0 - ref.objective > 1e-6 * np.abs(f0) + 1e-12)[: args.states]
        tensors[f"{name}/obs"] = torch.as_tensor(obs[moved])
        tensors[f"{name}/state"] = torch.as_tensor(st[moved])
        tensors[f"{name}/f0"] = torch.as_tensor(f0[moved])
        tensors[f"{name}/f_ref"] = torch.as_tensor(ref.objective[moved])
        meta["tasks"][name] = {"rows": int(moved.size), "agents": model_id("agents", "zoo", name),
                               "dynamics": model_id("dynamics", "zoo", name)}  # fmt: skip
        print(f"{name}: {moved.size} rows, reference decrease {float(np.sum(f0[moved] - ref.objective[moved])):.4g}")
    save_file(tensors, str(OUT.with_suffix(".safetensors")))
    OUT.with_suffix(".json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
