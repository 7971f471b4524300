"""The data-driven failure state of cMBA-D: a full global-state target taken from collected data.

The paper's target (Appendix A) names a few state coordinates by hand. cMBA-D takes instead a whole
state vector ``s*`` that the team was actually seen to fail in, and asks the attack to drive the
predicted next state towards it over every coordinate, each scaled by its spread in the data:

    d(s_hat, s*) = sum_{j=1..S} w_j (s_hat_j - s*_j)^2,     w_j = 1 / (S var_j)

(``var_j`` the variance of coordinate ``j`` over the data's states; ``1/S`` keeps ``d`` of order 1).

**The rule** (:func:`failure_state`), per task, on transitions of the zoo team under observation
noise (:func:`cmba_opt.agents.critic.collect`: clean and uniform noise on every agent):

- *termination* (Walker2d, Ant, any task whose episodes end when the body leaves its healthy
  range), when the data holds at least :data:`MIN_CANDIDATES` terminations: the candidates are the
  terminal states (the state each terminating transition reached);
- *lowest reward* otherwise (HalfCheetah never terminates): the candidates are the states reached
  by the 1% of transitions with the lowest reward (at least :data:`MIN_CANDIDATES`).

``s*`` is the candidates' medoid under the scaled distance (the candidate with the smallest summed
distance to the others): a failure the data shows repeatedly, not one outlier. The record (state,
weights, rule, candidates, data) is written to ``cmba_opt/data/failure/<task>.json`` by
``cmba failure-state --task T --write`` and read by ``--target data``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from cmba_opt.errors import CmbaError
from cmba_opt.tasks import TaskSpec

FAILURE_DIR = Path(__file__).resolve().parent.parent / "data" / "failure"
MIN_CANDIDATES = 5


def failure_state(task: TaskSpec, data: dict[str, np.ndarray]) -> dict[str, Any]:
    """The module docstring's rule on ``data`` (arrays ``s``, ``r``, ``s2``, ``term``)."""
    states = np.concatenate([data["s"], data["s2"]])
    var = states.var(0)
    if not np.all(np.isfinite(var)) or len(states) < 2:
        raise CmbaError("the failure-state data has too few or non-finite states: collect more episodes")
    S = task.state_dim
    w = 1.0 / (S * np.maximum(var, 1e-8))
    term = np.flatnonzero(data["term"])
    if len(term) >= MIN_CANDIDATES:
        rule, cand = "termination", data["s2"][term]
    else:
        k = max(MIN_CANDIDATES, int(np.ceil(0.01 * len(data["r"]))))
        low = np.argsort(data["r"], kind="stable")[:k]
        rule, cand = "lowest reward", data["s2"][low]
    diff = cand[:, None, :] - cand[None, :, :]
    dist = ((diff**2) * w).sum(-1)
    pick = int(dist.sum(1).argmin())
    return {"task": task.name, "rule": rule, "state": cand[pick].tolist(), "weights": w.tolist(),
            "candidates": int(len(cand)), "terminations": int(len(term)), "transitions": int(len(data["r"])),
            "medoid_mean_distance": float(dist[pick].mean())}  # fmt: skip


def failure_path(task: TaskSpec) -> Path:
    return FAILURE_DIR / f"{task.name}.json"


def write_failure_state(task: TaskSpec, record: dict[str, Any]) -> Path:
    path = failure_path(task)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=1))
    return path


def failure_id(task: TaskSpec) -> str:
    """``data@<sha>``: the ``--target data`` of this task's failure-state file as a sweep cell records
    it (the first 16 hex digits of the file's SHA-256), so a rewritten file is another cell."""
    import hashlib

    load_failure_state(task)
    return "data@" + hashlib.sha256(failure_path(task).read_bytes()).hexdigest()[:16]


def load_failure_state(task: TaskSpec, expect: str | None = None) -> dict[str, Any]:
    """The shipped failure-state record of ``task`` (refuses a missing or mismatched one, and one whose
    :func:`failure_id` is not ``expect`` when given)."""
    path = failure_path(task)
    if not path.exists():
        raise CmbaError(f"no data-driven failure state for {task.name}: make one with `cmba failure-state --task "
                        f"{task.name} --write`, or give the target as KEY=VALUE pairs")  # fmt: skip
    rec = json.loads(path.read_text())
    if rec.get("task") != task.name or len(rec.get("state", ())) != task.state_dim:
        raise CmbaError(f"{path} is not a {task.state_dim}-dim failure state of {task.name}: write it again with "
                        f"`cmba failure-state --task {task.name} --write`")  # fmt: skip
    if expect is not None and expect != failure_id(task):
        raise CmbaError(f"the failure state of {task.name} ({path}) changed since this cell was planned "
                        f"({expect}): plan the sweep again")  # fmt: skip
    return rec
