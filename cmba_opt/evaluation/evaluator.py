"""The one MuJoCo evaluator: every reward the project reports comes from :func:`evaluate`.

Episodes run batched in lockstep: ``episodes`` environments advance together, finished ones are
masked out, and the attack gets one batch of the active episodes per timestep. At each step

    o'_i = o_i + dx_i  for victims i,     o'_j = o_j (bitwise) for every other agent j,
    a = (pi_1(o'_1), ..., pi_n(o'_n)),    env.step(a),

and the evaluator itself measures the perturbation it applied (l1, l2, linf over all victims and per
agent), the excess over the attack's budget ``eps`` in its norm, and the excess over the
observation box, so no attack grades its own feasibility.

Seeding: episode ``k`` resets its environment with the k-th integer of
``SeedSequence(seed).generate_state(episodes)``, and the attack's generator is
``default_rng([seed, 1])``; the same seed gives the same result bit for bit on the same machine.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from cmba_opt.attacks.base import Attack, victim_columns
from cmba_opt.attacks.noise import NoAttack
from cmba_opt.errors import CmbaError
from cmba_opt.formulations.sets import lp_norm
from cmba_opt.tasks import TaskSpec

NORMS = ("l1", "l2", "linf")


class AttackContractError(RuntimeError):
    """An attack returned something the evaluator cannot apply (a bug in the attack, not bad input)."""


@dataclass
class EvalResult:
    """Per-episode returns/lengths and per-step measurements, padded with NaN after an episode ends.

    ``norms[k]`` for k in l1, l2, linf is ``(E, T)`` (all victims together) and ``agent_norms[k]`` is
    ``(E, T, n)``; ``budget_violation`` and ``box_violation`` are ``(E, T)``; ``objective`` and each
    entry of ``solver_stats`` are ``(E, T)`` (NaN where the attack reports nothing). ``traces``
    (when recorded) holds ``state`` ``(E, T+1, S)``, ``obs`` and ``dx`` ``(E, T, D)``, ``action``
    ``(E, T, A)`` and ``reward`` ``(E, T)``.
    """

    task: str
    attack: dict[str, Any]
    seed: int
    returns: np.ndarray
    lengths: np.ndarray
    norms: dict[str, np.ndarray]
    agent_norms: dict[str, np.ndarray]
    budget_violation: np.ndarray
    box_violation: np.ndarray
    objective: np.ndarray
    solver_stats: dict[str, np.ndarray] = field(default_factory=dict)
    traces: dict[str, np.ndarray] | None = None

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std_return(self) -> float:
        return float(np.std(self.returns))

    def summary(self) -> dict[str, Any]:
        """The JSON the CLI prints: aggregate figures plus the per-episode returns and lengths."""

        def nanmax(a: np.ndarray) -> float:
            return float(np.nanmax(a)) if a.size and not np.all(np.isnan(a)) else 0.0

        def nanmean(a: np.ndarray) -> float | None:
            return float(np.nanmean(a)) if a.size and not np.all(np.isnan(a)) else None

        out: dict[str, Any] = {
            "task": self.task,
            **{k: v for k, v in self.attack.items()},
            "seed": self.seed,
            "episodes": int(self.returns.shape[0]),
            "mean_return": self.mean_return,
            "std_return": self.std_return,
            "mean_length": float(np.mean(self.lengths)),
            "max_l1": nanmax(self.norms["l1"]),
            "max_l2": nanmax(self.norms["l2"]),
            "max_linf": nanmax(self.norms["linf"]),
            "max_budget_violation": nanmax(self.budget_violation),
            "steps_over_budget": int(np.nansum(self.budget_violation > 1e-9 * max(1.0, self.attack.get("eps", 0.0)))),
            "max_box_violation": nanmax(self.box_violation),
            "mean_objective": nanmean(self.objective),
            "returns": [float(r) for r in self.returns],
            "lengths": [int(n) for n in self.lengths],
        }
        for k, v in self.solver_stats.items():
            out[f"mean_{k}"] = nanmean(v)
        return out


def _stack_obs(task: TaskSpec, obs: dict[str, np.ndarray]) -> np.ndarray:
    return np.concatenate([np.asarray(obs[a], dtype=np.float64) for a in task.agents])


def _norm_np(x: np.ndarray, p: object) -> np.ndarray:
    return lp_norm(torch.from_numpy(np.ascontiguousarray(x)), p).numpy()


def evaluate(
    task: TaskSpec,
    agents,
    attack: Attack | None = None,
    *,
    episodes: int = 16,
    seed: int = 0,
    max_steps: int | None = None,
    record: bool = False,
    progress: bool = False,
) -> EvalResult:
    """Run ``episodes`` batched episodes of ``agents`` under ``attack`` (see module docstring).

    ``agents`` is a :class:`cmba_opt.agents.Team` (anything with ``act_numpy(obs (B, D)) -> (B, A)``
    and ``task``). Returns an :class:`EvalResult`.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise CmbaError(f"episodes must be a positive integer, got {episodes!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise CmbaError(f"seed must be an integer >= 0, got {seed!r}")
    agent_task = getattr(agents, "task", None)
    if agent_task is not None and (agent_task.name, agent_task.agent_obsk) != (task.name, task.agent_obsk):
        raise CmbaError(f"the agents were made for {agent_task.name} (obsk {agent_task.agent_obsk}), not {task.name}")
    attack = attack if attack is not None else NoAttack(task)
    if attack.task.name != task.name:
        raise CmbaError(f"the attack was built for {attack.task.name}, not {task.name}")
    T = int(max_steps if max_steps is not None else task.max_episode_steps)
    if T < 1:
        raise CmbaError(f"max_steps must be >= 1, got {max_steps!r}")
    E, n, D = int(episodes), task.n_agents, task.obs_dim
    env_seeds = np.random.SeedSequence(seed).generate_state(E).tolist()
    rng = np.random.default_rng([seed, 1])
    obs_low, obs_high = task.obs_bounds()
    eps, p = attack.eps, {1: 1, 2: 2, "inf": "inf"}[attack.norm]
    per_agent = attack.budget == "per_agent" and p != "inf"

    nan = math.nan
    returns = np.zeros(E)
    lengths = np.zeros(E, dtype=np.int64)
    norms = {k: np.full((E, T), nan) for k in NORMS}
    agent_norms = {k: np.full((E, T, n), nan) for k in NORMS}
    budget_violation = np.full((E, T), nan)
    box_violation = np.full((E, T), nan)
    objective = np.full((E, T), nan)
    solver_stats: dict[str, np.ndarray] = {}
    tr: dict[str, list[list[np.ndarray]]] = {
        k: [[] for _ in range(E)] for k in ("state", "obs", "dx", "action", "reward")
    }

    envs = [task.make_env() for _ in range(E)]
    try:
        cur_obs = np.zeros((E, D))
        cur_state = np.zeros((E, task.state_dim))
        for k, env in enumerate(envs):
            o, _ = env.reset(seed=int(env_seeds[k]))
            cur_obs[k] = _stack_obs(task, o)
            cur_state[k] = env.state()
        attack.reset(E, rng)
        active = np.ones(E, dtype=bool)
        bar = tqdm(total=T, desc=f"{task.name} {attack.name}", disable=not progress, leave=False, unit="step")
        for t in range(T):
            idx = np.flatnonzero(active)
            if idx.size == 0:
                break
            obs_b, state_b = cur_obs[idx], cur_state[idx]
            step = attack.perturb(obs_b.copy(), state_b.copy(), rng, episodes=idx)
            dx = np.asarray(step.dx, dtype=np.float64)
            vic = np.asarray(step.victims, dtype=bool)
            if dx.shape != obs_b.shape or vic.shape != (idx.size, n):
                raise AttackContractError(
                    f"attack {attack.name} returned dx {dx.shape} and victims {vic.shape}; expected "
                    f"{obs_b.shape} and {(idx.size, n)}"
                )
            if not np.all(np.isfinite(dx)):
                raise AttackContractError(f"attack {attack.name} returned a non-finite perturbation at step {t}")
            cols = victim_columns(task, vic)
            if np.any(dx[~cols] != 0):
                raise AttackContractError(f"attack {attack.name} perturbed a non-victim agent at step {t}")
            obs_in = obs_b.copy()
            obs_in[cols] = obs_b[cols] + dx[cols]
            actions = np.asarray(agents.act_numpy(obs_in.astype(np.float32)), dtype=np.float64)

            # measurements, by the evaluator itself
            for key, q in (("l1", 1), ("l2", 2), ("linf", "inf")):
                norms[key][idx, t] = _norm_np(dx, q)
                for i, sl in enumerate(task.obs_slices):
                    agent_norms[key][idx, t, i] = _norm_np(dx[:, sl], q)
            if per_agent:
                used = agent_norms[{1: "l1", 2: "l2"}[p]][idx, t].max(-1)
            else:
                used = norms[{1: "l1", 2: "l2", "inf": "linf"}[p]][idx, t]
            budget_violation[idx, t] = np.maximum(used - eps, 0.0)
            lo_eff, hi_eff = np.minimum(obs_low, obs_b), np.maximum(obs_high, obs_b)
            box_violation[idx, t] = np.maximum(np.maximum(lo_eff - obs_in, obs_in - hi_eff), 0.0).max(-1)
            if step.objective is not None:
                objective[idx, t] = np.asarray(step.objective, dtype=np.float64).reshape(-1)
            for key, val in step.stats.items():
                if key not in solver_stats:
                    solver_stats[key] = np.full((E, T), nan)
                solver_stats[key][idx, t] = np.asarray(val, dtype=np.float64).reshape(-1)

            for j, k in enumerate(idx):
                acts = {a: actions[j, sl].astype(np.float32) for a, sl in zip(task.agents, task.act_slices)}
                o, r, term, trunc, _ = envs[k].step(acts)
                reward = float(r[task.agents[0]])
                returns[k] += reward
                lengths[k] += 1
                if record:
                    tr["state"][k].append(cur_state[k].copy())
                    tr["obs"][k].append(obs_b[j])
                    tr["dx"][k].append(dx[j])
                    tr["action"][k].append(actions[j])
                    tr["reward"][k].append(np.asarray(reward))
                cur_obs[k] = _stack_obs(task, o)
                cur_state[k] = envs[k].state()
                if any(term.values()) or any(trunc.values()):
                    active[k] = False
                    if record:
                        tr["state"][k].append(cur_state[k].copy())
            bar.update(1)
            bar.set_postfix(active=int(active.sum()), ret=f"{returns.mean():.0f}")
        bar.close()
    finally:
        for env in envs:
            env.close()

    traces = None
    if record:
        for k in range(E):
            if active[k]:  # ran to max_steps: close the state trace
                tr["state"][k].append(cur_state[k].copy())
        traces = {}
        for key, rows in tr.items():
            width = T + 1 if key == "state" else T
            sample = next((r[0] for r in rows if r), np.zeros(0))
            arr = np.full((E, width, *np.shape(sample)), nan)
            for k, r in enumerate(rows):
                if r:
                    arr[k, : len(r)] = np.stack(r)
            traces[key] = arr
    last = int(lengths.max())
    return EvalResult(
        task=task.name,
        attack=attack.config(),
        seed=int(seed),
        returns=returns,
        lengths=lengths,
        norms={k: v[:, :last] for k, v in norms.items()},
        agent_norms={k: v[:, :last] for k, v in agent_norms.items()},
        budget_violation=budget_violation[:, :last],
        box_violation=box_violation[:, :last],
        objective=objective[:, :last],
        solver_stats={k: v[:, :last] for k, v in solver_stats.items()},
        traces=None if traces is None else {k: v[:, : last + (1 if k == "state" else 0)] for k, v in traces.items()},
    )
