"""cMBA-D's data-driven failure state: the documented rule (terminations, else lowest reward; the
medoid of the candidates), the shipped records, the weighted full-state target, and the attack on it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cmba_opt.agents import load_agents
from cmba_opt.dynamics import load_dynamics
from cmba_opt.errors import CmbaError
from cmba_opt.experiments.gap import sample_states
from cmba_opt.formulations.failure import MIN_CANDIDATES, failure_id, failure_path, failure_state
from cmba_opt.formulations.problems import FixedVictimProblem, Target
from cmba_opt.solvers import get_solver
from cmba_opt.solvers.presets import pgd_options
from cmba_opt.tasks import get_task

PAPER_TASKS = ("Walker2d-2x3", "HalfCheetah-2x3", "HalfCheetah-6x1", "Ant-4x2")


def _data(task, n, rng):
    S = task.state_dim
    return {"s": rng.normal(size=(n, S)), "s2": rng.normal(size=(n, S)), "r": rng.normal(size=n),
            "term": np.zeros(n, bool)}  # fmt: skip


def test_rule_terminations_and_medoid():
    task = get_task("Walker2d-2x3")
    rng = np.random.default_rng(0)
    d = _data(task, 400, rng)
    term = rng.choice(400, size=MIN_CANDIDATES + 2, replace=False)
    d["term"][term] = True
    d["s2"][term] = 5.0 + 0.01 * rng.normal(size=(len(term), task.state_dim))
    d["s2"][term[0]] = 5.0  # the one at the centre of the cluster
    rec = failure_state(task, d)
    assert rec["rule"] == "termination" and rec["candidates"] == len(term)
    np.testing.assert_array_equal(rec["state"], d["s2"][term[0]])
    w = np.asarray(rec["weights"])
    var = np.concatenate([d["s"], d["s2"]]).var(0)
    np.testing.assert_allclose(w, 1 / (task.state_dim * var))


def test_rule_lowest_reward_without_terminations():
    task = get_task("HalfCheetah-2x3")
    rng = np.random.default_rng(1)
    d = _data(task, 1000, rng)
    d["term"][:2] = True  # fewer than MIN_CANDIDATES: not the termination rule
    rec = failure_state(task, d)
    assert rec["rule"] == "lowest reward" and rec["candidates"] == 10
    low = np.argsort(d["r"])[:10]
    assert any(np.array_equal(rec["state"], d["s2"][i]) for i in low)


@pytest.mark.parametrize("name", PAPER_TASKS)
def test_shipped_failure_states(name):
    task = get_task(name)
    rec = json.loads(failure_path(task).read_text())
    assert rec["rule"] == ("lowest reward" if name.startswith("HalfCheetah") else "termination")
    t = Target.parse("data", task)
    assert t.indices == tuple(range(task.state_dim)) and np.allclose(t.values, rec["state"])
    assert Target.parse(failure_id(task), task) == t  # the pinned form is the same target
    with pytest.raises(CmbaError, match="changed since this cell was planned"):
        Target.parse("data@0000000000000000", task)


def test_cmba_d_decreases_the_distance_to_the_failure_state():
    task = get_task("Walker2d-2x3")
    team, dyn = load_agents("zoo", task), load_dynamics("zoo", task)
    obs, st = sample_states(task, team, 16, seed=0, episodes=1)
    p = FixedVictimProblem.build(task, team, dyn, obs, st, eps=0.1, victims=(0,), target=Target.parse("data", task))
    sol = get_solver("pgd").solve(p, **pgd_options("default"))
    assert np.all(sol.objective <= sol.objective_clean + 1e-6)
    assert (sol.objective_clean - sol.objective).sum() > 0


def test_target_comparison_pairs_the_cells():
    from cmba_opt.report.tables import target_comparison

    rng = np.random.default_rng(0)
    base = 1000 + rng.normal(0, 50, 16)

    def rec(label, eps, r):
        return {"task": "Walker2d-2x3", "label": label, "eps": eps, "episodes": 16, "returns": list(r),
                "mean": float(np.mean(r)), "std": float(np.std(r)), "victims": [0]}  # fmt: skip

    grid = [rec("No attack", 0.0, base + 500), rec("cMBA (agent 0)", 0.1, base)]
    data = [rec("cMBA [data@0123] (agent 0)", 0.1, base + 100 + rng.normal(0, 1, 16))]
    md, rows = target_comparison(data, grid)
    assert rows[0]["verdict"] == "higher" and 95 < rows[0]["paired_diff"] < 105  # paired: the episode noise cancels
    assert "| Walker2d-2x3 | 0 | 0.1 |" in md
