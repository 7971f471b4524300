"""An attack family that is one objective on problem (1)/(2): the base of MAD, the critic attack and
Lin et al.'s attack.

At every step the family builds the :class:`~cmba_opt.formulations.problems.FixedVictimProblem`
of the batch with its own objective (:meth:`ObjectiveAttack.objective`, from
:mod:`cmba_opt.formulations.objectives`) on the victims' budget set ``C_t^p`` and hands it to a
solver backend by name, so its answer is re-checked by the solver base like cMBA's and reports its
clean objective; the family has no loop of its own. Its search settings are a named ``pgd``
preset (:mod:`cmba_opt.solvers.presets`: ``mad``, ``critic``, ``action-match``) with the user's
overrides on top; the drawn starts come from the cell's generator
(:func:`cmba_opt.solvers.pgd.draw_starts`), so a row's answer does not depend on the rows beside it.
"""

from __future__ import annotations

import time
from abc import abstractmethod
from typing import Any, ClassVar

import numpy as np

from cmba_opt.agents.team import bind
from cmba_opt.attacks.base import Attack, AttackStep, solution_step, victim_mask
from cmba_opt.errors import CmbaError
from cmba_opt.formulations.objectives import Objective
from cmba_opt.formulations.problems import FixedVictimProblem
from cmba_opt.solvers import get_solver
from cmba_opt.solvers.pgd import check_options, draw_starts
from cmba_opt.solvers.presets import family_options, family_preset
from cmba_opt.tasks import TaskSpec


class ObjectiveAttack(Attack):
    """See module docstring. Subclasses set ``name``, ``objectives`` (the families of their
    objective), ``default_preset`` and implement :meth:`objective`."""

    objectives: ClassVar[frozenset[str]] = frozenset()
    default_preset: ClassVar[str] = "mad-default"
    # the preset the family's cells ran before cells recorded it (those cells have no ``attack_defaults``)
    legacy_preset: ClassVar[str] = "mad-8x30"
    needs: ClassVar[frozenset[str]] = frozenset({"team"})
    reads: ClassVar[frozenset[str]] = frozenset({"attack_options"})
    timed: ClassVar[bool] = True
    gradient_refusal: ClassVar[str] = "the attack descends through the victims' policies"  # why it needs gradients

    def __init__(self, task: TaskSpec, team, eps: float, norm: object = "inf", *, victims: tuple[int, ...] = (0,),
                 budget: str = "shared", solver: str = "pgd",
                 options: str | dict[str, Any] | None = None) -> None:  # fmt: skip
        super().__init__(task, eps=eps, norm=norm, budget=budget)
        if not getattr(team, "differentiable", True):
            raise CmbaError(f"{self.gradient_refusal}, and this team's actions carry no gradient "
                            "(a detached or non-torch policy): use the uniform or gaussian attacks")  # fmt: skip
        self.team = team
        self.victims = task.check_victims(victims)
        self.solver = get_solver(solver)
        self.solver.check_team(team)
        self.solver.check_objective(self.objectives, f" (the {self.name} attack's objective)")
        self.solver_name = solver
        if solver == "pgd":
            self.preset, self.options = family_options(options, self.default_preset, self.name, self.norm, task.name)
            check_options(self.options, self.name)
        else:
            if options:
                raise CmbaError(f"the {self.name} attack's search options are pgd options; solver {solver!r} takes none")
            self.preset, self.options = None, {}

    @classmethod
    def cell_config(cls, cell: dict[str, Any]) -> dict[str, Any]:
        """A cell of this family records the search it runs as cMBA's record their preset: the
        preset's options in ``attack_defaults`` (a change of them is another cell) and the user's
        overrides in ``attack_options``; a cell that runs :attr:`legacy_preset` records neither, so
        the cells stored before presets were recorded keep their hashes (and their meaning)."""
        from cmba_opt.solvers.presets import PRESETS

        c = super().cell_config(cell)
        opts = c.pop("attack_options", None)
        norm, task = c.get("norm", "inf"), c.get("task")
        check_options(family_options(opts, cls.default_preset, cls.name, norm, task)[1], cls.name)  # refused when planned
        name, rest = family_preset(opts, cls.default_preset, norm, task)
        if PRESETS[name] != PRESETS[cls.legacy_preset]:
            c["attack_defaults"] = PRESETS[name]
        if rest:
            c["attack_options"] = rest
        return c

    @classmethod
    def settings_options(cls, cell: dict[str, Any]) -> dict[str, Any]:
        """The ``attack_options`` a planned cell of this family runs (the inverse of :meth:`cell_config`)."""
        from cmba_opt.solvers.presets import preset_named

        defaults = cell.get("attack_defaults")
        name = preset_named(defaults, cell["norm"], cell["task"]) if defaults else cls.legacy_preset
        return {"preset": name, **(cell.get("attack_options") or {})}

    @classmethod
    def create(cls, task, settings, models) -> ObjectiveAttack:
        return cls(task, models["team"], settings.eps, settings.norm, victims=settings.victims, budget=settings.budget,
                   options=settings.attack_options)  # fmt: skip

    @abstractmethod
    def objective(self, obs: np.ndarray, state: np.ndarray) -> Objective:
        """The family's objective for this batch of clean observations and states."""

    def problem(self, obs: np.ndarray, state: np.ndarray, memory: np.ndarray | None = None,
                objective: Objective | None = None) -> FixedVictimProblem:  # fmt: skip
        """This step's problem (1)/(2) for clean ``obs`` ``(B, D)`` and ``state`` ``(B, S)`` (and a
        recurrent team's ``memory``): the family's objective (or ``objective``) on the victims' budget
        set (``problem.value(dx)`` scores any ``dx``; ``problem.objective.quantity`` turns it into the
        family's own quantity)."""
        return FixedVictimProblem.build(self.task, bind(self.team, memory), None, obs, state, eps=self.eps, norm=self.norm,
                                        victims=victim_mask(self.task, self.victims, obs.shape[0]), budget=self.budget,
                                        objective=self.objective(obs, state) if objective is None else objective)  # fmt: skip

    def perturb(self, obs, state, rng, *, episodes=None, memory=None) -> AttackStep:
        t0 = time.perf_counter()
        return self.solve(self.problem(obs, state, memory), obs.shape[0], rng, t0)

    def solve(self, problem: FixedVictimProblem, rows: int, rng: np.random.Generator, t0: float | None = None) -> AttackStep:
        """The family's answer to ``problem`` of ``rows`` rows: its backend under its search settings,
        the starts drawn from ``rng``; ``t0`` (a ``perf_counter`` reading) times it per row."""
        initial = draw_starts(self.options, rows, self.task.obs_dim, self.eps, rng) if self.solver_name == "pgd" else None
        sol = self.solver.solve(problem, initial=initial, **self.options)
        seconds = 0.0 if t0 is None else (time.perf_counter() - t0) / rows
        return solution_step(sol, problem.objective, slice(0, rows), seconds)

    def config(self) -> dict[str, Any]:
        return {**super().config(), "victims": list(self.victims), "solver": self.solver_name,
                "solver_preset": self.preset,
                "options": {k: v for k, v in self.options.items() if k != "theta"}}  # fmt: skip
