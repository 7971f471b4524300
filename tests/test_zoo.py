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
