"""Attacks the evaluator can run, and one place that builds them by name."""

from __future__ import annotations

from cmba_opt.attacks.base import Attack, AttackStep, victim_columns, victim_mask
from cmba_opt.attacks.noise import GaussianNoise, NoAttack, NoiseAttack, UniformNoise
from cmba_opt.errors import CmbaError
from cmba_opt.tasks import TaskSpec

__all__ = [
    "Attack",
    "AttackStep",
    "GaussianNoise",
    "NoAttack",
    "NoiseAttack",
    "UniformNoise",
    "ATTACKS",
    "make_attack",
    "victim_columns",
    "victim_mask",
]

ATTACKS = ("none", "uniform", "gaussian", "uniform-raw", "gaussian-raw", "cmba", "adversarial-policy", "mad", "critic")
# the families that solve a problem each step and so report the predicted decrease the timed attack needs
TIMED_ATTACKS = ("cmba", "mad", "critic", "adversarial-policy")


def make_attack(
    name: str,
    task: TaskSpec,
    *,
    eps: float = 0.0,
    norm: object = "inf",
    victims: tuple[int, ...] = (0,),
    budget: str = "shared",
    team=None,
    dynamics=None,
    solver: str = "pgd",
    selection: str = "fixed",
    n_victims: int | None = None,
    solver_options: dict | None = None,
    adversary: str = "zoo",
    critic: str = "zoo",
    attack_options: dict | None = None,
    target: str | None = None,
    horizon: int = 1,
    fraction: float | None = None,
    timing: str = "decrease",
) -> Attack:
    """Build attack ``name`` (one of :data:`ATTACKS`) on ``task``; ``cmba`` needs ``team`` and ``dynamics``.

    ``adversarial-policy`` needs ``team`` and loads ``adversary`` (``zoo``: ``cmba_opt/zoo/<task>/adversary``,
    or a checkpoint path) for the seat of its one victim; ``critic`` needs ``team`` and loads ``critic``
    (``zoo`` or a checkpoint of ``cmba fit-critic``); the search options of these and of ``mad``
    (a pgd preset name, or overrides of the family's preset, :mod:`cmba_opt.solvers.presets`) come
    from ``attack_options``, never from the cmba ``solver_options``.
    ``target`` (cmba only): ``paper`` (Appendix A, the default) or ``KEY=VALUE`` pairs
    (:meth:`~cmba_opt.formulations.problems.Target.parse`); ``horizon``: the number of predicted
    steps the distance to it is summed over (1 = the paper's problem (1)). ``fraction`` (the families
    of :data:`TIMED_ATTACKS`): attack only that fraction of each episode's steps, chosen online by
    the predicted decrease of the attack's objective
    (:class:`~cmba_opt.attacks.timed.TimedAttack`; ``timing="random"`` chooses them blindly, the
    baseline); ``None`` attacks every step.
    """
    if fraction is not None:
        if name not in TIMED_ATTACKS:
            raise CmbaError(f"an attacked fraction chooses steps by the attack's predicted decrease of its objective: "
                            f"an option of {', '.join(TIMED_ATTACKS)}, not of {name!r}")  # fmt: skip
        from cmba_opt.attacks.timed import TimedAttack

        base = make_attack(name, task, eps=eps, norm=norm, victims=victims, budget=budget, team=team,
                           dynamics=dynamics, solver=solver, selection=selection, n_victims=n_victims,
                           solver_options=solver_options, adversary=adversary, critic=critic,
                           attack_options=attack_options, target=target, horizon=horizon)  # fmt: skip
        return TimedAttack(base, fraction, timing)
    if (target not in (None, "paper") or horizon != 1) and name != "cmba":
        raise CmbaError(f"a target state and its horizon are options of the cmba attack, not of {name!r}")
    if name == "none":
        return NoAttack(task)
    if name in ("uniform", "uniform-raw"):
        return UniformNoise(task, eps, victims, norm=norm, projected=not name.endswith("-raw"), budget=budget)
    if name in ("gaussian", "gaussian-raw"):
        return GaussianNoise(task, eps, victims, norm=norm, projected=not name.endswith("-raw"), budget=budget)
    if name == "cmba":
        from cmba_opt.attacks.cmba import CMBAAttack, check_state_map

        check_state_map(task)
        if team is None or dynamics is None:
            raise CmbaError("the cmba attack needs the team and a dynamics model")
        from cmba_opt.formulations.problems import Target

        return CMBAAttack(task, team, dynamics, eps, norm, solver=solver, selection=selection, victims=victims,
                          n_victims=n_victims, budget=budget, solver_options=solver_options,
                          target=Target.parse("paper" if target is None else target, task, int(horizon)))  # fmt: skip
    if name == "adversarial-policy":
        from cmba_opt.agents.adversary import load_adversary
        from cmba_opt.attacks.adversarial_policy import AdversarialPolicyAttack

        if team is None:
            raise CmbaError("the adversarial-policy attack needs the team (the victim's policy)")
        victims = task.check_victims(victims)
        if len(victims) != 1:
            raise CmbaError(f"the adversarial-policy attack perturbs exactly one victim, got victims {list(victims)}")
        adv = load_adversary(adversary, task, agent=victims[0])
        return AdversarialPolicyAttack(task, team, adv, eps, norm, victims=victims, budget=budget,
                                       options=attack_options)  # fmt: skip
    if name == "mad":
        from cmba_opt.attacks.mad import MADAttack

        if team is None:
            raise CmbaError("the mad attack needs the team (the victims' policies)")
        return MADAttack(task, team, eps, norm, victims=victims, budget=budget, options=attack_options)
    if name == "critic":
        from cmba_opt.agents.critic import load_critic
        from cmba_opt.attacks.critic import CriticAttack

        if team is None:
            raise CmbaError("the critic attack needs the team (the victims' policies)")
        return CriticAttack(task, team, load_critic(critic, task), eps, norm, victims=victims, budget=budget,
                            options=attack_options)  # fmt: skip
    raise CmbaError(f"unknown attack {name!r}: choose one of {', '.join(ATTACKS)}")
