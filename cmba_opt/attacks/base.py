"""What the evaluator calls each step: the Attack interface and the result of one step.

An attack sees a batch of the active episodes: the concatenated clean observations ``obs``
``(B, D)`` (agent slices from ``task.obs_slices``), the global states ``state`` ``(B, S)`` and, for
a recurrent team, the team's memory at these rows (``memory``, given data of the problem), and
returns an :class:`AttackStep` with the perturbation ``dx`` ``(B, D)`` and the victims it chose
``(B, n)``. The evaluator adds ``dx`` to the victims' observations only and re-measures every norm
itself. Stateful attacks (learned victim selection, adversarial policy) hold their state
explicitly; :meth:`Attack.reset` is called at the start of each batch of episodes. Attacks of
several cells that run in lockstep (:func:`cmba_opt.evaluation.evaluate_many`) may answer together
through :meth:`Attack.perturb_group` when their :meth:`Attack.batch_key` agree.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from cmba_opt.formulations.sets import ConstraintSet, check_eps, parse_norm
from cmba_opt.tasks import TaskSpec


@dataclass
class AttackStep:
    """One timestep's perturbation for a batch; ``objective`` and ``stats`` are optional."""

    dx: np.ndarray  # (B, D) float64
    victims: np.ndarray  # (B, n) bool
    objective: np.ndarray | None = None  # (B,) the attack's own objective at dx, if it has one
    stats: dict[str, np.ndarray] = field(default_factory=dict)  # solver stats, each (B,)


class Attack(ABC):
    """Base class: ``name``, the budget (``eps``, ``norm``, ``budget``) and ``perturb``; and what the
    family declares to the registry (:mod:`cmba_opt.attacks.registry`): the models it ``needs``, the
    settings it ``reads``, whether it is ``timed``-able, how it is created from settings and how a
    sweep cell of it is normalised."""

    name: str = "attack"
    needs: ClassVar[frozenset[str]] = frozenset()  # of team, dynamics, critic, adversary
    reads: ClassVar[frozenset[str]] = frozenset()  # AttackSettings beyond eps, norm, victims, budget
    timed: ClassVar[bool] = False  # reports stats["decrease"], the timed attack's criterion

    @classmethod
    def zoo_critic(cls, task: str, eps: float | None = None, norm: object = "inf",
                   victims: tuple[int, ...] | None = None) -> str:  # fmt: skip
        """The zoo stem ``--critic zoo`` names for this family on the task named ``task`` at budget
        ``eps`` on ``victims`` (``None``: the task's, whatever the budget or the victims): the clean
        team's ``critic`` (a family with another value to read overrides it)."""
        return "critic"

    @classmethod
    def is_zoo_critic(cls, task: str, spec: str, eps: float | None = None, norm: object = "inf",
                      victims: tuple[int, ...] | None = None) -> bool:  # fmt: skip
        """Whether critic ``spec``, a path, names this family's zoo critic file on the task named
        ``task`` at budget ``eps`` on ``victims`` (a cell then records it as ``zoo``: one file, one name)."""
        from cmba_opt.agents.zoo import ZOO_DIR
        from cmba_opt.nn import model_stem

        return model_stem(spec).resolve() == (ZOO_DIR / task / cls.zoo_critic(task, eps, norm, victims)).resolve()

    @classmethod
    def create(cls, task: TaskSpec, settings: Any, models: dict[str, Any]) -> Attack:
        """The attack of ``settings`` (an :class:`~cmba_opt.attacks.registry.AttackSettings`) with the
        loaded ``models`` (those of :attr:`needs`)."""
        raise NotImplementedError(f"{cls.__name__} is not a registered family")

    @classmethod
    def cell_config(cls, cell: dict[str, Any]) -> dict[str, Any]:
        """A sweep cell of this family (every grid key set), normalised: the keys it does not read are
        ``None`` / ``{}`` or left out, so cells stored before a key existed keep their hashes (the
        paper's target, horizon 1 and every step, fraction 1, are left out)."""
        c = dict(cell)
        if "critic" not in cls.needs or c.get("critic") in ("zoo", None) or cls.is_zoo_critic(c["task"], c["critic"], c.get("eps"), c.get("norm", "inf"), c.get("victims")):
            c.pop("critic", None)  # a critic named by the sweep is a cell's only when it is read, and is not the zoo's
        c["solver"] = c["selection"] = c["n_victims"] = None
        c["solver_options"] = {}
        c.pop("target"), c.pop("horizon")
        fraction, timing = float(c.pop("fraction")), c.pop("timing")
        opts = c.pop("attack_options", None)
        if opts and "attack_options" in cls.reads:
            c["attack_options"] = opts
        if cls.timed and fraction < 1.0:  # every step (1) is the plain cell: it keeps its hash
            c["fraction"], c["timing"] = fraction, timing
        return c

    @classmethod
    def settings_options(cls, cell: dict[str, Any]) -> Any:
        """The ``attack_options`` a planned cell of this family runs (the inverse of :meth:`cell_config`)."""
        return cell.get("attack_options")

    def __init__(self, task: TaskSpec, eps: float = 0.0, norm: object = "inf", budget: str = "shared") -> None:
        self.task = task
        self.eps = check_eps(eps)
        self.norm = parse_norm(norm)
        self.budget = budget
        self._obs_low, self._obs_high = task.obs_bounds()

    def reset(self, n_episodes: int, rng: np.random.Generator) -> None:  # noqa: B027 - optional hook
        """Called once before a batch of ``n_episodes`` episodes starts."""

    @abstractmethod
    def perturb(
        self, obs: np.ndarray, state: np.ndarray, rng: np.random.Generator, *, episodes: np.ndarray | None = None,
        memory: np.ndarray | None = None,
    ) -> AttackStep:
        """Perturbation for the batch; ``episodes`` are the indices of the active episodes, ``memory``
        ``(B, sum h_i)`` a recurrent team's memory at these rows (None for a feed-forward team): an
        attack through the team solves at it (``team.at(memory)``)."""

    def batch_key(self) -> Any:
        """Attacks with equal, non-None keys can answer one timestep together (:meth:`perturb_group`)."""
        return None

    @classmethod
    def perturb_group(
        cls, items: list[tuple[Attack, np.ndarray, np.ndarray, np.random.Generator, np.ndarray]]
    ) -> list[AttackStep]:
        """One step of several cells, ``items`` = ``(attack, obs, state, rng, episodes)`` each.

        The evaluator calls it for attacks of this class that share a :meth:`batch_key`; this default
        answers each cell alone, subclasses batch the work.
        """
        return [a.perturb(o, s, rng, episodes=ep) for a, o, s, rng, ep in items]

    def constraint_set(self, obs: np.ndarray, victims: np.ndarray) -> ConstraintSet:
        """C_t^p at these observations for this victim mask ``(B, n)``."""
        return ConstraintSet.build(
            obs, self._obs_low, self._obs_high, self.eps, self.norm, victims, self.task.obs_dims, self.budget
        )

    def config(self) -> dict[str, Any]:
        return {"attack": self.name, "eps": self.eps, "norm": self.norm, "budget": self.budget}


def solution_step(sol, objective, rows: slice, seconds_per_row: float) -> AttackStep:
    """The evaluator's view of rows ``rows`` of a solver's :class:`~cmba_opt.solvers.Solution` of a
    problem with objective ``objective``: ``dx``, the victims, the family's own quantity at the
    answer (:meth:`~cmba_opt.formulations.objectives.Objective.quantity`: MAD's deviation, not its
    negation) and per-row stats: ``solver_ms``, ``iterations``, ``objective_clean`` (the quantity
    at ``dx = 0``) and ``decrease`` (how far the answer lowers the minimised objective below
    ``dx = 0``, ``f(0) - f(dx) >= 0``: the timed attack's criterion)."""
    B = rows.stop - rows.start
    stats = {"solver_ms": np.full(B, 1000.0 * seconds_per_row), "iterations": sol.iterations[rows].astype(np.float64),
             "objective_clean": objective.quantity(sol.objective_clean[rows]),
             "decrease": sol.objective_clean[rows] - sol.objective[rows]}  # fmt: skip
    return AttackStep(sol.dx[rows], sol.victims[rows], objective.quantity(sol.objective[rows]), stats)


def victim_mask(task: TaskSpec, victims: tuple[int, ...], batch: int) -> np.ndarray:
    """``(batch, n)`` boolean mask with the given agent indices set."""
    m = np.zeros((batch, task.n_agents), dtype=bool)
    m[:, list(victims)] = True
    return m


def victim_columns(task: TaskSpec, mask: np.ndarray) -> np.ndarray:
    """Expand an agent mask ``(B, n)`` to the observation columns ``(B, D)``."""
    return np.repeat(mask, task.obs_dims, axis=1)
