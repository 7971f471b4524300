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
- :class:`PredictedReturn`, the lookahead attack: the team's return over ``H`` steps predicted by
  ``f_d`` and the task's reward (:mod:`cmba_opt.formulations.reward`),
  ``f(dx) = sum_{k=1..H} alive_k r(s_hat_{k-1}, a_k, s_hat_k) - V_fall (1 - alive_H)``;
- :class:`WeightedSum`: ``f(dx) = sum_k w_k f_k(dx)``.

:class:`Target` (the failure state of the target distance, with its horizon) lives here with its
objective; :mod:`cmba_opt.formulations.problems` re-exports it.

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

import re
from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Any, ClassVar, Literal, Protocol

import numpy as np
import torch

from cmba_opt.agents.team import actions_of, advance, policy, rows_of
from cmba_opt.errors import CmbaError
from cmba_opt.formulations.sets import ConstraintSet
from cmba_opt.tasks import TaskSpec

__all__ = ["OBJECTIVES", "ActionDeviation", "ActionMatch", "Objective", "PredictedReturn", "ProblemData", "SimulatedReturn", "Target",
           "TargetDistance", "TeamValue", "WeightedSum"]


class ProblemData(Protocol):
    """What an objective reads of the problem it is evaluated for
    (:class:`~cmba_opt.formulations.problems.AttackProblem` is one)."""

    task: TaskSpec
    team: Any
    cset: ConstraintSet
    obs32: torch.Tensor  # float32(o), (B, D)
    obs64: torch.Tensor  # o, (B, D) float64
    state32: torch.Tensor  # float32(s), (B, S)
    obs_columns: torch.Tensor  # the state columns of the concatenated observations

    @property
    def batch(self) -> int: ...




@dataclass(frozen=True)
class Target:
    """The failure state: ``values`` at ``indices`` of the global state, optional ``weights``.

    ``mode="values"``: ``J`` = ``indices``, ``t_J`` = ``values``. ``mode="replace"``: ``J`` = all
    state dimensions, ``t`` = the clean prediction ``f_d(s, pi(o))`` with ``indices`` replaced by
    ``values`` (so the attack is also asked to keep the other dimensions where they would go).

    ``horizon`` ``T`` (the paper's Section 5 extension, "reach a target state within the next T
    steps instead of 1"): the distance is summed over ``T`` predicted states,
    ``sum_{k=1..T} d(s_hat_{t+k}, s_target)`` with ``s_hat_{t+1} = f_d(s_t, pi(o_t + dx))`` and
    ``s_hat_{t+k+1} = f_d(s_hat_{t+k}, pi(o(s_hat_{t+k})))``: the perturbation acts on this step's
    action only, the team then acts on the model's predicted observations (``o(s)`` the task's
    ``obs_index`` columns of ``s``). ``T = 1`` is problem (1)/(2) exactly.
    """

    indices: tuple[int, ...]
    values: tuple[float, ...]
    weights: tuple[float, ...] | None = None
    mode: Literal["values", "replace"] = "values"
    horizon: int = 1

    @staticmethod
    def paper(task: TaskSpec) -> Target:
        """The paper's Appendix A target of ``task``."""
        if not task.target_indices:
            raise CmbaError(f"{task.name} has no paper target state: give one with indices and values")
        return Target(task.target_indices, task.target_values)

    @staticmethod
    def data(task: TaskSpec, expect: str | None = None) -> Target:
        """cMBA-D's target: the shipped data-driven failure state of ``task``, every coordinate, scaled
        (:mod:`cmba_opt.formulations.failure`; ``expect``: its ``data@sha`` as a sweep planned it)."""
        from cmba_opt.formulations.failure import load_failure_state

        rec = load_failure_state(task, expect)
        return Target(tuple(range(task.state_dim)), tuple(float(v) for v in rec["state"]),
                      tuple(float(v) for v in rec["weights"]))  # fmt: skip

    @staticmethod
    def parse(text: str, task: TaskSpec, horizon: int = 1) -> Target:
        """A target written ``paper``, ``data`` (cMBA-D's failure state; ``data@sha`` pins its file) or
        ``KEY=VALUE[,KEY=VALUE...]``, each KEY a state index or a
        named quantity of the task's layout (``cmba tasks``), e.g. ``8=0`` or ``torso_angle=3.14``."""
        text = str(text).strip()
        if text == "paper":
            target = replace(Target.paper(task), horizon=horizon)
            target.check(task)
            return target
        if text == "data" or text.startswith("data@"):
            target = replace(Target.data(task, None if text == "data" else text), horizon=horizon)
            target.check(task)
            return target
        idx, vals = [], []
        for part in filter(None, (p.strip() for p in text.split(","))):
            key, sep, value = part.partition("=")
            key = key.strip()
            if not sep:
                raise CmbaError(f"target part {part!r} is not KEY=VALUE (e.g. '8=0' or 'torso_angle=3.14')")
            if re.fullmatch(r"-?[0-9]+", key):
                i = int(key)
                if key.startswith("-"):
                    raise CmbaError(f"target index {key} is negative: state indices run from 0 to {task.state_dim - 1}")
            elif key in task.layout:
                i = task.layout[key]
            else:
                names = ", ".join(task.layout) or "none"
                raise CmbaError(f"target key {key!r} is neither a state index nor a named quantity of {task.name} "
                                f"({names})")  # fmt: skip
            try:
                v = float(value)
            except ValueError:
                raise CmbaError(f"target value {value.strip()!r} of {key!r} is not a number") from None
            if not np.isfinite(v):
                raise CmbaError(f"target value of {key!r} must be finite, got {v}")
            idx.append(i)
            vals.append(v)
        if not idx:
            raise CmbaError("the target is empty: write 'paper' or KEY=VALUE pairs such as '8=0'")
        twice = sorted({i for i in idx if idx.count(i) > 1})
        if twice:
            raise CmbaError(f"target {text!r} names state index {twice[0]} twice")
        target = Target(tuple(idx), tuple(vals), horizon=horizon)
        target.check(task)
        return target

    def describe(self) -> str:
        """``KEY=VALUE`` pairs of this target's indices and values, exact (``parse(describe())`` gives
        the same indices and values back; weights, mode and horizon are not part of the text)."""

        def exact(v: float) -> str:
            short = f"{v:g}"
            return short if float(short) == v else repr(float(v))

        return ",".join(f"{i}={exact(v)}" for i, v in zip(self.indices, self.values))

    def check(self, task: TaskSpec) -> None:
        if len(self.indices) == 0 or len(self.indices) != len(self.values):
            raise CmbaError(f"target needs as many values as indices, got {len(self.indices)} and {len(self.values)}")
        bad = [i for i in self.indices if not 0 <= int(i) < task.state_dim]
        if bad:
            raise CmbaError(f"target indices {bad} are outside the {task.state_dim}-dim state of {task.name}")
        if self.weights is not None and (len(self.weights) != len(self.indices) or min(self.weights) < 0):
            raise CmbaError("target weights must be one non-negative weight per index")
        if self.mode not in ("values", "replace"):
            raise CmbaError(f"target mode {self.mode!r} is not 'values' or 'replace'")
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, (int, np.integer)) or self.horizon < 1:
            raise CmbaError(f"target horizon must be an integer >= 1, got {self.horizon!r}")
        if self.horizon > 1 and self.mode != "values":
            raise CmbaError("a target horizon > 1 needs mode='values' (the 'replace' target is one step's prediction)")



class Objective(ABC):
    """``f(dx)`` per row, minimised by every backend (see module docstring)."""

    name: ClassVar[str] = "objective"
    maximise: ClassVar[bool] = False  # the family's own quantity is -f (a maximisation, as MAD's)
    differentiable: ClassVar[bool] = True  # f carries a gradient to dx (else a backend can only score points)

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

    def check(self, problem: ProblemData) -> None:
        """Refuse a problem this objective cannot be evaluated on (called when the problem is built)."""
        agents = self.agents
        if agents is None:
            return
        moved = sorted(set(np.flatnonzero(problem.cset.victims.cpu().numpy().any(0)).tolist()) - set(agents))
        if moved:
            raise CmbaError(f"the {self.name} objective reads the actions of agents {list(agents)}, but the problem's "
                            f"set also perturbs agent {moved[0]}: give the objective every agent it may move")  # fmt: skip

    @abstractmethod
    def loss(self, problem: ProblemData, dx: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """``f(dx)`` ``(R,)`` for iterates ``dx`` ``(R, D)`` (float64 or float32) of problem rows ``rows``
        (``None``: every row, ``R = B``)."""

    #: whether :meth:`of_actions` exists: ``f(dx) = F(pi(o + dx))`` reads ``dx`` only through this step's joint action
    reads_actions: ClassVar[bool] = False

    @property
    def reads_later_actions(self) -> bool:
        """Whether ``f`` runs the team on later (predicted) steps too: for a recurrent team ``f`` then
        also reads ``dx`` through the memory ``h_{t+1} = pi(o + dx, h_t)[1]``, so it is not a function of
        this step's joint action alone (:meth:`of_actions` needs the team one step later, ``after``)."""
        return False

    def of_actions(self, problem: ProblemData, actions: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """``F(a)`` ``(R,)`` for joint actions ``a`` ``(R, A)`` (float32) of problem rows ``rows``, where
        ``f(dx) = F(pi(o + dx))``: the objective as a function of this step's joint action, which is
        what a search over target actions scores (:func:`cmba_opt.solvers.pgd.target_action_starts`)."""
        raise CmbaError(f"the {self.name} objective is not a function of this step's joint action alone: "
                        "target-action starts cannot score it (leave target_actions at 0)")  # fmt: skip

    def quantity(self, f: np.ndarray) -> np.ndarray:
        """The family's own quantity of loss values ``f``: ``f``, or ``-f`` for a maximised objective."""
        return -np.asarray(f) if self.maximise else np.asarray(f)

    def describe(self) -> dict[str, Any]:
        """What the objective is, for a record (its name and settings, no tensors)."""
        return {"objective": self.name}


def _check_dynamics(dynamics: torch.nn.Module, task: TaskSpec) -> None:
    """Refuse a dynamics model whose ``(state, joint action)`` widths are not the task's."""
    sd, ad = getattr(dynamics, "state_dim", task.state_dim), getattr(dynamics, "act_dim", task.act_dim)
    if (sd, ad) != (task.state_dim, task.act_dim):
        raise CmbaError(f"the dynamics model maps ({sd}, {ad}); {task.name} needs ({task.state_dim}, {task.act_dim})")


class _VictimsReturn:
    """What the predicted and the simulated return share: ``steps`` ahead, the victims ``of``."""

    steps: int
    of: tuple[int, ...]

    @property
    def horizon(self) -> int:
        return int(self.steps)

    @property
    def agents(self) -> tuple[int, ...]:
        return self.of


def _columns(task: TaskSpec, agents) -> list[int]:
    """The joint action's columns of ``agents``, in that order."""
    return [c for i in agents for c in range(task.act_slices[i].start, task.act_slices[i].stop)]


def _later_team(objective: Objective, problem: ProblemData, rows: torch.Tensor | None, after):
    """The team one step later for an objective that looks ahead: ``after``, or the problem's team of
    the rows ``rows`` when it has no memory (a recurrent team's later actions depend on ``dx``)."""
    if after is not None:
        return after
    if getattr(problem.team, "recurrent", False):
        raise CmbaError(f"the {objective.name} objective runs a recurrent team on later steps, whose memory moves with "
                        "dx: it is not a function of this step's joint action alone (leave target_actions at 0)")  # fmt: skip
    return rows_of(problem.team, rows) if rows is not None else problem.team


def _policy_input(problem: ProblemData, dx: torch.Tensor, rows: torch.Tensor | None) -> torch.Tensor:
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

    def check(self, problem: ProblemData) -> None:
        task = problem.task
        _check_dynamics(self.dynamics, task)
        if self.target_value.shape[0] != problem.batch:
            raise CmbaError(f"the target has {self.target_value.shape[0]} rows, the problem {problem.batch}")

    @cached_property
    def _tensors(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        from cmba_opt.device import module_device

        dev = module_device(self.dynamics)
        return (torch.as_tensor(self.target_value, dtype=torch.float32, device=dev),
                torch.as_tensor(self.target_index, device=dev),
                torch.as_tensor(self.target_weight, dtype=torch.float32, device=dev))  # fmt: skip

    reads_actions: ClassVar[bool] = True

    def loss(self, problem, dx, rows=None):
        o = problem.obs32 if rows is None else problem.obs32[rows]
        x = o + dx.to(torch.float32)
        after = advance(problem.team, x, rows) if self.horizon > 1 else None
        return self.of_actions(problem, policy(problem.team, x, rows), rows, after=after)

    @property
    def reads_later_actions(self) -> bool:
        return self.horizon > 1

    def of_actions(self, problem, actions, rows=None, after=None):
        """``F(a)``; ``after`` is the team one step later (a recurrent team's memory moved by the
        perturbed observation; None: the problem's team, refused for a recurrent team at T > 1)."""
        s, t = problem.state32, self._tensors[0]
        if rows is not None:
            s, t = s[rows], t[rows]
        s_hat = self.dynamics(s, actions)
        f = self.distance(s_hat, t)
        if self.horizon > 1:
            team = _later_team(self, problem, rows, after)
            cols = problem.obs_columns
            for _ in range(self.horizon - 1):
                x = s_hat[:, cols]
                s_hat = self.dynamics(s_hat, team(x))
                team = advance(team, x)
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

    def clean_actions(self, problem: ProblemData) -> torch.Tensor:
        """``(pi_i(o_i))_{i in V}`` ``(B, m)``, computed once per problem (the cache holds the problem
        itself, so another problem is never mistaken for it)."""
        if self._clean.get("problem") is not problem:
            with torch.no_grad():
                self._clean.update(problem=problem,
                                   actions=actions_of(problem.team, problem.obs64.to(torch.float32), self.of))  # fmt: skip
        return self._clean["actions"]

    def loss(self, problem, dx, rows=None):
        clean = self.clean_actions(problem)
        clean = clean if rows is None else clean[rows]
        return -(actions_of(problem.team, _policy_input(problem, dx, rows), self.of, rows) - clean).pow(2).sum(-1)

    reads_actions: ClassVar[bool] = True

    def of_actions(self, problem, actions, rows=None):
        clean = self.clean_actions(problem)
        clean = clean if rows is None else clean[rows]
        return -(actions[:, _columns(problem.task, self.of)] - clean).pow(2).sum(-1)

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

    def check(self, problem: ProblemData) -> None:
        super().check(problem)
        if problem.task.state_dim == 0:
            raise CmbaError(f"the team value Q(s, a) needs the global state, and {problem.task.name} has none")

    def loss(self, problem, dx, rows=None):
        x = _policy_input(problem, dx, rows)
        n = problem.task.n_agents
        moving = range(n) if self.of is None else self.of
        others = [i for i in range(n) if i not in moving]
        if others and (self._fixed.get("rows") is not rows or self._fixed.get("problem") is not problem):
            with torch.no_grad():  # x is o outside the moving agents' columns: the others act on o
                self._fixed.update(rows=rows, problem=problem,
                                   act={i: actions_of(problem.team, x, [i], rows) for i in others})  # fmt: skip
        act = [actions_of(problem.team, x, [i], rows) if i in moving else self._fixed["act"][i] for i in range(n)]
        s = problem.state32 if rows is None else problem.state32[rows]
        return self.critic(s, torch.cat(act, dim=-1))

    reads_actions: ClassVar[bool] = True

    def of_actions(self, problem, actions, rows=None):
        s = problem.state32 if rows is None else problem.state32[rows]
        return self.critic(s, actions)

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

    def check(self, problem: ProblemData) -> None:
        super().check(problem)
        m = sum(problem.task.act_dims[i] for i in self.of)
        if tuple(self.action.shape) != (problem.batch, m):
            raise CmbaError(f"the target action has shape {tuple(self.action.shape)}, expected {(problem.batch, m)} "
                            f"(one row per problem row, the action columns of agents {list(self.of)})")  # fmt: skip

    def loss(self, problem, dx, rows=None):
        t = self.action if rows is None else self.action[rows]
        return (actions_of(problem.team, _policy_input(problem, dx, rows), self.of, rows) - t).pow(2).sum(-1)

    reads_actions: ClassVar[bool] = True

    def of_actions(self, problem, actions, rows=None):
        t = self.action if rows is None else self.action[rows]
        return (actions[:, _columns(problem.task, self.of)] - t).pow(2).sum(-1)

    def describe(self) -> dict[str, Any]:
        return {"objective": self.name, "agents": list(self.of)}


@dataclass(frozen=True, eq=False)
class PredictedReturn(_VictimsReturn, Objective):
    """The team's return over the next ``H`` steps as the dynamics model and the task's reward
    (:class:`~cmba_opt.formulations.reward.TaskReward`) predict it, minimised:

        a_1 = pi(o + dx),  s_hat_1 = f_d(s, a_1),  a_{k+1} = pi(o(s_hat_k)) (victims: a_1's, when ``hold``),
        s_hat_{k+1} = f_d(s_hat_k, a_{k+1}),   alive_k = prod_{j <= k} healthy(s_hat_j),
        f(dx) = sum_{k=1..H} alive_{k-1} r(a_k, s_hat_k) - fall_value * (1 - alive_H)
                [+ with a ``terminal`` critic: the rewards discounted by ``gamma^(k-1)`` and
                 ``gamma^H alive_H Q(s_hat_H, a_{H+1})``, the return beyond the horizon].

    ``hold`` keeps the victims' first perturbed action for all ``H`` steps (the attack goes on;
    without it the victims act on the predicted observations); ``fall_value`` is what the model
    charges an episode for ending (the return a fall forfeits beyond the horizon). ``agents`` are
    the victims whose first action ``dx`` moves."""

    name: ClassVar[str] = "return"
    dynamics: torch.nn.Module
    reward: Any  # TaskReward
    of: tuple[int, ...]
    steps: int = 5
    hold: bool = True
    fall_value: float = 100.0
    terminal: torch.nn.Module | None = None  # a critic Q(s, a): the return beyond the horizon
    gamma: float = 0.99  # the discount, with a terminal critic (the critic's own)

    def __post_init__(self) -> None:
        if isinstance(self.steps, bool) or int(self.steps) != self.steps or self.steps < 1:
            raise CmbaError(f"the predicted return's horizon must be an integer >= 1, got {self.steps!r}")
        if not 0 < float(self.gamma) <= 1:
            raise CmbaError(f"the predicted return's gamma must be in (0, 1], got {self.gamma!r}")
        if not np.isfinite(self.fall_value) or self.fall_value < 0:
            raise CmbaError(f"the predicted return's fall_value must be finite and >= 0, got {self.fall_value!r}")

    def check(self, problem: ProblemData) -> None:
        super().check(problem)
        task = problem.task
        _check_dynamics(self.dynamics, task)

    reads_actions: ClassVar[bool] = True

    def loss(self, problem, dx, rows=None):
        o = problem.obs32 if rows is None else problem.obs32[rows]
        x = o + dx.to(torch.float32)
        after = advance(problem.team, x, rows) if self.reads_later_actions else None
        return self.of_actions(problem, policy(problem.team, x, rows), rows, after=after)

    @property
    def reads_later_actions(self) -> bool:
        return self.horizon > 1 or self.terminal is not None

    def of_actions(self, problem, actions, rows=None, after=None):
        """``F(a)``; ``after`` is the team one step later (as :meth:`TargetDistance.of_actions`'s)."""
        s = problem.state32 if rows is None else problem.state32[rows]
        team = _later_team(self, problem, rows, after) if self.reads_later_actions else None
        cols = problem.obs_columns
        vcols = _columns(problem.task, self.of)
        a = actions
        held = a[:, vcols]
        total = torch.zeros(a.shape[0], dtype=a.dtype, device=a.device)
        alive = torch.ones_like(total)
        g = float(self.gamma) if self.terminal is not None else 1.0
        for k in range(self.horizon):
            s = self.dynamics(s, a)
            r, healthy = self.reward.step(a, s)
            total = total + g**k * alive * r
            alive = alive * healthy
            if k + 1 < self.horizon or self.terminal is not None:
                x = s[:, cols]
                a = team(x)
                team = advance(team, x)
                if self.hold:
                    a = a.index_copy(1, torch.as_tensor(vcols, device=a.device), held)
        if self.terminal is not None:
            total = total + g**self.horizon * alive * self.terminal(s, a)
        return total - float(self.fall_value) * (1.0 - alive)

    def describe(self) -> dict[str, Any]:
        return {"objective": self.name, "agents": list(self.of), "steps": self.horizon, "hold": self.hold,
                "fall_value": float(self.fall_value), "sharpness": getattr(self.reward, "sharpness", None),
                "terminal": None if self.terminal is None else getattr(self.terminal, "path", "critic"),
                "gamma": float(self.gamma)}  # fmt: skip


@dataclass(frozen=True, eq=False)
class SimulatedReturn(_VictimsReturn, Objective):
    """The yardstick of :class:`PredictedReturn`: the same ``H``-step return, the victims holding
    their perturbed action (``hold``) or acting on the simulated observations, scored by the true
    MuJoCo step of each row's own episode (:class:`~cmba_opt.tasks.Simulator`: the full state
    saved, rolled out, restored). A stronger threat model (the attacker owns a simulator of the
    episode), not a default; forward-only (no gradient: a backend scores given starts, ``steps = 0``).

        f(dx) = R_H(o + dx) - fall_value * [the episode ends within H steps]
                [+ with a ``terminal`` critic, as :class:`PredictedReturn`'s: the rewards discounted by
                 ``gamma^(k-1)`` and ``gamma^H Q(s_H, a_{H+1})`` at the simulated state, if alive]."""

    name: ClassVar[str] = "simulated-return"
    differentiable: ClassVar[bool] = False
    simulators: tuple  # one Simulator per problem row
    of: tuple[int, ...]
    steps: int = 5
    hold: bool = True
    fall_value: float = 100.0
    terminal: torch.nn.Module | None = None  # a critic Q(s, a): the return beyond the horizon
    gamma: float = 0.99  # the discount, with a terminal critic

    def check(self, problem: ProblemData) -> None:
        super().check(problem)
        if len(self.simulators) != problem.batch:
            raise CmbaError(f"the simulated return has {len(self.simulators)} simulators, the problem {problem.batch} rows")

    def loss(self, problem, dx, rows=None):
        team, task = problem.team, problem.task
        idx = range(problem.batch) if rows is None else rows.tolist()
        with torch.no_grad():
            x = _policy_input(problem, dx.detach(), rows)
            first = policy(team, x, rows).double().cpu().numpy()
            later = advance(team, x, rows)  # a recurrent team's memory after the perturbed step, one row per x row
        sl = task.act_slices
        vcols = [c for i in self.of for c in range(sl[i].start, sl[i].stop)]

        def policy_of(j, held):
            now = {"team": rows_of(later, [j])}

            def act(obs, k):
                with torch.no_grad():
                    o = torch.as_tensor(obs[None], dtype=torch.float32, device=dx.device)
                    a = now["team"](o).double().cpu().numpy()[0]
                    now["team"] = advance(now["team"], o)
                if self.hold:
                    a[vcols] = held[vcols]
                return a
            return act

        out, tails = [], []
        if self.terminal is None:
            for j, r in enumerate(idx):
                ret, ended = self.simulators[r].rollout(first[j], policy_of(j, first[j]), self.horizon)
                out.append(ret - float(self.fall_value) * ended)
            return torch.as_tensor(out, dtype=torch.float64, device=dx.device)
        g = float(self.gamma)
        for j, r in enumerate(idx):
            ret, ended, last, nxt = self.simulators[r].rollout(first[j], policy_of(j, first[j]), self.horizon, gamma=g,
                                                               tail=True)  # fmt: skip
            out.append(ret - float(self.fall_value) * ended)
            if last is not None:
                tails.append((j, last, nxt))
        total = torch.as_tensor(out, dtype=torch.float64, device=dx.device)
        if tails:
            rows_alive = torch.as_tensor([j for j, _, _ in tails], device=dx.device)
            with torch.no_grad():
                q = self.terminal(torch.as_tensor(np.stack([t[1] for t in tails]), dtype=torch.float32, device=dx.device),
                                  torch.as_tensor(np.stack([t[2] for t in tails]), dtype=torch.float32, device=dx.device))
            total = total.index_add(0, rows_alive, g**self.horizon * q.double().reshape(-1))
        return total

    def describe(self) -> dict[str, Any]:
        return {"objective": self.name, "agents": list(self.of), "steps": self.horizon, "hold": self.hold,
                "fall_value": float(self.fall_value),
                "terminal": None if self.terminal is None else getattr(self.terminal, "path", "critic"),
                "gamma": float(self.gamma)}  # fmt: skip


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
    def differentiable(self) -> bool:  # type: ignore[override]
        return all(f.differentiable for _, f in self.terms)

    @property
    def horizon(self) -> int:
        return max(f.horizon for _, f in self.terms)

    def check(self, problem: ProblemData) -> None:
        for _, f in self.terms:
            f.check(problem)

    def loss(self, problem, dx, rows=None):
        return sum(float(w) * f.loss(problem, dx, rows) for w, f in self.terms)

    @property
    def reads_actions(self) -> bool:  # type: ignore[override]
        return all(f.reads_actions for _, f in self.terms)

    @property
    def reads_later_actions(self) -> bool:
        return any(f.reads_later_actions for _, f in self.terms)

    def of_actions(self, problem, actions, rows=None):
        return sum(float(w) * f.of_actions(problem, actions, rows) for w, f in self.terms)

    def describe(self) -> dict[str, Any]:
        return {"objective": self.name, "terms": [[float(w), f.describe()] for w, f in self.terms]}


# every single objective, by name (a WeightedSum is made of these)
OBJECTIVES: dict[str, type[Objective]] = {c.name: c for c in (TargetDistance, ActionDeviation, TeamValue, ActionMatch,
                                                               PredictedReturn, SimulatedReturn)}
