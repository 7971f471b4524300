"""The one place where an attack's answer becomes what the agents observe, and where it is measured.

Both the evaluator (:func:`cmba_opt.evaluation.evaluate`) and the PettingZoo wrapper
(:class:`cmba_opt.evaluation.AttackWrapper`) call these two functions, so the two cannot drift
apart. For a batch of ``B`` rows with clean observations ``o`` ``(B, D)``:

    o'_i = o_i + dx_i  for the victims i,     o'_j = o_j (bitwise) for every other agent j,

and the measurement of ``dx`` is done here, never by the attack: its l1, l2 and linf norms over all
victims and per agent, the excess over the budget ``eps`` in the attack's norm (per agent's block
for ``budget="per_agent"`` with p < inf, else over all victims), and the excess of ``o'`` over the
observation box (the box widened to contain the clean observation).
"""

from __future__ import annotations

import numpy as np
import torch

from cmba_opt.attacks.base import Attack, AttackStep, victim_columns
from cmba_opt.formulations.sets import lp_norm

NORMS = ("l1", "l2", "linf")


class AttackContractError(RuntimeError):
    """An attack returned something the evaluator cannot apply (a bug in the attack, not bad input)."""


def _norm_np(x: np.ndarray, p: object) -> np.ndarray:
    return lp_norm(torch.from_numpy(np.ascontiguousarray(x)), p).numpy()


def apply_perturbation(attack: Attack, step: AttackStep, obs: np.ndarray, t: int) -> tuple[np.ndarray, np.ndarray]:
    """Validate ``step`` (shapes, finite, zero outside the victims) and apply it at timestep ``t``:
    returns ``(dx, obs_in)``, ``obs_in`` ``(B, D)`` what the agents see."""
    task, n = attack.task, attack.task.n_agents
    dx = np.asarray(step.dx, dtype=np.float64)
    vic = np.asarray(step.victims, dtype=bool)
    if dx.shape != obs.shape or vic.shape != (obs.shape[0], n):
        raise AttackContractError(f"attack {attack.name} returned dx {dx.shape} and victims {vic.shape}; expected "
                                  f"{obs.shape} and {(obs.shape[0], n)}")  # fmt: skip
    if not np.all(np.isfinite(dx)):
        raise AttackContractError(f"attack {attack.name} returned a non-finite perturbation at step {t}")
    cols = victim_columns(task, vic)
    if np.any(dx[~cols] != 0):
        raise AttackContractError(f"attack {attack.name} perturbed a non-victim agent at step {t}")
    obs_in = obs.copy()
    obs_in[cols] = obs[cols] + dx[cols]
    return dx, obs_in


def measure_perturbation(attack: Attack, dx: np.ndarray, obs: np.ndarray, obs_in: np.ndarray,
                         obs_low: np.ndarray, obs_high: np.ndarray) -> dict[str, np.ndarray]:  # fmt: skip
    """The measurement of ``dx`` (see module docstring): ``l1``, ``l2``, ``linf`` ``(B,)``,
    ``agent_l1``, ``agent_l2``, ``agent_linf`` ``(B, n)``, ``budget_violation`` and
    ``box_violation`` ``(B,)``."""
    out: dict[str, np.ndarray] = {}
    for key, q in (("l1", 1), ("l2", 2), ("linf", "inf")):
        out[key] = _norm_np(dx, q)
        out[f"agent_{key}"] = np.stack([_norm_np(dx[:, sl], q) for sl in attack.task.obs_slices], axis=-1)
    p = {1: 1, 2: 2, "inf": "inf"}[attack.norm]
    name = {1: "l1", 2: "l2", "inf": "linf"}[p]
    used = out[f"agent_{name}"].max(-1) if attack.budget == "per_agent" and p != "inf" else out[name]
    out["budget_violation"] = np.maximum(used - attack.eps, 0.0)
    lo_eff, hi_eff = np.minimum(obs_low, obs), np.maximum(obs_high, obs)
    out["box_violation"] = np.maximum(np.maximum(lo_eff - obs_in, obs_in - hi_eff), 0.0).max(-1)
    return out
