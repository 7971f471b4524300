"""An attack inside a user's own PettingZoo loop: :class:`AttackWrapper`.

``AttackWrapper(env, attack)`` wraps a PettingZoo ``ParallelEnv`` of the attack's task. After every
``reset`` and ``step`` it stacks the agents' observations into ``o`` ``(1, D)`` (the task's agent
order), reads the global state ``s = env.state()``, asks the attack for ``dx``, and returns the
observations the agents should act on, ``o'_i = o_i + dx_i`` for the victims and ``o_j`` bitwise
for the others: the same validation, perturbation and measurement as the evaluator
(:mod:`cmba_opt.evaluation.perturbation`), so a loop through the wrapper and :func:`evaluate` of
the same cell give the same returns. Once an episode has ended (any termination or truncation)
the attack is not asked again until the next ``reset``, as in the evaluator.

On a ``ParallelEnv`` that is not a MaMuJoCo task, build the attack on
``cmba_opt.tasks.spec_of_parallel_env(env)`` (agents, widths and the observation box from its
spaces): the noise attacks run there, and cMBA says what it needs (a global state with its map to
the observations, and a dynamics model).

Every agent's ``infos[agent]["attack"]`` holds the step's record: the agent's own ``dx`` and
whether it was a victim, the norms of the whole perturbation (``l1``, ``l2``, ``linf``) and of
each agent's block (``agent_l1``, ...), ``budget_violation`` and ``box_violation``, the attack's
``objective`` (``None`` when it has none) and its solver statistics.

A recurrent team (:mod:`cmba_opt.agents.team`): the wrapper carries the team's memory as the
evaluator does, ``h_0 = team.initial_memory(1)`` at ``reset`` and ``h_{t+1} = pi(o'_t, h_t)[1]``
on the observations it returns, and gives the attack each step's ``h_t``; so the loop's policy must
be that team, acting on what the wrapper returns (``team`` defaults to the attack's own).

Seeding: ``seed`` seeds the attack's generator as the evaluator does for a cell seeded ``seed``
(:func:`~cmba_opt.evaluation.evaluator.attack_generator`), and every ``reset`` starts the attack
afresh (:meth:`Attack.reset` for a batch of one episode) on the same generator; the environment's
reset seed is the caller's. So one episode through a new wrapper with ``seed = k``, its
environment reset with ``episode_seeds(k, 1)[0]``, is the cell ``evaluate(task, team, attack,
episodes=1, seed=k)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper

from cmba_opt.attacks.base import Attack
from cmba_opt.errors import CmbaError
from cmba_opt.evaluation.evaluator import attack_generator
from cmba_opt.evaluation.perturbation import apply_perturbation, measure_perturbation


def attack_team(attack: Attack):
    """The team an attack solves through (a timed attack's base attack's), or None (the noise attacks)."""
    while attack is not None:
        if getattr(attack, "team", None) is not None:
            return attack.team
        attack = getattr(attack, "base", None)
    return None


class AttackWrapper(BaseParallelWrapper):
    """See module docstring."""

    def __init__(self, env, attack: Attack, *, seed: int = 0, team=None) -> None:
        super().__init__(env)
        task = attack.task
        agents = tuple(getattr(env, "possible_agents", ()))
        if agents != task.agents:
            raise CmbaError(f"the environment's agents {list(agents)} are not those of {task.name} "
                            f"{list(task.agents)}: build the attack for this environment's task")  # fmt: skip
        for a, d in zip(task.agents, task.obs_dims):
            shape = getattr(env.observation_space(a), "shape", None)
            if shape != (d,):
                raise CmbaError(f"agent {a} observes {shape} in this environment but {(d,)} in {task.name} "
                                f"(agent_obsk {task.agent_obsk}): build the task with the environment's agent_obsk")  # fmt: skip
        self.attack, self.task = attack, task
        self.rng = attack_generator(seed)
        self._low, self._high = task.obs_bounds()
        self._t, self._done = 0, False
        team = team if team is not None else attack_team(attack)
        self.team = team if getattr(team, "recurrent", False) else None
        self._memory: np.ndarray | None = None

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        self.attack.reset(1, self.rng)  # the start of a batch of one episode, as the evaluator's cells
        self._t, self._done = 0, False
        if self.team is not None:
            self._memory = self.team.initial_memory(1).cpu().numpy()
        return self._attacked(obs, infos)

    def step(self, actions):
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        self._t += 1
        if any(terms.values()) or any(truncs.values()):
            self._done = True
            return obs, rewards, terms, truncs, infos
        obs, infos = self._attacked(obs, infos)
        return obs, rewards, terms, truncs, infos

    def _state(self) -> np.ndarray:
        """``(1, S)``: the global state, or ``(1, 0)`` for an environment without one (noise attacks)."""
        if self.task.state_dim == 0:
            return np.zeros((1, 0))
        return np.asarray(self.env.state(), dtype=np.float64)[None]

    def _attacked(self, obs: dict, infos: dict) -> tuple[dict, dict]:
        task = self.task
        o = np.concatenate([np.asarray(obs[a], dtype=np.float64) for a in task.agents])[None]
        state = self._state()
        if not (np.all(np.isfinite(o)) and np.all(np.isfinite(state))):
            raise CmbaError(f"{task.name}, step {self._t}: the environment returned a non-finite observation or "
                            "state; the step cannot be attacked")  # fmt: skip
        memory = {} if self.team is None else {"memory": self._memory.copy()}
        step = self.attack.perturb(o, state, self.rng, episodes=np.array([0]), **memory)
        dx, o_in = apply_perturbation(self.attack, step, o, self._t)
        if self.team is not None:  # the agents act on o_in: their memory moves with it
            self._memory = self.team.next_memory(o_in.astype(np.float32), self._memory)
        m = measure_perturbation(self.attack, dx, o, o_in, self._low, self._high)
        shared = {k: float(v[0]) if v.ndim == 1 else v[0].copy() for k, v in m.items()}
        shared["objective"] = None if step.objective is None else float(np.asarray(step.objective).reshape(-1)[0])
        shared["stats"] = {k: float(np.asarray(v).reshape(-1)[0]) for k, v in step.stats.items()}
        out_obs, out_infos = {}, {}
        for i, (a, sl) in enumerate(zip(task.agents, task.obs_slices)):
            out_obs[a] = o_in[0, sl]
            info = dict(infos.get(a, {}))
            info["attack"] = {**shared, "dx": dx[0, sl].copy(), "victim": bool(np.asarray(step.victims)[0, i])}
            out_infos[a] = info
        return out_obs, out_infos
