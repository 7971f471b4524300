"""The shipped artifacts: every zoo file loads for its task, is refused for another, and carries its sidecar."""

from __future__ import annotations

import json

import pytest

from cmba_opt.agents import ZOO_DIR, load_agents
from cmba_opt.dynamics import load_dynamics
from cmba_opt.errors import CmbaError
from cmba_opt.tasks import PAPER_TASKS, get_task

SHIPPED = [t for t in PAPER_TASKS if (ZOO_DIR / t).exists()]


def test_something_is_shipped_and_small():
    assert SHIPPED, "the zoo ships no task"
    total = sum(p.stat().st_size for p in ZOO_DIR.rglob("*") if p.is_file())
    assert total < 60 * 2**20


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_artifacts_load_and_are_refused_elsewhere(name):
    task = get_task(name)
    other = get_task("Ant-4x2" if name != "Ant-4x2" else "HalfCheetah-2x3")
    if (ZOO_DIR / name / "agents.json").exists():
        team = load_agents("zoo", task)
        assert team.task.name == name
        with pytest.raises(CmbaError, match=name):
            load_agents(str(ZOO_DIR / name / "agents"), other)
    if (ZOO_DIR / name / "dynamics.json").exists():
        meta = json.loads((ZOO_DIR / name / "dynamics.json").read_text())
        for key in ("train_samples", "test_samples", "fit", "epoch", "holdout_errors", "data"):
            assert key in meta
        assert meta["fit"]["lr"] in meta["fit"]["lrs"]
        dyn = load_dynamics("zoo", task)
        assert dyn.net.hidden == (1000, 1000, 1000)
        with pytest.raises(CmbaError, match=name):
            load_dynamics(str(ZOO_DIR / name / "dynamics"), other)


MAD_CRITICS = sorted(p.parent.name for p in ZOO_DIR.glob("*/critic-mad.safetensors"))


@pytest.mark.parametrize("name", MAD_CRITICS)
def test_shipped_value_under_mad_is_conditioned_on_the_suite_cells(name):
    """A task's ``critic-mad``: one ``Q^MAD(s, a; victims, eps)`` over the suite's cells of the task
    (every single victim at the linf grid's eps), fitted for the zoo team; it binds to each of them
    and refuses a cell it was not fitted on."""
    import torch

    from cmba_opt.agents.critic import check_critic_team, load_critic
    from cmba_opt.report.specs import LINF_EPS

    task = get_task(name)
    critic = load_critic(str(ZOO_DIR / task.name / "critic-mad"), task)
    check_critic_team(critic, load_agents("zoo", task))
    want = [((v,), e) for v in range(task.n_agents) for e in LINF_EPS[name]]
    assert sorted(critic.cells) == want and "HalfCheetah-2x3" in MAD_CRITICS
    assert critic.meta["under"]["attack"] == "mad" and len(critic.meta["holdout"]["by_cell"]) == len(want)
    s, a = torch.zeros(3, task.state_dim), torch.zeros(3, task.act_dim)
    values = {c: critic.at(*c)(s, a) for c in critic.cells}
    assert all(torch.isfinite(v).all() for v in values.values())
    assert len({round(float(v[0]), 4) for v in values.values()}) > 1, "the condition should change the value"
    with pytest.raises(CmbaError, match="not on victims"):
        critic.at((0,), 0.15)
