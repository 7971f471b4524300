"""Accuracy of f_d on held-out transitions, next to the persistence baseline s_{t+1} = s_t.

    mse         = mean_j mean_i (f_d(s_i, a_i)_j - s'_ij)^2                 (raw units)
    nmse        = mean_j [ mean_i (f_d(s_i, a_i)_j - s'_ij)^2 / Var_i(s'_ij) ]
    target_nmse = the same mean over the task's target indices only (paper Appendix A)

and ``persistence_*`` the same figures for the prediction ``s'_i = s_i``. The report's test set is
fresh: ``n`` transitions collected by the zoo agents (half) and by uniform random actions (half)
with seeds no training data uses (seed 10_000 + ...), so it is held out by construction.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from cmba_opt.device import module_device
from cmba_opt.tasks import TaskSpec

REPORT_SEED = 10_000


@torch.no_grad()
def predict(model, s: np.ndarray, a: np.ndarray, batch: int = 8192) -> np.ndarray:
    out = []
    for k in range(0, len(s), batch):
        st = torch.as_tensor(s[k : k + batch], dtype=torch.float32, device=module_device(model))
        at = torch.as_tensor(a[k : k + batch], dtype=torch.float32, device=module_device(model))
        out.append(model(st, at).double().cpu().numpy())
    return np.concatenate(out)


def _errors(pred: np.ndarray, s2: np.ndarray, target: np.ndarray) -> dict[str, float]:
    err = ((pred - s2) ** 2).mean(0)
    var = np.maximum(s2.var(0), 1e-12)
    out = {"mse": float(err.mean()), "nmse": float((err / var).mean())}
    if target.size:
        out["target_mse"] = float(err[target].mean())
        out["target_nmse"] = float((err[target] / var[target]).mean())
    return out


def prediction_errors(model, data: dict[str, np.ndarray], task: TaskSpec) -> dict[str, Any]:
    """The figures of the module docstring for ``model`` and for persistence on ``data``."""
    s, a, s2 = (np.asarray(data[k], dtype=np.float64) for k in ("s", "a", "s2"))
    target = np.asarray(task.target_indices, dtype=np.int64)
    ours = _errors(predict(model, s, a), s2, target)
    pers = {f"persistence_{k}": v for k, v in _errors(s, s2, target).items()}
    return {**ours, **pers, "samples": int(len(s))}


def report_test_set(task: TaskSpec, n: int = 20_000) -> dict[str, np.ndarray]:
    """Fresh held-out transitions: ``n/2`` from the zoo agents (if shipped) and the rest random."""
    from cmba_opt.agents import load_agents
    from cmba_opt.dynamics.data import _collect_chunk
    from cmba_opt.errors import CmbaError

    try:
        team = load_agents("zoo", task)
    except CmbaError:
        team = None
    parts = []
    if team is not None:
        parts.append(_collect_chunk(task, team, n // 2, (REPORT_SEED, 0), 0.1))
    parts.append(_collect_chunk(task, None, n - sum(len(p["s"]) for p in parts), (REPORT_SEED, 1), 0.0))
    return {k: np.concatenate([p[k] for p in parts]) for k in ("s", "a", "s2", "done")}
