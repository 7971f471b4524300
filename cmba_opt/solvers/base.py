"""The solver contract: one :class:`Solver` class per backend, one :class:`Solution` type.

A backend declares what it solves as class attributes (``problems``, ``norms``, ``objectives``: the
objective families of :mod:`cmba_opt.formulations.objectives` it takes, :data:`ALL_OBJECTIVES` for
a backend that only evaluates the objective in torch), its options with defaults (``options``),
and implements ``_solve``. A backend asked for an objective it does not take is refused with one
line naming both (:meth:`Solver.check_objective`, also for attacks to call when they are built). :meth:`Solver.solve` rejects unknown options
(naming the solver and the option), times the call, and then re-checks every answer outside the
backend: a row whose answer is not finite, or (problems (5)/(7)) does not perturb exactly ``n_a``
agents, is ``failed`` and gets ``dx = 0``; the violation of the constraint set is measured and an
infeasible answer is projected back onto the set (status ``repaired``, and ``extra["repaired"]``);
the objective is recomputed with :meth:`AttackProblem.value`, and so is its value at
``dx = 0`` (``objective_clean``). A backend that solves one-step
targets only (``multi_step = False``) is refused a target horizon ``T > 1`` here, with its own
reason when it gives one (``multi_step_refusal``).
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch

from cmba_opt.errors import CmbaError
from cmba_opt.formulations.objectives import OBJECTIVES
from cmba_opt.formulations.problems import AttackProblem
from cmba_opt.formulations.sets import FEAS_TOL

# The shared status set.
OPTIMAL = "optimal"  # certified global optimum (of the problem the backend solves)
SOLVED = "solved"  # a local optimum / KKT point to tolerance
MAX_ITER = "max_iter"  # stopped at the iteration limit (PGD always ends here: it runs K steps)
INACCURATE = "inaccurate"  # solved to a relaxed tolerance
REPAIRED = "repaired"  # the backend's point was infeasible and was projected onto the set
FAILED = "failed"  # the backend failed; dx = 0 is returned
STATUSES = (OPTIMAL, SOLVED, MAX_ITER, INACCURATE, REPAIRED, FAILED)

# every objective family: what a backend declares when it only evaluates the objective (and its gradient) in torch
ALL_OBJECTIVES: frozenset[str] = frozenset(OBJECTIVES)


@dataclass
class Solution:
    """A backend's answer for a batch, re-checked (see module docstring)."""

    solver: str
    dx: np.ndarray  # (B, D) float64
    objective: np.ndarray  # (B,) recomputed outside the solver
    objective_clean: np.ndarray  # (B,) the objective at dx = 0
    status: np.ndarray  # (B,) of STATUSES
    iterations: np.ndarray  # (B,)
    wall_time: float  # seconds for the whole batch
    violation: np.ndarray  # (B,) of the returned dx (0 when feasible)
    victims: np.ndarray  # (B, n) bool: the agents the answer perturbs (or may perturb)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def batch(self) -> int:
        return int(self.dx.shape[0])


class Solver(ABC):
    """Base class of every backend (see module docstring)."""

    name: ClassVar[str] = "solver"
    problems: ClassVar[frozenset[str]] = frozenset()
    norms: ClassVar[frozenset] = frozenset({1, 2, "inf"})
    objectives: ClassVar[frozenset[str]] = frozenset({"target"})  # the objective families it takes
    options: ClassVar[dict[str, Any]] = {}
    multi_step: ClassVar[bool] = False  # solves targets with a horizon T > 1 (the objective through T model steps)
    # why a one-step backend refuses T > 1 and what to use instead (None: the generic advice to use pgd)
    multi_step_refusal: ClassVar[str | None] = None
    multi_start: ClassVar[bool] = False  # takes several starts at once: ``initial`` of shape (S, B, D)
    needs_exportable: ClassVar[bool] = False  # writes the actors into its own model: only the engine's MLPs

    @classmethod
    def is_installed(cls) -> bool:
        return True

    def can_solve(self, problem: AttackProblem) -> bool:
        return (problem.kind in self.problems and problem.norm in self.norms
                and problem.objective.kinds <= self.objectives)  # fmt: skip

    @classmethod
    def check_team(cls, team) -> None:
        """Refuse a team this backend cannot take (called when an attack is built, before any work)."""
        if cls.needs_exportable and not getattr(team, "exportable", True):
            raise CmbaError(f"the {cls.name} backend writes the actors into its own model and needs the engine's MLP "
                            "actors; this team's are other torch modules (or recurrent): use the pgd backend")  # fmt: skip

    @classmethod
    def check_objective(cls, kinds: frozenset[str] | set[str], why: str = "") -> None:
        """Refuse objective families ``kinds`` this backend does not take, in one line."""
        missing = sorted(set(kinds) - cls.objectives)
        if missing:
            takes = ", ".join(sorted(cls.objectives))
            raise CmbaError(f"solver {cls.name!r} does not take the {missing[0]!r} objective (it takes: {takes}){why}; "
                            "use solver 'pgd', which takes every objective")  # fmt: skip

    def solve(self, problem: AttackProblem, *, initial: np.ndarray | None = None, **options: Any) -> Solution:
        unknown = sorted(set(options) - set(self.options))
        if unknown:
            raise CmbaError(
                f"solver {self.name!r} has no option {unknown[0]!r}; its options are {', '.join(sorted(self.options))}"
            )
        if not self.is_installed():
            raise CmbaError(f"solver {self.name!r} is not installed (its Python package is missing)")
        self.check_objective(problem.objective.kinds)
        if not self.can_solve(problem):
            raise CmbaError(f"solver {self.name!r} cannot solve a {problem.kind} problem with norm {problem.norm}")
        if problem.objective.horizon > 1 and not self.multi_step:
            why = self.multi_step_refusal or "use solver 'pgd' for a horizon > 1"
            raise CmbaError(f"solver {self.name!r} solves one-step targets only (this target's horizon is "
                            f"{problem.objective.horizon}); {why}")  # fmt: skip
        if initial is not None:
            initial = np.asarray(initial, dtype=np.float64)
            multi = self.multi_start and initial.ndim == 3 and initial.shape[0] >= 1
            if initial.shape[-2:] != problem.obs.shape or not (initial.ndim == 2 or multi):
                want = f"{problem.obs.shape}" + (f" or (S, *{problem.obs.shape}) for S starts" if self.multi_start else "")
                raise CmbaError(f"initial point has shape {initial.shape}, expected {want}")
        opts = {**self.options, **options}
        t0 = time.perf_counter()
        raw = self._solve(problem, initial, opts)
        wall = time.perf_counter() - t0
        return self._finalize(problem, raw, wall)

    @abstractmethod
    def _solve(self, problem: AttackProblem, initial: np.ndarray | None, opts: dict[str, Any]) -> dict[str, Any]:
        """Return a dict with ``dx`` ``(B, D)``, ``status`` ``(B,)``, ``iterations`` ``(B,)``, optional
        ``victims`` ``(B, n)`` and ``extra``."""

    def _finalize(self, problem: AttackProblem, raw: dict[str, Any], wall: float) -> Solution:
        dx = np.asarray(raw["dx"], dtype=np.float64).copy()
        status = np.asarray(raw["status"], dtype=object).copy()
        # the answer's victims, never outside the problem's own mask
        own = problem.cset.to("cpu")  # the answer is checked on the CPU in float64, whatever device solved it
        victims = np.asarray(raw.get("victims", own.victims.numpy()), dtype=bool) & own.victims.numpy()
        n_victims = getattr(problem, "n_victims", None)
        if problem.kind != "fixed" and n_victims is not None:
            status[victims.sum(1) != n_victims] = FAILED  # problem (5)/(7) answers perturb exactly n_a agents
        status[~np.all(np.isfinite(dx), axis=1)] = FAILED
        failed = status == FAILED
        dx[failed] = 0.0  # a failed answer is no attack
        cols = np.repeat(victims, problem.task.obs_dims, axis=1)
        dx[~cols] = 0.0
        cset = own.restrict(victims)
        viol = cset.violation(torch.from_numpy(dx)).numpy()
        tol = FEAS_TOL * np.maximum(problem.eps, 1.0)
        repaired = viol > tol
        if np.any(repaired):
            rows = torch.from_numpy(np.flatnonzero(repaired))
            dx[repaired] = cset.subset(rows).project(torch.from_numpy(dx[repaired])).numpy()
            status[repaired & ~failed] = REPAIRED
            viol = cset.violation(torch.from_numpy(dx)).numpy()
        extra = dict(raw.get("extra", {}))
        extra["repaired"] = repaired
        return Solution(
            solver=self.name,
            dx=dx,
            objective=problem.value(dx),
            objective_clean=problem.clean_value(),
            status=status,
            iterations=np.asarray(raw.get("iterations", np.zeros(problem.batch)), dtype=np.int64),
            wall_time=wall,
            violation=viol,
            victims=victims,
            extra=extra,
        )
