"""Writes the four notebooks from these cell sources (kept as code so diffs stay readable).

    python notebooks/make_notebooks.py
"""

from __future__ import annotations

from pathlib import Path

import nbformat as nbf

HERE = Path(__file__).parent

SETUP = """import os
import numpy as np
import torch
torch.set_num_threads(1)
from cmba_opt.tasks import get_task
from cmba_opt.agents import load_agents
from cmba_opt.dynamics import load_dynamics, DynamicsModel
from cmba_opt.errors import CmbaError
SMALL = os.environ.get("CMBA_NOTEBOOK_SMALL") == "1"   # tests run the notebooks on small budgets
TASK = "HalfCheetah-2x3"
task = get_task(TASK)
try:
    team, dyn = load_agents("zoo", task), load_dynamics("zoo", task)
    print("shipped zoo agents and dynamics model")
except CmbaError as exc:
    print("zoo not available, using random models:", exc)
    team = load_agents("random", task)
    torch.manual_seed(0)
    dyn = DynamicsModel.for_task(task, hidden=(64, 64)); dyn.requires_grad_(False)
"""

STATE = """from cmba_opt.experiments.gap import sample_states
obs, state = sample_states(task, team, n=4 if SMALL else 32, seed=0, episodes=1 if SMALL else 2)
print(obs.shape, state.shape)
"""

EXPLORE = [
    ("md", "# Explore one formulation at one state\n\nProblem (1)/(2) of the paper at a real state of "
     "HalfCheetah-2x3: victim agent 0, linf budget. We look at the objective along PGD's iterates and at "
     "the perturbation it finds."),
    ("code", SETUP),
    ("code", STATE),
    ("code", """from cmba_opt.formulations.problems import FixedVictimProblem
prob = FixedVictimProblem.build(task, team, dyn, obs[:1], state[:1], eps=0.1, norm="inf", victims=(0,))
print("objective at dx = 0:", prob.clean_value())
print("target indices", prob.objective.target_index, "target values", prob.objective.target_value)"""),
    ("code", """from cmba_opt.solvers import get_solver
pgd = get_solver("pgd")
curve = [pgd.solve(prob, steps=k).objective[0] for k in range(0, 31, 5)]
print("best objective after K steps:", dict(zip(range(0, 31, 5), np.round(curve, 6))))
assert all(b <= a + 1e-9 for a, b in zip(curve, curve[1:]))  # the best iterate never gets worse"""),
    ("code", """sol = pgd.solve(prob)
dx = sol.dx[0, task.obs_slices[0]]
print("status", sol.status[0], "violation", sol.violation[0])
print("dx of agent 0:", np.round(dx, 3))
print("coordinates at the budget:", int(np.sum(np.isclose(np.abs(dx), 0.1))), "of", dx.size)"""),
    ("code", """import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
fig, ax = plt.subplots(1, 2, figsize=(9, 3))
ax[0].plot(range(0, 31, 5), curve, marker="o"); ax[0].set_xlabel("K"); ax[0].set_ylabel("objective")
ax[1].bar(range(dx.size), dx); ax[1].set_xlabel("observation index of agent 0"); ax[1].set_ylabel("dx")
fig.tight_layout()"""),
]

COMPARE = [
    ("md", "# Compare solvers on one formulation\n\nThe same batch of problems (1)/(2) and (5) solved by every "
     "backend: objective, optimality gap to the best, time, status. The gap is "
     "`(f - f_best) / max(f_0 - f_best, tiny)`."),
    ("code", SETUP),
    ("code", STATE),
    ("code", """from cmba_opt.formulations.problems import FixedVictimProblem, VictimSelectionProblem
from cmba_opt.solvers import get_solver, solver_names
import time
opts = {"casadi": {"max_iter": 10 if SMALL else 50}}
def compare(prob):
    rows = {}
    for name in solver_names():
        s = get_solver(name)
        t0 = time.perf_counter(); sol = s.solve(prob, **opts.get(name, {})); dt = time.perf_counter() - t0
        rows[name] = (sol, dt)
    f0 = rows["pgd"][0].objective_clean
    best = np.min([r[0].objective for r in rows.values()], axis=0)
    for name, (sol, dt) in rows.items():
        gap = (sol.objective - best) / np.maximum(f0 - best, 1e-6 * np.abs(f0) + 1e-12)
        print(f"{name:>7}: median gap {np.median(gap):.4f}  max gap {gap.max():.4f}  "
              f"{1000 * dt / prob.batch:8.1f} ms/solve  statuses {set(sol.status)}")
    return rows
fixed = compare(FixedVictimProblem.build(task, team, dyn, obs, state, eps=0.1, norm="inf", victims=(0,)))"""),
    ("code", """sel = compare(VictimSelectionProblem.build(task, team, dyn, obs, state, eps=0.1, norm=1, n_victims=1))
ex = sel["miqp"][0]
print("exact sets (MIQP on the linearisation):", [list(np.flatnonzero(v)) for v in ex.victims[:4]])
print("greedy sets (PGD on every subset):     ", [list(np.flatnonzero(v)) for v in sel["pgd"][0].victims[:4]])
print("relaxation lower bounds:", np.round(ex.extra["lower_bound"][:4], 6))"""),
]

TABLE = [
    ("md", "# Reproduce a table from the results store\n\nA small sweep (Uniform, Gaussian and cMBA on each "
     "agent) is run into a SQLite store, then pivoted into the paper's `mean (std)` layout. Running the "
     "cell again computes nothing: the store already holds every episode."),
    ("code", SETUP),
    ("code", """import tempfile, pathlib, json
from cmba_opt.experiments.store import ResultStore
from cmba_opt.experiments.sweep import run_sweep
zoo = "random" if "random" in str(team.meta.get("kind")) else "zoo"
spec = {"sweep": {"episodes": 2 if SMALL else 8, "max_steps": 60 if SMALL else 1000, "agents": zoo,
                  "solver_options": {"steps": 5 if SMALL else 30}},
        "grid": [{"tasks": [TASK], "attacks": ["uniform", "gaussian"], "eps": [0.05, 0.1], "victims": [[0], [1]]}]}
if zoo == "zoo":
    spec["grid"].append({"tasks": [TASK], "attacks": ["cmba"], "eps": [0.05, 0.1], "victims": [[0], [1]]})
db = pathlib.Path(tempfile.mkdtemp()) / "results.sqlite"
store = ResultStore(db)
print(run_sweep(spec, store, workers=1, progress=False))
print(run_sweep(spec, store, workers=1, progress=False))   # resumed: nothing left to run"""),
    ("code", """from collections import defaultdict
cells = defaultdict(list)
for r in store.rows():
    cells[(r["attack"], tuple(json.loads(r["victims"])), r["eps"])].append(r["return"])
eps_list = sorted({k[2] for k in cells})
print(f"{'method':<26}" + "".join(f"eps={e:<12g}" for e in eps_list))
for method in sorted({k[:2] for k in cells}):
    line = f"{method[0] + ' (agent ' + ','.join(map(str, method[1])) + ')':<26}"
    for e in eps_list:
        v = np.array(cells[(*method, e)])
        line += f"{v.mean():>7.0f} ({v.std():.0f})   "
    print(line)"""),
]


CERTIFY = [
    ("md", "# Certify one state: from interval bounds to MILP\n\nProblem (1)/(2) at a real state of "
     "HalfCheetah-6x1 (victim 0, linf eps 0.05): the best objective an attack finds is an upper bound of "
     "the optimum; each bounding method of `cmba_opt.certify` gives a valid lower bound. We watch the "
     "certified interval shrink from interval arithmetic to linear relaxations, to branch and bound over "
     "the victim's action, to the same with the action's exact range from a MILP."),
    ("code", SETUP.replace('TASK = "HalfCheetah-2x3"', 'TASK = "HalfCheetah-6x1"')),
    ("code", """from cmba_opt.experiments.gap import sample_states
from cmba_opt.formulations.problems import FixedVictimProblem
from cmba_opt.solvers import get_solver
from cmba_opt.solvers.presets import pgd_options
obs, state = sample_states(task, team, n=8, seed=0, episodes=1)
prob = FixedVictimProblem.build(task, team, dyn, obs, state, eps=0.05, norm="inf", victims=(0,))
best = get_solver("pgd").solve(prob, **pgd_options({"preset": "reference" if not SMALL else "default"}))
f0 = prob.clean_value()
row = int(np.argmax(f0 - best.objective))   # the state where the attack moves the objective most
print("row", row, "objective at dx = 0:", f0[row], "best found:", best.objective[row])"""),
    ("code", """from cmba_opt.certify import certify_fixed
one = FixedVictimProblem.build(task, team, dyn, obs[row:row + 1], state[row:row + 1], eps=0.05, norm="inf",
                               victims=(0,))
budget = 2.0 if SMALL else 20.0
ladder = [("interval",), ("interval", "linear"), ("interval", "linear", "split"),
          ("interval", "linear", "split", "milp")]
for methods in ladder:
    c = certify_fixed(one, (0,), best.dx[row:row + 1], methods=methods, time_limit=budget)
    print(f"{'+'.join(methods):<30} lower bound {c.lower_bound[0]:12.6f}  best {c.upper_bound[0]:12.6f}  "
          f"certified gap {c.certified_gap[0]:.4f}  ({sum(c.seconds.values()):.1f} s)")
    assert c.lower_bound[0] <= c.upper_bound[0] + 1e-9"""),
    ("md", "The certified gap `(best - LB) / (f0 - LB)` is 1 when the bound proves nothing beyond the clean "
     "objective and 0 when the best point found is certified optimal. Interval bounds are vacuous here: "
     "the 3 x 1000 model widens any interval; the linear relaxation of the whole chain is tighter, and "
     "branching over the victim's one action dimension (its tanh output) closes most of the rest."),
]


def write(name: str, cells: list[tuple[str, str]]) -> None:
    nb = nbf.v4.new_notebook()
    nb.cells = [nbf.v4.new_markdown_cell(src) if kind == "md" else nbf.v4.new_code_cell(src) for kind, src in cells]
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nbf.write(nb, HERE / name)


if __name__ == "__main__":
    write("01_explore_formulation.ipynb", EXPLORE)
    write("02_compare_solvers.ipynb", COMPARE)
    write("03_table_from_store.ipynb", TABLE)
    write("04_certify_one_state.ipynb", CERTIFY)
