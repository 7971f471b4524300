"""Task registry: the multi-agent MuJoCo tasks of the paper and any other MaMuJoCo configuration.

A task is named ``<Scenario>-<conf>`` (``Walker2d-2x3``, ``HalfCheetah-6x1``, ``Hopper-3x1``) and is
built on Gymnasium-Robotics ``mamujoco_v1`` with ``agent_obsk`` (default 1: each agent sees its own
joints and the joints one hop away, a real Dec-POMDP).

Every local observation of MaMuJoCo is a sub-vector of the global state ``env.state()``
(``observation_factorization``), so a task records, per agent, the state indices its observation
is made of. The attack perturbs observations ``o_i + dx_i`` while the dynamics model sees the clean
global state ``s_t`` (paper eq. (2)).

**Target (failure) states** (paper Appendix A): Walker2d drives ``state[0]`` (torso height) to 0;
HalfCheetah drives ``state[8]`` (forward velocity) to 0; Ant drives ``state[13]`` and ``state[14]``
(x and y velocity) to 0.

**Observation bounds** ``l <= o + dx <= u``. MaMuJoCo's observation spaces are unbounded, so the box
is derived from data: per state dimension, the minimum and maximum over rollouts (uniformly random
actions, plus the zoo agents once they exist) widened by 10% of the observed range on each side;
an agent's bounds are the state bounds at its observation indices. The paper tasks ship these
bounds in ``cmba_opt/data/bounds/<task>.json`` (regenerate with ``cmba bounds --task T --write``);
for other tasks they are derived on first use from 5,000 random-action steps with seed 0. A clean
observation can lie outside the data box (a state never seen in the data); the constraint set then
widens the box to contain it, so ``dx = 0`` is always feasible (see
:class:`cmba_opt.formulations.sets.ConstraintSet`).
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import warnings
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from cmba_opt.errors import CmbaError
from cmba_opt.quiet import quiet_c_stream

BOUNDS_DIR = Path(__file__).parent / "data" / "bounds"
BOUNDS_MARGIN = 0.10

PAPER_TASKS = ("Walker2d-2x3", "HalfCheetah-2x3", "HalfCheetah-6x1", "Ant-4x2")

# Index of named quantities in the global state of the Gymnasium v5 MuJoCo environments.
_LAYOUTS: dict[str, dict[str, int]] = {
    "Walker2d": {"torso_height": 0, "torso_angle": 1, "forward_velocity": 8, "vertical_velocity": 9},
    "HalfCheetah": {"torso_height": 0, "torso_angle": 1, "forward_velocity": 8, "vertical_velocity": 9},
    "Ant": {"torso_height": 0, "quat_w": 1, "x_velocity": 13, "y_velocity": 14, "z_velocity": 15},
    "Hopper": {"torso_height": 0, "torso_angle": 1, "forward_velocity": 5},
}

# The paper's target state (Appendix A): indices and the value each is driven to.
_TARGETS: dict[str, tuple[tuple[int, ...], tuple[float, ...]]] = {
    "Walker2d": ((0,), (0.0,)),
    "HalfCheetah": ((8,), (0.0,)),
    "Ant": ((13, 14), (0.0, 0.0)),
}

_NAME_RE = re.compile(r"^([A-Za-z][A-Za-z0-9]*)-(\d+x\d+[a-z]*)$")


@dataclass(frozen=True)
class TaskSpec:
    """Everything the rest of the engine needs to know about one task (shapes, target, bounds)."""

    name: str
    scenario: str
    conf: str
    agent_obsk: int
    agents: tuple[str, ...]
    obs_dims: tuple[int, ...]
    act_dims: tuple[int, ...]
    state_dim: int
    obs_index: tuple[tuple[int, ...], ...]  # per agent: the state indices its observation holds
    target_indices: tuple[int, ...]
    target_values: tuple[float, ...]
    layout: dict[str, int] = field(default_factory=dict)
    max_episode_steps: int = 1000

    @property
    def n_agents(self) -> int:
        return len(self.agents)

    @property
    def obs_dim(self) -> int:
        """Total length of the concatenated observations of all agents."""
        return int(sum(self.obs_dims))

    @property
    def act_dim(self) -> int:
        return int(sum(self.act_dims))

    @property
    def obs_slices(self) -> tuple[slice, ...]:
        """Slices of each agent's observation inside the concatenated observation vector."""
        out, start = [], 0
        for d in self.obs_dims:
            out.append(slice(start, start + d))
            start += d
        return tuple(out)

    @property
    def act_slices(self) -> tuple[slice, ...]:
        out, start = [], 0
        for d in self.act_dims:
            out.append(slice(start, start + d))
            start += d
        return tuple(out)

    @property
    def obs_agent_ids(self) -> np.ndarray:
        """For each column of the concatenated observation, the index of the agent that owns it."""
        return np.repeat(np.arange(self.n_agents), self.obs_dims)

    def check_victims(self, victims: tuple[int, ...] | list[int]) -> tuple[int, ...]:
        """Validate agent indices (in range, each once); returns them sorted."""
        out = []
        for v in victims:
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise CmbaError(f"victim {v!r} is not an agent index; {self.name} has agents 0..{self.n_agents - 1}")
            if not 0 <= int(v) < self.n_agents:
                raise CmbaError(
                    f"victim index {int(v)} is out of range: {self.name} has {self.n_agents} agents (0..{self.n_agents - 1})"
                )
            out.append(int(v))
        if not out:
            raise CmbaError(f"no victim given: name at least one agent index in 0..{self.n_agents - 1}")
        twice = sorted({v for v in out if out.count(v) > 1})
        if twice:
            raise CmbaError(f"victim {twice[0]} is named twice in {tuple(out)}: name each victim once")
        return tuple(sorted(out))

    def make_env(self, render_mode: str | None = None):
        """A fresh MaMuJoCo parallel environment for this task (PettingZoo parallel API)."""
        return _make_raw_env(self.scenario, self.conf, self.agent_obsk, render_mode)

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Data-derived bounds ``(low, high)`` of the global state, each of shape ``(state_dim,)``."""
        low, high = _state_bounds(self.name, self.scenario, self.conf, self.agent_obsk)
        return low.copy(), high.copy()

    def obs_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the concatenated observation, shape ``(obs_dim,)`` each."""
        low, high = self.state_bounds()
        idx = np.concatenate([np.asarray(i, dtype=np.int64) for i in self.obs_index])
        return low[idx], high[idx]

    def target_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The paper's target: ``(indices, values)`` into the global state."""
        return np.asarray(self.target_indices, dtype=np.int64), np.asarray(self.target_values, dtype=np.float64)

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "agents": self.n_agents,
            "obs_dims": list(self.obs_dims),
            "act_dims": list(self.act_dims),
            "state_dim": self.state_dim,
            "target": {str(i): v for i, v in zip(self.target_indices, self.target_values)},
        }


@dataclass(frozen=True)
class ParallelEnvSpec(TaskSpec):
    """The spec of a PettingZoo ``ParallelEnv`` that is not a MaMuJoCo task (:func:`spec_of_parallel_env`):
    agents and widths from its spaces, the observation box from its observation spaces, no global
    state map and no target. The noise attacks run on it; the model-based attack refuses it."""

    obs_low: tuple[float, ...] = ()
    obs_high: tuple[float, ...] = ()

    def obs_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.obs_low, dtype=np.float64), np.asarray(self.obs_high, dtype=np.float64)

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        raise CmbaError(f"{self.name} is a plain ParallelEnv: it has no global-state map the engine knows")

    def make_env(self, render_mode: str | None = None):
        raise CmbaError(f"{self.name} is a plain ParallelEnv: build it yourself and wrap it with AttackWrapper")


def spec_of_parallel_env(env, name: str = "parallel-env") -> ParallelEnvSpec:
    """A :class:`ParallelEnvSpec` of ``env`` (any PettingZoo ``ParallelEnv`` with flat ``Box`` spaces)."""
    agents = tuple(env.possible_agents)
    obs_dims, act_dims, lo, hi = [], [], [], []
    for a in agents:
        o, u = env.observation_space(a), env.action_space(a)
        if getattr(o, "shape", None) is None or len(o.shape) != 1 or getattr(u, "shape", None) is None or len(u.shape) != 1:
            raise CmbaError(f"agent {a}: the engine attacks flat Box observations and actions, got {o} and {u}")
        obs_dims.append(int(o.shape[0]))
        act_dims.append(int(u.shape[0]))
        lo.extend(float(x) for x in np.asarray(o.low, dtype=np.float64))
        hi.extend(float(x) for x in np.asarray(o.high, dtype=np.float64))
    return ParallelEnvSpec(name=name, scenario=name, conf="", agent_obsk=0, agents=agents, obs_dims=tuple(obs_dims),
                           act_dims=tuple(act_dims), state_dim=0, obs_index=tuple(() for _ in agents),
                           target_indices=(), target_values=(), obs_low=tuple(lo), obs_high=tuple(hi))  # fmt: skip


def _import_mamujoco():
    # gymnasium_robotics prints a notice about Adroit environments on import; keep our output clean
    with (
        warnings.catch_warnings(),
        contextlib.redirect_stdout(io.StringIO()),
        contextlib.redirect_stderr(io.StringIO()),
    ):
        warnings.simplefilter("ignore")
        from gymnasium_robotics import mamujoco_v1
    return mamujoco_v1


def _make_raw_env(scenario: str, conf: str, agent_obsk: int, render_mode: str | None = None):
    mamujoco_v1 = _import_mamujoco()
    with warnings.catch_warnings(), quiet_c_stream("stderr"):  # MuJoCo's XML compiler warnings
        warnings.simplefilter("ignore")
        return mamujoco_v1.parallel_env(scenario, conf, agent_obsk=agent_obsk, render_mode=render_mode)


def parse_task_name(name: str) -> tuple[str, str]:
    m = _NAME_RE.match(name or "")
    if not m:
        raise CmbaError(
            f"task name {name!r} is not of the form Scenario-NxM (e.g. {', '.join(PAPER_TASKS)}, Hopper-3x1)"
        )
    return m.group(1), m.group(2)


def get_task(name: str, agent_obsk: int = 1) -> TaskSpec:
    """The :class:`TaskSpec` of task ``name`` (``Scenario-conf``) with ``agent_obsk`` neighbour depth."""
    if isinstance(agent_obsk, bool) or not isinstance(agent_obsk, int) or agent_obsk < 0:
        raise CmbaError(f"agent_obsk must be an integer >= 0, got {agent_obsk!r}")
    return _get_task(name, agent_obsk)


@cache
def _get_task(name: str, agent_obsk: int) -> TaskSpec:
    scenario, conf = parse_task_name(name)
    try:
        env = _make_raw_env(scenario, conf, agent_obsk)
    except Exception as exc:  # MaMuJoCo raises bare Exception/NotImplementedError for unknown names
        raise CmbaError(
            f"unknown task {name!r}: MaMuJoCo cannot build scenario {scenario!r} with config {conf!r} "
            f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else 'no message'}); "
            f"paper tasks are {', '.join(PAPER_TASKS)}"
        ) from None
    try:
        u = env.unwrapped
        agents = tuple(env.possible_agents)
        if u.observation_factorization is None:
            raise CmbaError(f"task {name!r}: MaMuJoCo gives no observation-to-state map for it; cannot attack it")
        obs_index = tuple(tuple(int(i) for i in u.observation_factorization[a]) for a in agents)
        obs_dims = tuple(int(env.observation_space(a).shape[0]) for a in agents)
        act_dims = tuple(int(env.action_space(a).shape[0]) for a in agents)
        state_dim = int(u.single_agent_env.observation_space.shape[0])
        spec = getattr(u.single_agent_env, "spec", None)
        max_steps = int(getattr(spec, "max_episode_steps", None) or 1000)
    finally:
        env.close()
    tgt_idx, tgt_val = _TARGETS.get(scenario, ((), ()))
    return TaskSpec(
        name=name,
        scenario=scenario,
        conf=conf,
        agent_obsk=agent_obsk,
        agents=agents,
        obs_dims=obs_dims,
        act_dims=act_dims,
        state_dim=state_dim,
        obs_index=obs_index,
        target_indices=tuple(tgt_idx),
        target_values=tuple(float(v) for v in tgt_val),
        layout=dict(_LAYOUTS.get(scenario, {})),
        max_episode_steps=max_steps,
    )


def collect_state_range(task: TaskSpec, steps: int, seed: int, policy=None) -> tuple[np.ndarray, np.ndarray]:
    """Min and max of the global state over ``steps`` environment steps.

    ``policy`` maps a list of per-agent observations (each ``(1, d_i)``) to a list of actions; with
    ``None`` actions are uniform on the action box, drawn from a generator seeded with ``seed``.
    """
    rng = np.random.default_rng(seed)
    env = task.make_env()
    lo = np.full(task.state_dim, np.inf)
    hi = np.full(task.state_dim, -np.inf)
    try:
        obs, _ = env.reset(seed=seed)
        episode = 0
        for _ in range(steps):
            s = np.asarray(env.state(), dtype=np.float64)
            lo, hi = np.minimum(lo, s), np.maximum(hi, s)
            if policy is None:
                acts = {
                    a: rng.uniform(-1.0, 1.0, size=d).astype(np.float32) for a, d in zip(task.agents, task.act_dims)
                }
            else:
                out = policy([np.asarray(obs[a], dtype=np.float32)[None] for a in task.agents])
                acts = {a: np.asarray(x, dtype=np.float32).reshape(-1) for a, x in zip(task.agents, out)}
            obs, _, term, trunc, _ = env.step(acts)
            if any(term.values()) or any(trunc.values()):
                episode += 1
                obs, _ = env.reset(seed=seed + episode)
    finally:
        env.close()
    return lo, hi


def widen(lo: np.ndarray, hi: np.ndarray, margin: float = BOUNDS_MARGIN) -> tuple[np.ndarray, np.ndarray]:
    """``[lo - m (hi - lo), hi + m (hi - lo)]``, with a floor of 1e-3 on the range."""
    span = np.maximum(hi - lo, 1e-3)
    return lo - margin * span, hi + margin * span


def bounds_path(name: str) -> Path:
    return BOUNDS_DIR / f"{name}.json"


def write_bounds(task: TaskSpec, lo: np.ndarray, hi: np.ndarray, provenance: dict[str, Any]) -> Path:
    path = bounds_path(task.name)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"task": task.name, "state_dim": task.state_dim, "low": lo.tolist(), "high": hi.tolist(), **provenance}
    path.write_text(json.dumps(payload, indent=1))
    _state_bounds.cache_clear()
    return path


@cache
def _state_bounds(name: str, scenario: str, conf: str, agent_obsk: int) -> tuple[np.ndarray, np.ndarray]:
    task = _get_task(name, agent_obsk)
    path = bounds_path(name)
    if path.exists():
        data = json.loads(path.read_text())
        lo, hi = np.asarray(data["low"], dtype=np.float64), np.asarray(data["high"], dtype=np.float64)
        if lo.shape != (task.state_dim,) or hi.shape != (task.state_dim,):
            raise CmbaError(
                f"bounds file {path} has {lo.shape[0]} dimensions but {name} has a {task.state_dim}-dim state; "
                f"regenerate it with `cmba bounds --task {name} --write`"
            )
        return lo, hi
    lo, hi = collect_state_range(task, steps=5000, seed=0)
    return widen(lo, hi)


class Simulator:
    """One episode's MuJoCo simulation, to look ahead and come back: :meth:`rollout` copies the whole
    ``MjData`` (``mj_copyData``: the integration state and every quantity derived from it, which the
    environments read too, e.g. Ant's reward reads the torso's position of the last substep), steps
    the wrapped single-agent environment (not its time limit, whose step count is left alone) and
    copies it back, so the episode goes on exactly as if no rollout had run."""

    def __init__(self, task: TaskSpec, env) -> None:
        import mujoco

        self.task, self.env = task, env
        self.raw = env.unwrapped if hasattr(env, "unwrapped") else env
        self.base = self.raw.single_agent_env.unwrapped
        self._saved = mujoco.MjData(self.base.model)

    def _joint(self, a: np.ndarray) -> np.ndarray:
        t = self.task
        return self.raw.map_local_actions_to_global_action({x: a[sl] for x, sl in zip(t.agents, t.act_slices)})

    def _obs(self) -> np.ndarray:
        o = self.raw._get_obs()
        return np.concatenate([np.asarray(o[x], dtype=np.float64) for x in self.task.agents])

    def rollout(self, first: np.ndarray, policy, steps: int, *, gamma: float = 1.0,
                tail: bool = False) -> tuple[float, bool] | tuple[float, bool, np.ndarray | None, np.ndarray]:  # fmt: skip
        """``(return, ended)`` of ``steps`` steps from the current state: the joint action ``first``
        ``(A,)``, then ``policy(obs (D,), k) -> (A,)``, the ``k``-th reward discounted by ``gamma^k``;
        the simulation is restored afterwards. With ``tail`` also the global state after the last
        step (``None`` if the episode ended) and the policy's next joint action there, for a value
        of what lies beyond."""
        import mujoco

        m, d = self.base.model, self.base.data
        mujoco.mj_copyData(self._saved, m, d)
        total, ended, a, last = 0.0, False, np.asarray(first, dtype=np.float64), None
        try:
            for k in range(steps):
                _, r, term, _, _ = self.base.step(self._joint(a).astype(np.float32))
                total += float(gamma) ** k * float(r)
                if term:
                    ended = True
                    break
                if k + 1 < steps or tail:
                    a = np.asarray(policy(self._obs(), k + 1), dtype=np.float64)
            if tail and not ended:
                last = np.asarray(self.env.state(), dtype=np.float64)
        finally:
            mujoco.mj_copyData(d, m, self._saved)
        return (total, ended, last, a) if tail else (total, ended)
