"""The attack problems of one timestep, as immutable batched data.

For a batch of ``B`` rows (one per episode or sampled state), with clean observations ``o`` ``(B, D)``
(agents concatenated), clean global states ``s`` ``(B, S)``, the team ``pi`` and an objective ``f``
(:mod:`cmba_opt.formulations.objectives`; cMBA's is ``f(dx) = d(f_d(s, pi(o + dx)), s_target)``):

- :class:`FixedVictimProblem`, paper (1)/(2)::

      min_dx  f(dx)   s.t.  dx in C_t^p   (victim set L fixed in C)

- :class:`VictimSelectionProblem`, paper (5): the same with the victim set chosen too,
  ``dx_i = 0`` unless ``w_i = 1``, ``w in {0, 1}^n``, ``sum_i w_i = n_a``.

- :class:`LearnedSelectionProblem`, paper (6)/(7): ``f(dx * W(s; theta))`` with
  ``W(s; theta)`` a softmax network (2 x 200 hidden units, so ``0 <= W <= 1``), minimised over
  ``dx in C_t^p`` and ``theta`` jointly; the answer keeps ``dx`` on the top-``n_a`` agents of ``W``
  (Algorithm 3, steps 8-9).

A problem is ``(task, team, obs, state, cset, objective)``; ``build`` makes the target distance
``d(s_hat, s_target) = sum_{j in J} w_j (s_hat_j - t_j)^2`` (see :class:`Target`) from a dynamics
model and a target, or takes any ``objective``. Problems validate their inputs on construction;
:meth:`AttackProblem.value` recomputes the objective of any ``dx`` outside every solver.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cached_property
from typing import ClassVar

import numpy as np
import torch

from cmba_opt.device import module_device
from cmba_opt.errors import CmbaError
from cmba_opt.formulations.objectives import OBJECTIVES, Objective, Target, TargetDistance
from cmba_opt.formulations.sets import ConstraintSet, check_eps, parse_norm
from cmba_opt.tasks import TaskSpec


def _as_batch(x: object, width: int, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[1] != width or a.shape[0] < 1:
        raise CmbaError(f"{name} has shape {np.shape(x)}, expected (B, {width}) with B >= 1")
    if not np.all(np.isfinite(a)):
        raise CmbaError(f"{name} contains NaN or inf")
    return a


@dataclass(frozen=True, eq=False)
class AttackProblem:
    """``(task, team, observations, states, constraint set, objective)``: one timestep's problem;
    build it with the subclasses' ``build``. The objective (:mod:`cmba_opt.formulations.objectives`)
    is any of the families' (the target distance of (1)/(2), the action deviation, the team value,
    the action match, a weighted sum); problems (5) and (6)/(7) take any of them."""

    kind: ClassVar[str] = "base"
    task: TaskSpec
    team: torch.nn.Module
    obs: np.ndarray  # (B, D) float64
    state: np.ndarray  # (B, S) float64
    cset: ConstraintSet
    objective: Objective

    def __post_init__(self) -> None:
        self.objective.check(self)

    @property
    def batch(self) -> int:
        return int(self.obs.shape[0])

    @property
    def eps(self) -> np.ndarray:
        return self.cset.eps.cpu().numpy()

    @property
    def device(self) -> torch.device:
        """The device of the constraint set: every tensor of a solve of this problem lives there."""
        return self.cset.lo.device

    @property
    def norm(self):
        return self.cset.norm

    # ------------------------------------------------------------------ construction helpers
    @staticmethod
    def _common(task, team, obs, state):
        if getattr(team, "task", None) is not None and team.task.name != task.name:
            raise CmbaError(f"the team was made for {team.task.name}, not {task.name}")
        if not getattr(team, "differentiable", True):
            raise CmbaError("the team's actions carry no gradient back to the observations (a detached or non-torch "
                            "policy): the model-based attack needs differentiable torch actors; use the uniform, "
                            "gaussian or adversarial-policy attacks")  # fmt: skip
        o = _as_batch(obs, task.obs_dim, "observations")
        s = _as_batch(state, task.state_dim, "states")
        if o.shape[0] != s.shape[0]:
            raise CmbaError(f"{o.shape[0]} observation rows but {s.shape[0]} state rows")
        return o, s

    @staticmethod
    def _objective(task, team, dynamics, o, s, target: Target | None, objective: Objective | None) -> Objective:
        """The given ``objective``, or the target distance of ``dynamics`` and ``target`` (paper (1)/(2))."""
        if objective is not None:
            if dynamics is not None or target is not None:
                raise CmbaError("give either an objective or a dynamics model with its target (the target distance), "
                                "not both")  # fmt: skip
            if not isinstance(objective, Objective):
                raise CmbaError(f"the objective must be one of {', '.join(OBJECTIVES)} (an Objective), got "
                                f"{type(objective).__name__}")  # fmt: skip
            return objective
        if dynamics is None:
            raise CmbaError("the target distance (problem (1)/(2)) needs a dynamics model; or give an objective")
        target = target or Target.paper(task)
        target.check(task)
        return TargetDistance.resolve(task, team, dynamics, o, s, target)

    # ------------------------------------------------------------------ the objective
    @cached_property
    def obs32(self) -> torch.Tensor:
        """``float32(o)`` on the problem's device, made once (PGD evaluates K + 1 times)."""
        return torch.as_tensor(self.obs, dtype=torch.float32, device=self.device)

    @cached_property
    def obs64(self) -> torch.Tensor:
        return torch.as_tensor(self.obs, dtype=torch.float64, device=self.device)

    @cached_property
    def state32(self) -> torch.Tensor:
        return torch.as_tensor(self.state, dtype=torch.float32, device=self.device)

    @cached_property
    def obs_columns(self) -> torch.Tensor:
        """The state columns of the agents' concatenated observations, ``o(s) = s[:, cols]`` (exact on
        HalfCheetah and Ant; Walker2d's global state clips joint velocities to +-10 and its local
        observations do not, so there ``o(s)`` is the clipped observation)."""
        return torch.as_tensor(np.concatenate([np.asarray(i, dtype=np.int64) for i in self.task.obs_index]),
                               device=self.device)  # fmt: skip

    def loss(self, dx: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """The objective ``f(dx)`` for ``dx`` ``(R, D)``; row r uses batch row ``rows[r]``."""
        return self.objective.loss(self, dx, rows)

    @torch.no_grad()
    def value(self, dx: np.ndarray | torch.Tensor) -> np.ndarray:
        """The objective at ``dx`` ``(B, D)``, computed here, outside any solver (float64 result)."""
        x = torch.as_tensor(np.asarray(dx) if not torch.is_tensor(dx) else dx, device=self.device)
        if x.shape != (self.batch, self.task.obs_dim):
            raise CmbaError(f"dx has shape {tuple(x.shape)}, expected {(self.batch, self.task.obs_dim)}")
        return self.loss(x).double().cpu().numpy()

    def clean_value(self) -> np.ndarray:
        """The objective at ``dx = 0`` (the ``f_0`` of the optimality gap), computed once per problem
        (every objective is a deterministic function of ``dx``; the solver and its re-check share it)."""
        return self._clean_value.copy()

    @cached_property
    def _clean_value(self) -> np.ndarray:
        return self.value(np.zeros(self.obs.shape, dtype=np.float64))


def _cset(task, o, eps, norm, mask, budget, team) -> ConstraintSet:
    """The set C of these rows, on the device of the team (the device of the solve)."""
    lo, hi = task.obs_bounds()
    return ConstraintSet.build(o, lo, hi, eps, norm, mask, task.obs_dims, budget).to(module_device(team))


def _eps(eps, batch: int) -> np.ndarray:
    e = np.asarray(eps, dtype=np.float64).reshape(-1)
    if e.size == 1:
        check_eps(float(e[0]))
    elif e.size != batch:
        raise CmbaError(f"eps must be a scalar or one value per batch row ({batch}), got {e.size} values")
    elif not np.all(np.isfinite(e)) or np.any(e < 0):
        raise CmbaError("eps must be finite and >= 0 in every row")
    return e


@dataclass(frozen=True, eq=False)
class FixedVictimProblem(AttackProblem):
    """Problem (1)/(2): the victim set is part of ``cset`` (``cset.victims``)."""

    kind: ClassVar[str] = "fixed"

    @classmethod
    def build(
        cls,
        task: TaskSpec,
        team,
        dynamics,
        obs,
        state,
        *,
        eps,
        norm="inf",
        victims,
        target: Target | None = None,
        budget: str = "shared",
        objective: Objective | None = None,
    ) -> FixedVictimProblem:
        """``victims``: agent indices (the same for every row) or a mask ``(B, n)``. The objective is
        the distance to ``target`` through ``dynamics`` (paper (1)/(2)), or ``objective`` (then
        ``dynamics`` and ``target`` are None)."""
        o, s = cls._common(task, team, obs, state)
        mask = np.asarray(victims)
        if mask.dtype != bool and mask.ndim > 1:
            raise CmbaError("victims must be agent indices (one set for every row) or a boolean mask (B, n)")
        if mask.dtype != bool:
            mask = np.zeros(task.n_agents, dtype=bool)
            mask[list(task.check_victims(tuple(int(v) for v in np.asarray(victims).reshape(-1))))] = True
        if mask.ndim == 1:
            mask = np.broadcast_to(mask, (o.shape[0], task.n_agents))
        if mask.shape != (o.shape[0], task.n_agents) or not mask.any(-1).all():
            raise CmbaError(f"victim mask must be ({o.shape[0]}, {task.n_agents}) with a victim in every row")
        cset = _cset(task, o, _eps(eps, o.shape[0]), parse_norm(norm), mask, budget, team)
        return cls(task, team, o, s, cset, cls._objective(task, team, dynamics, o, s, target, objective))


@dataclass(frozen=True, eq=False)
class VictimSelectionProblem(AttackProblem):
    """Problem (5): ``cset`` allows every agent; a solution perturbs exactly ``n_victims`` of them."""

    kind: ClassVar[str] = "selection"
    n_victims: int = 1

    @classmethod
    def build(
        cls,
        task: TaskSpec,
        team,
        dynamics,
        obs,
        state,
        *,
        eps,
        norm="inf",
        n_victims: int = 1,
        target: Target | None = None,
        budget: str = "shared",
        objective: Objective | None = None,
    ) -> VictimSelectionProblem:
        o, s = cls._common(task, team, obs, state)
        if isinstance(n_victims, bool) or not isinstance(n_victims, (int, np.integer)):
            raise CmbaError(f"n_victims must be an integer, got {n_victims!r}")
        if not 1 <= int(n_victims) <= task.n_agents:
            raise CmbaError(f"n_victims must be in 1..{task.n_agents} for {task.name}, got {n_victims}")
        mask = np.ones((o.shape[0], task.n_agents), dtype=bool)
        cset = _cset(task, o, _eps(eps, o.shape[0]), parse_norm(norm), mask, budget, team)
        return cls(task, team, o, s, cset, cls._objective(task, team, dynamics, o, s, target, objective), int(n_victims))

    def subsets(self) -> list[tuple[int, ...]]:
        """All victim sets of size ``n_victims``, in lexicographic order."""
        return list(itertools.combinations(range(self.task.n_agents), self.n_victims))

    def restricted(self, subset: tuple[int, ...] | np.ndarray) -> FixedVictimProblem:
        """Problem (1) with the victim set fixed to ``subset`` (indices, or a mask ``(B, n)``)."""
        mask = np.asarray(subset)
        if mask.dtype != bool:
            m = np.zeros(self.task.n_agents, dtype=bool)
            m[list(subset)] = True
            mask = np.broadcast_to(m, (self.batch, self.task.n_agents))
        if mask.shape != (self.batch, self.task.n_agents) or not mask.any(-1).all():
            raise CmbaError(f"victim mask must be ({self.batch}, {self.task.n_agents}) with a victim in every row")
        cset = self.cset.restrict(mask)  # this problem's set allows every agent; keep only the subset
        return FixedVictimProblem(self.task, self.team, self.obs, self.state, cset, self.objective)


@dataclass(frozen=True, eq=False)
class LearnedSelectionProblem(VictimSelectionProblem):
    """Problem (6)/(7): soft weights ``W(s; theta)`` (softmax MLP on the global state)."""

    kind: ClassVar[str] = "learned"
    w_hidden: tuple[int, ...] = (200, 200)

    @classmethod
    def build(cls, task, team, dynamics, obs, state, *, eps, norm="inf", n_victims=1, target=None, budget="shared",
              objective=None, w_hidden=(200, 200)) -> LearnedSelectionProblem:  # fmt: skip
        base = VictimSelectionProblem.build(task, team, dynamics, obs, state, eps=eps, norm=norm, n_victims=n_victims,
                                            target=target, budget=budget, objective=objective)  # fmt: skip
        return cls(base.task, base.team, base.obs, base.state, base.cset, base.objective, base.n_victims,
                   tuple(w_hidden))  # fmt: skip

    def weighted_loss(self, dx: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """``f(dx * W)`` with agent weights ``weights`` ``(B, n)`` spread to columns."""
        cols = torch.repeat_interleave(weights, torch.as_tensor(self.task.obs_dims, device=weights.device), dim=1)
        return self.loss(dx.to(torch.float32) * cols)
