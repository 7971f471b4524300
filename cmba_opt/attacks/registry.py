"""The attack families, registered once: ``{name: class}``, and the one place that builds them.

Each family's class declares what it needs and reads (as cvxpy's solver classes declare their
capabilities):

- ``needs``: the models the caller loads and passes (``team``, ``dynamics``, ``critic``,
  ``adversary``; :func:`load_models` loads them from specs by this declaration);
- ``reads``: the :class:`AttackSettings` it takes beyond the budget and the victims (``solver``,
  ``selection``, ``n_victims``, ``solver_options``, ``target``, ``horizon`` for cMBA;
  ``attack_options`` for the model-free families); a setting given to a family that does not read
  it is an error, not silently dropped;
- ``timed``: whether it reports the decrease of its objective, so the timed attack
  (``fraction``, ``timing``) can run on it;
- ``create(task, settings, models)`` builds it, and ``cell_config(cell)`` normalises a sweep cell
  of it (the keys it does not read dropped, so a cell's hash names only what it ran).

:func:`make_attack`, the sweep (:mod:`cmba_opt.experiments.sweep`) and the CLI read this registry;
:data:`REGISTRY` is the only list of attack names.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

from cmba_opt.attacks.adversarial_policy import AdversarialPolicyAttack
from cmba_opt.attacks.base import Attack
from cmba_opt.attacks.cmba import CMBAAttack
from cmba_opt.attacks.critic import CriticAttack
from cmba_opt.attacks.lookahead import LookaheadAttack, StrongestAttack
from cmba_opt.attacks.mad import MADAttack
from cmba_opt.attacks.noise import GaussianNoise, GaussianNoiseRaw, NoAttack, UniformNoise, UniformNoiseRaw
from cmba_opt.attacks.timed import TIMINGS, TimedAttack
from cmba_opt.errors import CmbaError
from cmba_opt.tasks import TaskSpec

REGISTRY: dict[str, type[Attack]] = {
    "none": NoAttack,
    "uniform": UniformNoise,
    "gaussian": GaussianNoise,
    "uniform-raw": UniformNoiseRaw,
    "gaussian-raw": GaussianNoiseRaw,
    "cmba": CMBAAttack,
    "adversarial-policy": AdversarialPolicyAttack,
    "mad": MADAttack,
    "critic": CriticAttack,
    "lookahead": LookaheadAttack,
    "strongest": StrongestAttack,
}
ATTACKS: tuple[str, ...] = tuple(REGISTRY)
# the families that solve a problem each step and so report the decrease the timed attack needs
TIMED_ATTACKS: tuple[str, ...] = tuple(n for n, c in REGISTRY.items() if c.timed)
MODELS = ("team", "dynamics", "critic", "adversary")


@dataclass(frozen=True)
class AttackSettings:
    """What an attack is asked to do beyond its models: the budget ``||dx||_norm <= eps`` (shared or
    per agent), the victims, and the settings some families read (see the module docstring).
    ``fraction`` (``None``: every step) wraps the family in the timed attack."""

    eps: float = 0.0
    norm: object = "inf"
    victims: tuple[int, ...] = (0,)
    budget: str = "shared"
    solver: str = "pgd"
    selection: str = "fixed"
    n_victims: int | None = None
    solver_options: str | dict | None = None
    attack_options: str | dict | None = None
    target: str | None = None
    horizon: int = 1
    fraction: float | None = None
    timing: str = "decrease"

    def given(self) -> set[str]:
        """The settings that differ from their defaults (``target="paper"`` is the default target)."""
        return {f.name for f in fields(self) if getattr(self, f.name) != f.default
                and not (f.name == "target" and getattr(self, f.name) == "paper")}  # fmt: skip


def family(name: str) -> type[Attack]:
    """The class of attack family ``name``."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise CmbaError(f"unknown attack {name!r}: choose one of {', '.join(ATTACKS)}") from None


def make_attack(name: str, task: TaskSpec, *, team=None, dynamics=None, critic=None, adversary=None,
                **settings: Any) -> Attack:  # fmt: skip
    """Build attack ``name`` of :data:`REGISTRY` on ``task`` from loaded models (``team``,
    ``dynamics``, a :class:`~cmba_opt.agents.critic.Critic`, an
    :class:`~cmba_opt.agents.adversary.Adversary`: those of the family's ``needs``;
    :func:`load_models` loads them from specs) and :class:`AttackSettings` ``settings``.

    cMBA reads ``solver``, ``selection``, ``n_victims``, ``solver_options`` (a pgd preset name or
    JSON, :mod:`cmba_opt.solvers.presets`), ``target`` (``paper``, Appendix A, the default; or
    ``KEY=VALUE`` pairs, :meth:`~cmba_opt.formulations.problems.Target.parse`) and ``horizon`` (the
    predicted steps its distance is summed over; 1 = the paper's problem (1)); MAD, the critic
    attack and Lin et al.'s read ``attack_options`` (a pgd preset name, or overrides of the family's
    preset). ``fraction`` (the families of :data:`TIMED_ATTACKS`): attack only that fraction of each
    episode's steps, chosen online by the predicted decrease of the attack's objective
    (:class:`~cmba_opt.attacks.timed.TimedAttack`; ``timing="random"`` chooses them blindly, the
    baseline); ``None`` attacks every step.
    """
    cls = family(name)
    try:
        s = AttackSettings(**settings)
    except TypeError:
        known = ", ".join(f.name for f in fields(AttackSettings))
        bad = sorted(set(settings) - {f.name for f in fields(AttackSettings)})
        raise CmbaError(f"make_attack has no setting {bad[0]!r}; the settings are {known}") from None
    common = {"eps", "norm", "victims", "budget", "fraction", "timing"}
    stray = sorted(s.given() - common - set(cls.reads))
    if stray:
        readers = [n for n, c in REGISTRY.items() if stray[0] in c.reads]
        raise CmbaError(f"{stray[0]} is one of the options of the {', '.join(readers)} attack, not of {name!r}")
    models = {"team": team, "dynamics": dynamics, "critic": critic, "adversary": adversary}
    missing = [m for m in MODELS if m in cls.needs and models[m] is None]
    if missing:
        raise CmbaError(f"the {name} attack needs " + " and ".join(f"the {m} ({MODEL_HELP[m]})" for m in missing))
    for need in [m for m in MODELS if m in cls.needs]:
        if isinstance(models[need], str):
            raise CmbaError(f"the {name} attack takes a loaded {need}, not the spec {models[need]!r}: load it with "
                            "cmba_opt.attacks.load_models")  # fmt: skip
    if s.fraction is not None:
        if not cls.timed:
            raise CmbaError(f"an attacked fraction chooses steps by the attack's predicted decrease of its objective: "
                            f"an option of {', '.join(TIMED_ATTACKS)}, not of {name!r}")  # fmt: skip
        if s.timing not in TIMINGS:
            raise CmbaError(f"timing {s.timing!r} is not 'decrease' (the predicted decrease) or 'random'")
        return TimedAttack(cls.create(task, replace(s, fraction=None), models), s.fraction, s.timing)
    return cls.create(task, s, models)


MODEL_HELP = {
    "team": "the victims' policies",
    "dynamics": "a dynamics model: --dynamics zoo or a checkpoint of cmba fit-dynamics",
    "critic": "--critic zoo or a checkpoint of cmba fit-critic",
    "adversary": "--adversary zoo or a checkpoint of cmba train-adversary",
}


def load_models(name: str, task: TaskSpec, *, team=None, dynamics: str = "zoo", critic: str = "zoo",
                adversary: str = "zoo", victims: tuple[int, ...] = (0,), device: str | None = None,
                cache: dict | None = None, eps: float | None = None, norm: object = "inf") -> dict[str, Any]:  # fmt: skip
    """The models attack ``name`` needs (its class's ``needs``), loaded from their specs (``zoo`` or a
    checkpoint path) on ``device``, as keyword arguments of :func:`make_attack`; ``team`` is passed
    through (the caller loads it: it is evaluated too). The adversary is the one of the victim's
    seat (Lin et al. perturb exactly one victim). ``cache``, a dict, keeps each loaded model for the
    next call (one object per model, so attacks that batch by the models' identity can). ``eps`` and
    ``norm``, the budget the attack will run at, and ``victims`` pick the family's zoo critic where it
    depends on them (:meth:`~cmba_opt.attacks.base.Attack.zoo_critic`; ``None``: the task's)."""
    cls = family(name)
    cache = {} if cache is None else cache
    out: dict[str, Any] = {"team": team}

    def once(key: tuple, load):
        if key not in cache:
            cache[key] = load()
        return cache[key]

    if "dynamics" in cls.needs:
        from cmba_opt.dynamics import load_dynamics

        out["dynamics"] = once(("dynamics", dynamics), lambda: load_dynamics(dynamics, task, device=device))
    if "critic" in cls.needs:
        from cmba_opt.agents.critic import load_critic

        stem = cls.zoo_critic(task.name, eps, norm, victims) if critic == "zoo" else None
        out["critic"] = once(("critic", critic, stem), lambda: load_critic(critic, task, stem or "critic"))
    if "adversary" in cls.needs:
        from cmba_opt.agents.adversary import load_adversary

        victims = task.check_victims(victims)
        if len(victims) != 1:
            raise CmbaError(f"the {name} attack perturbs exactly one victim, got victims {list(victims)}")
        out["adversary"] = once(("adversary", adversary, victims[0]),
                                lambda: load_adversary(adversary, task, agent=victims[0]))  # fmt: skip
    return out
