"""cMBA, the model-based attack (paper Section 3), with every victim-selection strategy of Section 4.

At each timestep the attack builds the formulation of the current batch and hands it to a solver
backend by name (``pgd``, ``casadi``, ``miqp``):

- ``fixed``: Algorithm 1 on the given victim set, problem (1)/(2);
- ``random``: a victim set of size ``n_a`` drawn uniformly each step (per episode), then (1)/(2);
- ``greedy``: Algorithm 1 on every subset of size ``n_a``, keep the lowest objective (problem (5)
  solved by enumeration; with ``solver="pgd"`` all subsets run in one batch);
- ``learned``: Algorithm 3, problem (6)/(7), always with ``pgd``. ``theta`` of ``W(s; theta)``
  persists across the timesteps of an episode and is re-initialised for each new episode
  (``theta_persist="episode"``, the default); ``"step"`` re-initialises it every step and
  ``"run"`` keeps one ``theta`` per episode slot across all episodes of an evaluation;
- ``exact``: the MIQP checker's optimal set on the linearised problem (5), then problem (1) on that
  set with the chosen solver (``pgd`` by default).

(The paper's *best fixed* variant is a choice between fixed-set evaluations, made where episodes
are run: :func:`cmba_opt.experiments.variants.best_fixed`.)

A target horizon ``T > 1`` (``d_T = sum_{k=1..T} d(s_hat_{t+k}, s_target)``, see
:class:`~cmba_opt.formulations.problems.Target`) is solved with ``pgd`` or ``casadi``; the MIQP
checker and the ``exact`` selection built on it are one-step. The attack re-solves the T-step
problem at every step (receding horizon), and for ``T > 1`` it warm-starts each episode's solve
from that episode's answer ``dx_{t-1}`` of the previous step (``warm_start``; default: on iff
``T > 1``; an episode's first step, and every step after :meth:`reset`, has none and uses zeros):
for ``pgd`` it is one more start of ``initial`` ``(S + 1, B, D)`` (PGD keeps the best of all
starts, so the extra start can only lower the answer); for ``casadi`` it is ``x0`` of the rows where
``d_T(proj_C(dx_{t-1})) < d_T(0)`` (and a candidate answer there). Learned selection keeps its
``theta`` across steps instead and takes no warm start.
"""

from __future__ import annotations

import json
import time
from typing import Any, ClassVar

import numpy as np
import torch

from cmba_opt.agents.team import bind
from cmba_opt.attacks.base import Attack, AttackStep, solution_step
from cmba_opt.errors import CmbaError
from cmba_opt.formulations.problems import FixedVictimProblem, LearnedSelectionProblem, Target, VictimSelectionProblem
from cmba_opt.solvers import get_solver
from cmba_opt.solvers.pgd import draw_starts, init_theta
from cmba_opt.solvers.presets import BASE, PRESETS, attack_preset
from cmba_opt.tasks import TaskSpec

SELECTIONS = ("fixed", "random", "greedy", "learned", "exact")

# The pgd options come from the presets of cmba_opt/solvers/presets.py: ``paper`` (the authors'
# settings) and ``default`` (the attack's default, chosen from the frontier in docs/solvers.md).


def check_state_map(task: TaskSpec) -> None:
    """cMBA predicts the next global state: refuse a task without one (a plain ``ParallelEnv``)."""
    if task.state_dim == 0 or not all(task.obs_index):
        raise CmbaError(f"cMBA needs a global state and the map from it to the agents' observations (a MaMuJoCo "
                        f"task), and a dynamics model of that state; {task.name} has neither: the uniform and "
                        "gaussian attacks run on it")  # fmt: skip


def default_warm_start(horizon: int, selection: str) -> bool:
    """Whether cMBA warm-starts each step from the episode's previous answer by default: for a
    target horizon ``T > 1`` (receding horizon), except learned selection, whose ``theta`` already
    carries over the steps."""
    return horizon > 1 and selection != "learned"


class CMBAAttack(Attack):
    """See module docstring."""

    name = "cmba"
    needs: ClassVar[frozenset[str]] = frozenset({"team", "dynamics"})
    reads: ClassVar[frozenset[str]] = frozenset({"solver", "selection", "n_victims", "solver_options", "target",
                                                 "horizon"})  # fmt: skip
    timed: ClassVar[bool] = True

    @classmethod
    def create(cls, task, settings, models) -> CMBAAttack:
        check_state_map(task)
        target = Target.parse("paper" if settings.target is None else settings.target, task, int(settings.horizon))
        return cls(task, models["team"], models["dynamics"], settings.eps, settings.norm, solver=settings.solver,
                   selection=settings.selection, victims=settings.victims, n_victims=settings.n_victims,
                   budget=settings.budget, solver_options=settings.solver_options, target=target)  # fmt: skip

    @classmethod
    def cell_config(cls, cell: dict[str, Any]) -> dict[str, Any]:
        """A cMBA cell: ``victims`` empty (and ``n_victims`` kept) for a chosen victim set; the
        target (``data``: the pinned failure-state file), horizon (with the warm start it implies),
        fraction and timing recorded only where they are not the paper's; the pgd preset's options in
        ``solver_defaults`` (a change of them is another cell) and the user's overrides in
        ``solver_options``."""
        from cmba_opt.solvers.presets import PRESETS, attack_preset
        from cmba_opt.tasks import get_task

        c = dict(cell)
        c.pop("critic", None)  # cMBA reads no critic
        if c["selection"] == "fixed":
            c["n_victims"] = None
        else:
            c["victims"] = []
        tgt, horizon = c.pop("target"), c.pop("horizon")
        fraction, timing = float(c.pop("fraction")), c.pop("timing")
        c.pop("attack_options", None)
        if fraction < 1.0:  # every step (1) is the plain cell: it keeps its hash
            c["fraction"], c["timing"] = fraction, timing
        if str(tgt).strip() == "data":  # weighted, from a file: pin the file
            from cmba_opt.formulations.failure import failure_id

            c["target"] = failure_id(get_task(c["task"]))
        elif tgt != "paper":
            c["target"] = Target.parse(tgt, get_task(c["task"])).describe()
        if horizon != 1:
            c["horizon"] = horizon
            # as the attack records it: a warm-started cell is another cell than the T = 10 probe stored before
            if default_warm_start(horizon, c["selection"] or "fixed"):
                c["warm_start"] = "previous"
        preset, rest = attack_preset(c["solver"] or "pgd", c["selection"] or "fixed", c["solver_options"] or None,
                                     c["norm"], c["task"])  # fmt: skip
        c["solver_options"], c["solver_defaults"] = rest, PRESETS[preset] if preset else {}
        return c

    def __init__(
        self,
        task: TaskSpec,
        team,
        dynamics,
        eps: float,
        norm: object = "inf",
        *,
        solver: str = "pgd",
        selection: str = "fixed",
        victims: tuple[int, ...] = (0,),
        n_victims: int | None = None,
        target: Target | None = None,
        budget: str = "shared",
        solver_options: dict[str, Any] | None = None,
        theta_persist: str = "episode",
        warm_start: bool | None = None,
    ) -> None:
        super().__init__(task, eps=eps, norm=norm, budget=budget)
        check_state_map(task)
        if selection not in SELECTIONS:
            raise CmbaError(f"unknown victim selection {selection!r}: choose one of {', '.join(SELECTIONS)}")
        if theta_persist not in ("episode", "step", "run"):
            raise CmbaError(f"theta_persist {theta_persist!r} is not 'episode', 'step' or 'run'")
        self.team, self.dynamics = team, dynamics
        self.selection = selection
        self.victims = task.check_victims(victims) if selection == "fixed" else ()
        self.n_victims = int(n_victims if n_victims is not None else (len(self.victims) or 1))
        if selection != "fixed" and not 1 <= self.n_victims <= task.n_agents:
            raise CmbaError(f"n_victims must be in 1..{task.n_agents}, got {self.n_victims}")
        if selection == "learned" and solver != "pgd":
            raise CmbaError("learned victim selection (Algorithm 3) runs on the pgd solver only")
        self.solver = get_solver(solver)
        self.solver.check_team(team)
        self.solver_name = solver
        self.preset, rest = attack_preset(solver, selection, solver_options, self.norm, task.name)
        self.solver_options = {**PRESETS[self.preset], **rest} if self.preset else rest
        self.target = target or Target.paper(task)
        self.target.check(task)
        if self.target.horizon > 1 and not self.solver.multi_step:
            raise CmbaError(f"a target horizon > 1 needs the pgd or casadi solver, got {solver!r} (the MIQP checker "
                            "linearises the one-step objective)")  # fmt: skip
        if self.target.horizon > 1 and selection == "exact":
            raise CmbaError("a target horizon > 1 does not go with selection 'exact' (its victim set comes from the "
                            "one-step MIQP checker): use selection 'greedy', which solves every set at horizon T")  # fmt: skip
        self.warm_start = default_warm_start(self.target.horizon, selection) if warm_start is None else bool(warm_start)
        if self.warm_start and selection in ("learned", "exact"):
            raise CmbaError(f"warm_start takes selection fixed, random or greedy, not {selection!r} (learned keeps "
                            "theta across steps; exact solves on the MIQP checker's set): leave warm_start unset")  # fmt: skip
        self._prev: np.ndarray | None = None  # (episodes, D): each episode's answer of the previous step
        self._has_prev: np.ndarray | None = None  # (episodes,) bool
        self.theta_persist = theta_persist
        self._theta: dict[str, torch.Tensor] | None = None
        if selection == "exact":
            self._checker = get_solver("miqp")
        self.name = "cmba" if selection == "fixed" else f"cmba-{selection}"

    def reset(self, n_episodes: int, rng: np.random.Generator) -> None:
        if self.selection == "learned" and self.theta_persist != "step":
            stale = self._theta is None or next(iter(self._theta.values())).shape[0] != n_episodes
            if self.theta_persist == "episode" or stale:
                self._theta = self._fresh_theta(n_episodes, rng)
        self._n_episodes = n_episodes
        self._prev, self._has_prev = None, None  # new episodes: no previous answers
        if self.warm_start:
            self._prev = np.zeros((n_episodes, self.task.obs_dim))
            self._has_prev = np.zeros(n_episodes, dtype=bool)

    def _warm(self, episodes: np.ndarray) -> np.ndarray | None:
        """The previous step's answers ``(B, D)`` of these episodes (zeros where an episode has none),
        or None without the warm start."""
        if not self.warm_start:
            return None
        episodes = np.asarray(episodes, dtype=np.int64)
        if self._prev is None or self._prev.shape[0] <= episodes.max(initial=-1):  # perturb without reset
            n = max(int(episodes.max(initial=-1)) + 1, 0 if self._prev is None else self._prev.shape[0])
            prev = np.zeros((n, self.task.obs_dim))
            has = np.zeros(n, dtype=bool)
            if self._prev is not None:
                prev[: self._prev.shape[0]], has[: self._prev.shape[0]] = self._prev, self._has_prev
            self._prev, self._has_prev = prev, has
        return np.where(self._has_prev[episodes, None], self._prev[episodes], 0.0)

    def _keep(self, dx: np.ndarray, episodes: np.ndarray) -> None:
        """Keep this step's answers of these episodes for their next step's warm start."""
        if self.warm_start:
            self._warm(episodes)  # makes room
            self._prev[episodes] = dx
            self._has_prev[episodes] = True

    @staticmethod
    def _casadi_start(problem, warm: np.ndarray | None) -> np.ndarray | None:
        """The casadi start ``x0`` ``(B, D)``: the previous answers projected onto this step's set,
        in the rows where they score below ``dx = 0``; zeros elsewhere (None when no row has one)."""
        if warm is None or not np.any(warm):
            return None
        cset = problem.cset.to("cpu")
        start = cset.project(torch.from_numpy(np.asarray(warm, dtype=np.float64))).numpy()
        better = problem.value(start) < problem.clean_value()
        return np.where(better[:, None], start, 0.0) if better.any() else None

    def _fresh_theta(self, rows: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        return init_theta(rows, self.task.state_dim, self.task.n_agents, (200, 200), int(rng.integers(2**31)))

    def _theta_rows(self, B: int, rng: np.random.Generator, episodes: np.ndarray) -> dict[str, torch.Tensor]:
        """theta of ``W(s; theta)`` for these rows: fresh each step, or the episodes' kept theta."""
        if self.theta_persist == "step" or self._theta is None:
            return self._fresh_theta(B, rng)
        return {k: v[episodes] for k, v in self._theta.items()}

    def _keep_theta(self, theta: dict[str, torch.Tensor], episodes: np.ndarray) -> None:
        if self.theta_persist != "step" and self._theta is not None:
            for k, v in theta.items():  # kept on the CPU; a solve moves it to its device
                self._theta[k][episodes] = v.to(self._theta[k].device)

    def _pgd_options(self) -> dict[str, Any]:
        return self.solver_options if self.solver_name == "pgd" else {}

    def _kw(self) -> dict[str, Any]:
        return {"eps": self.eps, "norm": self.norm, "target": self.target, "budget": self.budget}

    def _masks(self, B: int, rng: np.random.Generator) -> np.ndarray:
        """The victim mask ``(B, n)`` of a fixed or random selection (random draws from ``rng``)."""
        n = self.task.n_agents
        mask = np.zeros((B, n), dtype=bool)
        if self.selection == "fixed":
            mask[:, list(self.victims)] = True
        else:
            for b in range(B):
                mask[b, rng.choice(n, size=self.n_victims, replace=False)] = True
        return mask

    def _solve_options(
        self, B: int, rng: np.random.Generator, warm: np.ndarray | None = None
    ) -> tuple[np.ndarray | None, dict[str, Any]]:
        """``(initial, options)``: PGD's random starts (``init`` = ``random`` / ``sign``) are drawn here
        from the cell's generator, per row, so a row's answer does not depend on which other rows
        share its batch (:meth:`perturb_group`). ``warm`` ``(B, D)`` (pgd): the previous answers,
        appended as one more start, ``(S + 1, B, D)``; the drawn starts are the same with or without it."""
        opts = dict(self.solver_options)
        if self.solver_name != "pgd":
            return None, opts
        full = {**BASE, **opts}
        S = 1 if self.selection == "learned" else int(full["restarts"])
        starts = draw_starts(full, B, self.task.obs_dim, self.eps, rng, starts=S, zero_draws=False)
        if starts is None:
            if warm is None:
                return None, opts
            starts = np.zeros((S, B, self.task.obs_dim))
        if warm is not None:
            return np.concatenate([starts, np.asarray(warm, dtype=np.float64)[None]]), opts
        return (starts[0] if S == 1 else starts), opts

    def batch_key(self) -> Any:
        if self.selection == "exact":
            return None  # the row-by-row MIQP checker gains nothing from a larger batch
        opts = json.dumps(self.solver_options, sort_keys=True, default=str)
        if self.selection in ("greedy", "learned"):
            kind: tuple = (self.selection, self.n_victims, self.theta_persist)
        else:
            kind = ("fixed",)
        return ("cmba", id(self.team), id(self.dynamics), self.solver_name, self.norm, self.budget, self.target,
                opts, kind, self.warm_start)  # fmt: skip

    @classmethod
    def perturb_group(cls, items) -> list[AttackStep]:
        """Problem (1)/(2) (fixed, random) or (5) (greedy) of several cells as one batch: per-row
        eps and victim masks, one solve."""
        first = items[0][0]
        t0 = time.perf_counter()
        masks, inits, warms, opts = [], [], [], {}
        for attack, obs, _, rng, ep in items:
            if first.selection != "greedy":
                masks.append(attack._masks(obs.shape[0], rng))
            warm = attack._warm(ep)
            warms.append(warm)
            init, opts = attack._solve_options(obs.shape[0], rng, warm)
            inits.append(init)
        obs = np.concatenate([it[1] for it in items])
        state = np.concatenate([it[2] for it in items])
        eps = np.concatenate([np.full(it[1].shape[0], it[0].eps) for it in items])
        args = (first.task, first.team, first.dynamics, obs, state)
        kw = {"eps": eps, "norm": first.norm, "target": first.target, "budget": first.budget}
        initial = None if inits[0] is None else np.concatenate(inits, axis=-2)  # rows, also of (S, B, D) starts
        if first.selection == "learned":  # theta rows are independent networks: concatenate the cells'
            problem = LearnedSelectionProblem.build(*args, n_victims=first.n_victims, **kw)
            thetas = [a._theta_rows(o.shape[0], rng, ep) for a, o, _, rng, ep in items]
            theta = {k: torch.cat([t[k] for t in thetas]) for k in thetas[0]}
            sol = first.solver.solve(problem, initial=initial, theta=theta, **opts)
            start = 0
            for a, o, _, _, ep in items:
                a._keep_theta({k: v[start : start + o.shape[0]] for k, v in sol.extra["theta"].items()}, ep)
                start += o.shape[0]
        else:
            if first.selection == "greedy":
                problem = VictimSelectionProblem.build(*args, n_victims=first.n_victims, **kw)
            else:
                problem = FixedVictimProblem.build(*args, victims=np.concatenate(masks), **kw)
            if first.solver_name == "casadi" and first.warm_start:
                initial = cls._casadi_start(problem, np.concatenate(warms))
            sol = first.solver.solve(problem, initial=initial, **opts)
        wall = time.perf_counter() - t0
        out, start = [], 0
        for it in items:
            rows = slice(start, start + it[1].shape[0])
            start = rows.stop
            it[0]._keep(sol.dx[rows], it[4])
            out.append(solution_step(sol, problem.objective, rows, wall / obs.shape[0]))
        return out

    def perturb(self, obs, state, rng, *, episodes=None, memory=None) -> AttackStep:
        B = obs.shape[0]
        episodes = np.arange(B) if episodes is None else np.asarray(episodes)
        t0 = time.perf_counter()
        args = (self.task, bind(self.team, memory), self.dynamics, obs, state)
        warm = self._warm(episodes)
        if self.selection in ("fixed", "random"):
            mask = self._masks(B, rng)
            initial, opts = self._solve_options(B, rng, warm)
            problem = FixedVictimProblem.build(*args, victims=mask, **self._kw())
            if self.solver_name == "casadi" and self.warm_start:
                initial = self._casadi_start(problem, warm)
            sol = self.solver.solve(problem, initial=initial, **opts)
        elif self.selection == "greedy":
            problem = VictimSelectionProblem.build(*args, n_victims=self.n_victims, **self._kw())
            initial, opts = self._solve_options(B, rng, warm)
            if self.solver_name == "casadi" and self.warm_start:
                initial = self._casadi_start(problem, warm)
            sol = self.solver.solve(problem, initial=initial, **opts)
        elif self.selection == "exact":
            problem = VictimSelectionProblem.build(*args, n_victims=self.n_victims, **self._kw())
            chosen = self._checker.solve(problem, bound=False).victims
            lost = chosen.sum(1) != self.n_victims
            if lost.any():  # the checker failed on these rows: fall back to the greedy set
                chosen[lost] = get_solver("pgd").solve(problem, **self._pgd_options()).victims[lost]
            sol = self.solver.solve(problem.restricted(chosen), **self.solver_options)
        else:  # learned
            problem = LearnedSelectionProblem.build(*args, n_victims=self.n_victims, **self._kw())
            initial, opts = self._solve_options(B, rng)
            theta = self._theta_rows(B, rng, episodes)
            sol = self.solver.solve(problem, initial=initial, theta=theta, **opts)
            self._keep_theta(sol.extra["theta"], episodes)
        self._keep(sol.dx, episodes)
        return solution_step(sol, problem.objective, slice(0, B), (time.perf_counter() - t0) / B)

    def config(self) -> dict[str, Any]:
        """The attack's settings; ``warm_start`` only when it is on (so, by default, only for ``T > 1``:
        one-step cells keep the configs they had before it existed)."""
        warm = {"warm_start": "previous"} if self.warm_start else {}
        return {
            **super().config(),
            "solver": self.solver_name,
            "selection": self.selection,
            "victims": list(self.victims),
            "n_victims": self.n_victims,
            "solver_preset": self.preset,
            "solver_options": {k: v for k, v in self.solver_options.items() if k != "theta"},
            "target": {str(i): v for i, v in zip(self.target.indices, self.target.values)},
            "horizon": self.target.horizon,
            **({"target_weights": list(self.target.weights)} if self.target.weights is not None else {}),
            **warm,
        }
