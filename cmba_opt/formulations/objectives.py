"""The objectives of the attack problems, as data: one small class per attack family.

Every objective is a batched torch function ``f(dx)`` of the perturbation, row by row, that every
backend **minimises** over the same constraint set ``C`` (:class:`~cmba_opt.formulations.sets.ConstraintSet`);
a family stated as a maximisation (MAD) minimises the negated quantity and says so with
``maximise = True`` (its reported quantity is ``-f``, :meth:`Objective.quantity`). With ``o`` the
clean observations, ``s`` the global state and ``pi`` the team:

- :class:`TargetDistance`, cMBA, paper (1)/(2) (and Section 5's horizon ``T``):
  ``f(dx) = sum_{k=1..T} d(s_hat_{t+k}, s_target)`` with ``s_hat_{t+1} = f_d(s, pi(o + dx))``;
- :class:`ActionDeviation`, MAD (Zhang et al. 2020): ``f(dx) = -sum_{i in V} ||pi_i(o_i + dx_i) - pi_i(o_i)||_2^2``;
- :class:`TeamValue`, the critic attack (Pattanaik et al. 2018): ``f(dx) = Q(s, pi(o + dx))``;
- :class:`ActionMatch`, Lin et al.'s inner problem (2020): ``f(dx) = sum_{i in V} ||pi_i(o_i + dx_i) - a*_i||_2^2``;
- :class:`WeightedSum`: ``f(dx) = sum_k w_k f_k(dx)``.

``V`` (``agents``) are the agents whose actions the objective reads; the problem's constraint set
must not move any other agent (checked when the problem is built). An objective reads the
problem's data (``obs``, ``state``, ``team``) through the problem it is evaluated for, and holds
its own data (models, targets) itself; per-row data (a target state or action per row) has one row
per problem row, and ``rows`` picks them.

Float conventions (kept from the families' own code, so stored cells keep their bits): the target
distance feeds the team ``float32(o) + float32(dx)``; the policy objectives feed it
``float32(o + dx)`` with the sum in float64, exactly what the evaluator feeds the agents.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch

from cmba_opt.agents.team import actions_of
from cmba_opt.errors import CmbaError

if TYPE_CHECKING:  # the problem imports this module; the type is for annotations only
    from cmba_opt.formulations.problems import AttackProblem, Target

__all__ = ["OBJECTIVES", "ActionDeviation", "ActionMatch", "Objective", "TargetDistance", "TeamValue", "WeightedSum"]


class Objective(ABC):
    """``f(dx)`` per row, minimised by every backend (see module docstring)."""

    name: ClassVar[str] = "objective"
    maximise: ClassVar[bool] = False  # the family's own quantity is -f (a maximisation, as MAD's)

    @property
    def kinds(self) -> frozenset[str]:
        """The objective families this objective is made of (a backend must take all of them)."""
        return frozenset({self.name})

    @property
    def horizon(self) -> int:
        """How many predicted steps the objective looks ahead (1: this step's action only)."""
        return 1

    @property
    def agents(self) -> tuple[int, ...] | None:
        """The agents whose actions the objective reads (None: every agent)."""
        return None

    def check(self, problem: AttackProblem) -> None:
        """Refuse a problem this objective cannot be evaluated on (called when the problem is built)."""
        agents = self.agents
        if agents is None:
            return
        moved = sorted(set(np.flatnonzero(problem.cset.victims.cpu().numpy().any(0)).tolist()) - set(agents))
        if moved:
            raise CmbaError(f"the {self.name} objective reads the actions of agents {list(agents)}, but the problem's "
                            f"set also perturbs agent {moved[0]}: give the objective every agent it may move")  # fmt: skip

    @abstractmethod
    def loss(self, problem: AttackProblem, dx: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """``f(dx)`` ``(R,)`` for iterates ``dx`` ``(R, D)`` (float64 or float32) of problem rows ``rows``
        (``None``: every row, ``R = B``)."""

    def quantity(self, f: np.ndarray) -> np.ndarray:
        """The family's own quantity of loss values ``f``: ``f``, or ``-f`` for a maximised objective."""
        return -np.asarray(f) if self.maximise else np.asarray(f)

    def describe(self) -> dict[str, Any]:
        """What the objective is, for a record (its name and settings, no tensors)."""
        return {"objective": self.name}


def _policy_input(problem: AttackProblem, dx: torch.Tensor, rows: torch.Tensor | None) -> torch.Tensor:
    """``float32(o + dx)`` of the rows ``rows``: exactly what the evaluator feeds the agents."""
    o = problem.obs64 if rows is None else problem.obs64[rows]
    return (o + dx).to(torch.float32)


@dataclass(frozen=True, eq=False)
class TargetDistance(Objective):
    """cMBA's objective, paper (1)/(2): ``d(f_d(s, pi(o + dx)), s_target)`` summed over the target's
    horizon ``T`` (:class:`~cmba_opt.formulations.problems.Target`), with
    ``d(s_hat, t) = sum_{j in J} w_j (s_hat_j - t_j)^2``.

    Build it with :meth:`resolve`, which turns the target into per-row values: ``index`` ``J``
    ``(k,)``, ``value`` ``(B, k)`` and ``weight`` ``(k,)``.
    """

    name: ClassVar[str] = "target"
    dynamics: torch.nn.Module
    target: Target
    target_index: np.ndarray = field(repr=False)  # (k,) the J of the distance
    target_value: np.ndarray = field(repr=False)  # (B, k)
    target_weight: np.ndarray = field(repr=False)  # (k,)

    @property
    def horizon(self) -> int:
        return int(self.target.horizon)

    @classmethod
    def resolve(cls, task, team, dynamics, obs: np.ndarray, state: np.ndarray, target: Target) -> TargetDistance:
        """The distance to ``target`` for rows ``obs`` ``(B, D)``, ``state`` ``(B, S)``: ``mode="values"``
        takes the target's values in every row; ``mode="replace"`` takes the clean prediction
        ``f_d(s, pi(o))`` with the target's indices replaced (every state dimension in ``J``)."""
        from cmba_opt.device import module_device

        idx = np.asarray(target.indices, dtype=np.int64)
        vals = np.asarray(target.values, dtype=np.float64)
        w = np.ones(len(idx)) if target.weights is None else np.asarray(target.weights, dtype=np.float64)
        if target.mode == "values":
            return cls(dynamics, target, idx, np.broadcast_to(vals, (obs.shape[0], len(idx))).copy(), w)
        dev = module_device(dynamics)
        with torch.no_grad():
            clean = dynamics(torch.as_tensor(state, dtype=torch.float32, device=dev),
                             team(torch.as_tensor(obs, dtype=torch.float32, device=dev)))  # fmt: skip
        full = clean.double().cpu().numpy()
        full[:, idx] = vals
        wf = np.ones(task.state_dim)
        wf[idx] = w
        return cls(dynamics, target, np.arange(task.state_dim), full, wf)

    def check(self, problem: AttackProblem) -> None:
        task = problem.task
        sd, ad = getattr(self.dynamics, "state_dim", task.state_dim), getattr(self.dynamics, "act_dim", task.act_dim)
        if (sd, ad) != (task.state_dim, task.act_dim):
            raise CmbaError(f"the dynamics model maps ({sd}, {ad}); {task.name} needs ({task.state_dim}, {task.act_dim})")
        if self.target_value.shape[0] != problem.batch:
            raise CmbaError(f"the target has {self.target_value.shape[0]} rows, the problem {problem.batch}")

    @cached_property
    def _tensors(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        from cmba_opt.device import module_device

        dev = module_device(self.dynamics)
        return (torch.as_tensor(self.target_value, dtype=torch.float32, device=dev),
                torch.as_tensor(self.target_index, device=dev),
                torch.as_tensor(self.target_weight, dtype=torch.float32, device=dev))  # fmt: skip

    def loss(self, problem, dx, rows=None):
        o, s = problem.obs32, problem.state32
        t = self._tensors[0]
        if rows is not None:
            o, s, t = o[rows], s[rows], t[rows]
        team = problem.team
        s_hat = self.dynamics(s, team(o + dx.to(torch.float32)))
        f = self.distance(s_hat, t)
        if self.horizon > 1:
            cols = problem.obs_columns
            for _ in range(self.horizon - 1):
                s_hat = self.dynamics(s_hat, team(s_hat[:, cols]))
                f = f + self.distance(s_hat, t)
        return f

    def distance(self, s_hat: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``d(s_hat, t)`` per row, ``t`` the rows' target values ``(R, k)``."""
        _, idx, w = self._tensors
        return (((s_hat[:, idx] - t) ** 2) * w).sum(-1)

    def describe(self) -> dict[str, Any]:
        return {"objective": self.name, "target": self.target.describe(), "horizon": self.horizon}


@dataclass(frozen=True, eq=False)
class ActionDeviation(Objective):
    """MAD's objective (Zhang et al. 2020, for deterministic actors): the squared change of the
    actions of ``agents`` ``V``, negated so that it is minimised,

        f(dx) = -D(dx),   D(dx) = sum_{i in V} || pi_i(o_i + dx_i) - pi_i(o_i) ||_2^2.

    ``D`` has its minimum, and a zero gradient, at ``dx = 0``: searches start away from it. Only the
    actors of ``V`` run (:func:`~cmba_opt.agents.team.actions_of`)."""

    name: ClassVar[str] = "deviation"
    maximise: ClassVar[bool] = True
    of: tuple[int, ...]
    _clean: dict = field(default_factory=dict, repr=False)  # the clean actions, once per problem

    @property
    def agents(self) -> tuple[int, ...]:
        return self.of

    def clean_actions(self, problem: AttackProblem) -> torch.Tensor:
        """``(pi_i(o_i))_{i in V}`` ``(B, m)``, computed once."""
        if id(problem) not in self._clean:
            with torch.no_grad():
                self._clean.clear()
                self._clean[id(problem)] = actions_of(problem.team, problem.obs64.to(torch.float32), self.of)
        return self._clean[id(problem)]

    def loss(self, problem, dx, rows=None):
        clean = self.clean_actions(problem)
        clean = clean if rows is None else clean[rows]
        return -(actions_of(problem.team, _policy_input(problem, dx, rows), self.of) - clean).pow(2).sum(-1)

    def describe(self) -> dict[str, Any]:
        return {"objective": self.name, "agents": list(self.of)}


@dataclass(frozen=True, eq=False)
class TeamValue(Objective):
    """The critic attack's objective (Pattanaik et al. 2018): the team's value of the perturbed joint
    action, ``f(dx) = Q(s, pi(o + dx))``, with ``Q`` a critic of the joint action
    (:mod:`cmba_opt.agents.critic`). The actions of agents outside ``agents`` do not move (their
    observations are not perturbed) and are computed once per set of rows."""

    name: ClassVar[str] = "value"
    critic: torch.nn.Module
    of: tuple[int, ...] | None = None
    _fixed: dict = field(default_factory=dict, repr=False)  # the others' actions on the row set last asked for

    @property
    def agents(self) -> tuple[int, ...] | None:
        return self.of

    def check(self, problem: AttackProblem) -> None:
        super().check(problem)
        if problem.task.state_dim == 0:
            raise CmbaError(f"the team value Q(s, a) needs the global state, and {problem.task.name} has none")

    def loss(self, problem, dx, rows=None):
        x = _policy_input(problem, dx, rows)
        n = problem.task.n_agents
        moving = range(n) if self.of is None else self.of
        others = [i for i in range(n) if i not in moving]
        if others and (self._fixed.get("rows") is not rows or self._fixed.get("problem") != id(problem)):
            with torch.no_grad():  # x is o outside the moving agents' columns: the others act on o
                self._fixed.update(rows=rows, problem=id(problem), act={i: actions_of(problem.team, x, [i]) for i in others})
        act = [actions_of(problem.team, x, [i]) if i in moving else self._fixed["act"][i] for i in range(n)]
        s = problem.state32 if rows is None else problem.state32[rows]
        return self.critic(s, torch.cat(act, dim=-1))

    def describe(self) -> dict[str, Any]:
        return {"objective": self.name, "critic": getattr(self.critic, "path", None),
                "agents": None if self.of is None else list(self.of)}  # fmt: skip


@dataclass(frozen=True, eq=False)
class ActionMatch(Objective):
    """Lin et al.'s inner problem (2020): the distance of the actions of ``agents`` ``V`` to target
    actions ``a*`` given per row, ``f(dx) = sum_{i in V} || pi_i(o_i + dx_i) - a*_i ||_2^2``
    (``action`` ``(B, m)``: the targets of ``V``'s action columns, in the order of ``V``)."""

    name: ClassVar[str] = "action-match"
    of: tuple[int, ...]
    action: torch.Tensor  # (B, m) float32, on the team's device

    @property
    def agents(self) -> tuple[int, ...]:
        return self.of

    def check(self, problem: AttackProblem) -> None:
        super().check(problem)
        m = sum(problem.task.act_dims[i] for i in self.of)
        if tuple(self.action.shape) != (problem.batch, m):
            raise CmbaError(f"the target action has shape {tuple(self.action.shape)}, expected {(problem.batch, m)} "
                            f"(one row per problem row, the action columns of agents {list(self.of)})")  # fmt: skip

    def loss(self, problem, dx, rows=None):
        t = self.action if rows is None else self.action[rows]
        return (actions_of(problem.team, _policy_input(problem, dx, rows), self.of) - t).pow(2).sum(-1)

    def describe(self) -> dict[str, Any]:
        return {"objective": self.name, "agents": list(self.of)}


@dataclass(frozen=True, eq=False)
class WeightedSum(Objective):
    """``f(dx) = sum_k w_k f_k(dx)`` of objectives ``terms`` = ``((w_1, f_1), ...)`` (each ``f_k`` in
    its minimised form: a weight ``w > 0`` on :class:`ActionDeviation` rewards a larger deviation)."""

    name: ClassVar[str] = "sum"
    terms: tuple[tuple[float, Objective], ...]

    def __post_init__(self) -> None:
        if not self.terms:
            raise CmbaError("a weighted sum needs at least one (weight, objective) term")
        for w, f in self.terms:
            if not isinstance(f, Objective) or isinstance(f, WeightedSum):
                raise CmbaError(f"a weighted sum's terms are (weight, objective) pairs of single objectives, got {f!r}")
            if not np.isfinite(float(w)):
                raise CmbaError(f"the weight of the {f.name} term must be finite, got {w!r}")

    @property
    def kinds(self) -> frozenset[str]:
        return frozenset().union(*(f.kinds for _, f in self.terms))

    @property
    def horizon(self) -> int:
        return max(f.horizon for _, f in self.terms)

    def check(self, problem: AttackProblem) -> None:
        for _, f in self.terms:
            f.check(problem)

    def loss(self, problem, dx, rows=None):
        return sum(float(w) * f.loss(problem, dx, rows) for w, f in self.terms)

    def describe(self) -> dict[str, Any]:
        return {"objective": self.name, "terms": [[float(w), f.describe()] for w, f in self.terms]}


# every single objective, by name (a WeightedSum is made of these)
OBJECTIVES: dict[str, type[Objective]] = {c.name: c for c in (TargetDistance, ActionDeviation, TeamValue, ActionMatch)}
