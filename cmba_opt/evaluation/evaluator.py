"""The one MuJoCo evaluator: every reward the project reports comes from :func:`evaluate`.

Episodes run batched in lockstep: ``episodes`` environments advance together, finished ones are
masked out, and the attack gets one batch of the active episodes per timestep. At each step

    o'_i = o_i + dx_i  for victims i,     o'_j = o_j (bitwise) for every other agent j,
    a = (pi_1(o'_1), ..., pi_n(o'_n)),    env.step(a),

and the evaluator itself measures the perturbation it applied (l1, l2, linf over all victims and per
agent), the excess over the attack's budget ``eps`` in its norm, and the excess over the
observation box, so no attack grades its own feasibility. Both steps are
:mod:`cmba_opt.evaluation.perturbation`, which the PettingZoo wrapper runs too.

A recurrent team (:mod:`cmba_opt.agents.team`) acts with its memory, ``(a, h_{t+1}) = pi(o', h_t)``
from ``h_0 = team.initial_memory``, carried per episode here; the attack gets each step's ``h_t`` of
its rows (``perturb(..., memory=h_t)``) as given data of its problem. A stochastic team in ``mode
= "sample"`` draws its action noise from the episode's own generator (:func:`team_generator`).

Seeding: episode ``k`` resets its environment with the k-th integer of
``SeedSequence(seed).generate_state(episodes)``, the attack's generator is
``default_rng([seed, 1])`` and episode ``k``'s action noise (a sampling team) ``default_rng([seed,
2, k])``; the same seed gives the same result bit for bit on the same machine.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from cmba_opt.attacks.base import Attack, AttackStep
from cmba_opt.attacks.noise import NoAttack
from cmba_opt.errors import CmbaError
from cmba_opt.evaluation.perturbation import NORMS, AttackContractError, apply_perturbation, measure_perturbation
from cmba_opt.tasks import TaskSpec

__all__ = ["AttackContractError", "EvalResult", "attack_generator", "episode_seeds", "evaluate", "evaluate_many",
           "team_generator"]


@dataclass
class EvalResult:
    """Per-episode returns/lengths and per-step measurements, padded with NaN after an episode ends.

    ``norms[k]`` for k in l1, l2, linf is ``(E, T)`` (all victims together) and ``agent_norms[k]`` is
    ``(E, T, n)``; ``budget_violation`` and ``box_violation`` are ``(E, T)``; ``objective`` and each
    entry of ``solver_stats`` are ``(E, T)`` (NaN where the attack reports nothing). ``traces``
    (when recorded) holds ``state`` ``(E, T+1, S)``, ``obs`` and ``dx`` ``(E, T, D)``, ``action``
    ``(E, T, A)`` and ``reward`` ``(E, T)`` (a recurrent team's also ``memory`` ``(E, T, H)``, the
    memory ``h_{t+1}`` it carries out of step ``t``).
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
    frames: dict[int, np.ndarray] = field(default_factory=dict)  # timestep -> RGB image of episode 0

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


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """The reset seed of each of ``episodes`` episodes of a cell seeded ``seed``."""
    return np.random.SeedSequence(seed).generate_state(episodes).tolist()


def attack_generator(seed: int) -> np.random.Generator:
    """The attack's random generator of a cell seeded ``seed``."""
    return np.random.default_rng([seed, 1])


def team_generator(seed: int, episode: int) -> np.random.Generator:
    """The action noise generator of episode ``episode`` of a cell seeded ``seed`` (a sampling team)."""
    return np.random.default_rng([seed, 2, episode])


def samples_actions(agents) -> bool:
    """Whether ``agents`` act by seeded samples (a stochastic team in ``mode = "sample"``)."""
    return bool(getattr(agents, "stochastic", False)) and getattr(agents, "mode", "mean") == "sample"


def _check_common(task: TaskSpec, agents, episodes, seed) -> None:
    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise CmbaError(f"episodes must be a positive integer, got {episodes!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise CmbaError(f"seed must be an integer >= 0, got {seed!r}")
    agent_task = getattr(agents, "task", None)
    if agent_task is not None and (agent_task.name, agent_task.agent_obsk) != (task.name, task.agent_obsk):
        raise CmbaError(f"the agents were made for {agent_task.name} (obsk {agent_task.agent_obsk}), not {task.name}")


def _look_at_torso(env) -> None:
    """Centre the offscreen (free) camera on the robot's torso, body 1, so it stays in the frame."""
    inner = getattr(getattr(env, "single_agent_env", env), "unwrapped", None)
    renderer = getattr(inner, "mujoco_renderer", None)
    if renderer is None:
        return
    renderer._get_viewer("rgb_array").cam.lookat[:] = inner.data.xpos[1]


class _Cell:
    """The state of one cell (one attack, ``E`` episodes, one seed) while the cells run in lockstep."""

    def __init__(self, task: TaskSpec, attack: Attack, E: int, seed: int, T: int, record: bool, render=(),
                 agents=None) -> None:  # fmt: skip
        n, nan = task.n_agents, math.nan
        self.render_at = frozenset(int(t) for t in render)
        self.frames: dict[int, np.ndarray] = {}
        self.task, self.attack, self.E, self.seed, self.record = task, attack, E, int(seed), record
        self.env_seeds = episode_seeds(seed, E)
        self.rng = attack_generator(seed)
        self.returns = np.zeros(E)
        self.lengths = np.zeros(E, dtype=np.int64)
        self.norms = {k: np.full((E, T), nan) for k in NORMS}
        self.agent_norms = {k: np.full((E, T, n), nan) for k in NORMS}
        self.budget_violation = np.full((E, T), nan)
        self.box_violation = np.full((E, T), nan)
        self.objective = np.full((E, T), nan)
        self.solver_stats: dict[str, np.ndarray] = {}
        recurrent = bool(getattr(agents, "recurrent", False))
        self.tr: dict[str, list[list[np.ndarray]]] = {
            k: [[] for _ in range(E)] for k in ("state", "obs", "dx", "action", "reward") + (("memory",) * recurrent)
        }
        self.envs: list = []
        self.obs = np.zeros((E, task.obs_dim))
        self.state = np.zeros((E, task.state_dim))
        self.active = np.ones(E, dtype=bool)
        self.agents = agents
        self.recurrent = bool(getattr(agents, "recurrent", False))
        self.memory = agents.initial_memory(E).cpu().numpy() if self.recurrent else None  # (E, sum h_i)
        self.noise = [team_generator(self.seed, k) for k in range(E)] if samples_actions(agents) else None

    def start(self) -> None:
        self.envs = [self.task.make_env("rgb_array" if self.render_at and k == 0 else None) for k in range(self.E)]
        for k, env in enumerate(self.envs):
            o, _ = env.reset(seed=int(self.env_seeds[k]))
            self._take(k, 0, o)
        self.attack.reset(self.E, self.rng)
        if getattr(self.attack, "uses_simulators", False):  # the simulator yardstick: its episodes' own MuJoCo states
            from cmba_opt.tasks import Simulator

            self.attack.bind_simulators([Simulator(self.task, env) for env in self.envs])

    def _take(self, k: int, t: int, o) -> None:
        """Read episode ``k``'s observation and state after step ``t``; a non-finite value (the
        simulation diverged, or a broken environment) is an error that names the episode and step,
        before any attack sees it."""
        obs, state = _stack_obs(self.task, o), np.asarray(self.envs[k].state(), dtype=np.float64)
        for what, x in (("observation", obs), ("global state", state)):
            bad = np.flatnonzero(~np.isfinite(x))
            if bad.size:
                raise CmbaError(f"{self.task.name}, episode {k} (env seed {self.env_seeds[k]}), step {t}: the environment "
                                f"returned a non-finite {what} ({x[bad[0]]} at index {int(bad[0])}); the episode cannot "
                                "be attacked or scored: check the environment (or its MuJoCo model) for divergence")  # fmt: skip
        self.obs[k], self.state[k] = obs, state

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def check(self, step: AttackStep, t: int, obs_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Validate the attack's answer; returns ``(dx, obs_in)`` with ``obs_in`` what the agents see."""
        return apply_perturbation(self.attack, step, obs_b, t)

    def measure(self, idx, t, dx, obs_b, obs_in, step: AttackStep, obs_low, obs_high) -> None:
        """Every norm, the budget excess and the box excess, measured here (never by the attack)."""
        m = measure_perturbation(self.attack, dx, obs_b, obs_in, obs_low, obs_high)
        for key in NORMS:
            self.norms[key][idx, t] = m[key]
            self.agent_norms[key][idx, t] = m[f"agent_{key}"]
        self.budget_violation[idx, t] = m["budget_violation"]
        self.box_violation[idx, t] = m["box_violation"]
        if step.objective is not None:
            self.objective[idx, t] = np.asarray(step.objective, dtype=np.float64).reshape(-1)
        for key, val in step.stats.items():
            if key not in self.solver_stats:
                self.solver_stats[key] = np.full_like(self.objective, math.nan)
            self.solver_stats[key][idx, t] = np.asarray(val, dtype=np.float64).reshape(-1)

    def act(self, idx: np.ndarray, obs_in: np.ndarray) -> np.ndarray:
        """The agents' joint actions ``(B, A)`` on what they observe, ``obs_in`` of episodes ``idx``:
        a recurrent team's memory of those episodes moves on, a sampling team draws each episode's noise."""
        agents, o = self.agents, obs_in.astype(np.float32)
        if not self.recurrent and self.noise is None:
            return np.asarray(agents.act_numpy(o), dtype=np.float64)
        noise = None if self.noise is None else np.stack([self.noise[k].standard_normal(self.task.act_dim) for k in idx])
        actions, memory = agents.step_numpy(o, None if self.memory is None else self.memory[idx], noise=noise)
        if self.recurrent:
            self.memory[idx] = memory
        return np.asarray(actions, dtype=np.float64)

    def advance(self, idx, obs_b, dx, actions, t: int) -> None:
        task, tr = self.task, self.tr
        if t in self.render_at and self.active[0]:
            _look_at_torso(self.envs[0])
            self.frames[t] = np.asarray(self.envs[0].render())
        for j, k in enumerate(idx):
            acts = {a: actions[j, sl].astype(np.float32) for a, sl in zip(task.agents, task.act_slices)}
            o, r, term, trunc, _ = self.envs[k].step(acts)
            reward = float(r[task.agents[0]])
            self.returns[k] += reward
            self.lengths[k] += 1
            if self.record:
                tr["state"][k].append(self.state[k].copy())
                tr["obs"][k].append(obs_b[j])
                tr["dx"][k].append(dx[j])
                tr["action"][k].append(actions[j])
                tr["reward"][k].append(np.asarray(reward))
                if self.recurrent:  # the memory the team carries into step t + 1
                    tr["memory"][k].append(self.memory[k].copy())
            self._take(k, t + 1, o)
            if any(term.values()) or any(trunc.values()):
                self.active[k] = False
                if self.record:
                    tr["state"][k].append(self.state[k].copy())

    def result(self, T: int) -> EvalResult:
        E, nan = self.E, math.nan
        traces = None
        if self.record:
            for k in range(E):
                if self.active[k]:  # ran to max_steps: close the state trace
                    self.tr["state"][k].append(self.state[k].copy())
            traces = {}
            for key, rows in self.tr.items():
                width = T + 1 if key == "state" else T
                sample = next((r[0] for r in rows if r), np.zeros(0))
                arr = np.full((E, width, *np.shape(sample)), nan)
                for k, r in enumerate(rows):
                    if r:
                        arr[k, : len(r)] = np.stack(r)
                traces[key] = arr
        last = int(self.lengths.max())
        return EvalResult(
            task=self.task.name,
            attack=self.attack.config(),
            seed=self.seed,
            returns=self.returns,
            lengths=self.lengths,
            norms={k: v[:, :last] for k, v in self.norms.items()},
            agent_norms={k: v[:, :last] for k, v in self.agent_norms.items()},
            budget_violation=self.budget_violation[:, :last],
            box_violation=self.box_violation[:, :last],
            objective=self.objective[:, :last],
            solver_stats={k: v[:, :last] for k, v in self.solver_stats.items()},
            traces=None if traces is None else {k: v[:, : last + (1 if k == "state" else 0)] for k, v in traces.items()},
            frames=dict(self.frames),
        )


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
    render: tuple[int, ...] = (),
) -> EvalResult:
    """Run ``episodes`` batched episodes of ``agents`` under ``attack`` (see module docstring).

    ``agents`` is a :class:`cmba_opt.agents.Team` (anything with ``act_numpy(obs (B, D)) -> (B, A)``
    and ``task``; a recurrent or sampling team also ``initial_memory`` and ``step_numpy``). ``render``: timesteps at which episode 0 is drawn offscreen (``frames``; needs a
    MuJoCo GL backend, e.g. ``MUJOCO_GL=egl``). Returns an :class:`EvalResult`.
    """
    return evaluate_many(task, agents, [attack], episodes=episodes, seeds=seed, max_steps=max_steps,
                         record=record, progress=progress, render=render)[0]  # fmt: skip


def evaluate_many(
    task: TaskSpec,
    agents,
    attacks: list[Attack | None],
    *,
    episodes: int | list[int] = 16,
    seeds: int | list[int] = 0,
    max_steps: int | None = None,
    record: bool = False,
    progress: bool = False,
    render: tuple[int, ...] = (),
) -> list[EvalResult]:
    """Several cells (one attack each, with its own episodes and seed) in lockstep; one result per cell.

    Every cell is seeded exactly as :func:`evaluate` seeds it alone (its own environments, its own
    attack generator), and all cells' active episodes are stepped together: the agents act on one
    batch of all cells' observations, and attacks that share :meth:`Attack.batch_key` solve their
    problems in one batch (:meth:`Attack.perturb_group`), so the matrix work of many small cells is
    done in large batches. A cell's returns equal those of :func:`evaluate` on that cell alone up to
    floating-point differences of batched matrix products (cMBA's solver rows are independent).
    """
    if not attacks:
        raise CmbaError("evaluate_many needs at least one attack")
    C = len(attacks)
    eps_list = list(episodes) if isinstance(episodes, (list, tuple)) else [episodes] * C
    seed_list = list(seeds) if isinstance(seeds, (list, tuple)) else [seeds] * C
    if len(eps_list) != C or len(seed_list) != C:
        raise CmbaError(f"{C} attacks need {C} episode counts and seeds, got {len(eps_list)} and {len(seed_list)}")
    attacks = [a if a is not None else NoAttack(task) for a in attacks]
    for a, e, sd in zip(attacks, eps_list, seed_list):
        _check_common(task, agents, e, sd)
        if a.task.name != task.name:
            raise CmbaError(f"the attack was built for {a.task.name}, not {task.name}")
    if len({id(a) for a in attacks}) != C:
        raise CmbaError("each cell needs its own attack object (attacks hold per-cell state)")
    T = int(max_steps if max_steps is not None else task.max_episode_steps)
    if T < 1:
        raise CmbaError(f"max_steps must be >= 1, got {max_steps!r}")
    obs_low, obs_high = task.obs_bounds()
    runs = [_Cell(task, a, int(e), int(sd), T, record, render, agents) for a, e, sd in zip(attacks, eps_list, seed_list)]
    recurrent = bool(getattr(agents, "recurrent", False))
    try:
        for r in runs:
            r.start()
        label = attacks[0].name if C == 1 else f"{C} cells"
        bar = tqdm(total=T, desc=f"{task.name} {label}", disable=not progress, leave=False, unit="step")
        for t in range(T):
            live = [(r, np.flatnonzero(r.active)) for r in runs]
            live = [(r, idx) for r, idx in live if idx.size]
            if not live:
                break
            inputs = [(r.obs[idx], r.state[idx]) for r, idx in live]
            steps: list[AttackStep | None] = [None] * len(live)
            groups: dict[Any, list[int]] = {}
            for j, (r, _) in enumerate(live):
                key = None if recurrent else r.attack.batch_key()  # a recurrent team's rows carry their memory
                groups.setdefault(key if key is not None else ("solo", j), []).append(j)
            for members in groups.values():
                first = live[members[0]][0].attack
                items = [(live[j][0].attack, inputs[j][0].copy(), inputs[j][1].copy(), live[j][0].rng, live[j][1])
                         for j in members]  # fmt: skip
                if len(members) > 1:
                    out = type(first).perturb_group(items)
                else:
                    r0, idx0 = live[members[0]]
                    memory = {"memory": r0.memory[idx0].copy()} if recurrent else {}
                    out = [first.perturb(items[0][1], items[0][2], items[0][3], episodes=items[0][4], **memory)]
                for j, st in zip(members, out):
                    steps[j] = st
            for j, (r, idx) in enumerate(live):
                dx, obs_in = r.check(steps[j], t, inputs[j][0])
                # the agents act per cell: a cell's actions never depend on which cells run beside it
                actions = r.act(idx, obs_in)
                r.measure(idx, t, dx, inputs[j][0], obs_in, steps[j], obs_low, obs_high)
                r.advance(idx, inputs[j][0], dx, actions, t)
            bar.update(1)
            bar.set_postfix(active=int(sum(r.active.sum() for r in runs)))
        bar.close()
    finally:
        for r in runs:
            r.close()
    return [r.result(T) for r in runs]
