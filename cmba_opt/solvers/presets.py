"""Named option sets of the ``pgd`` backend (presets are data, recorded in every cell's config).

A preset is applied on top of :data:`BASE`, the options every other option is measured against
(one start, constant step, no screening (``screen = None``), no ``patience``); user options are applied on top of the
preset. Solver options may be written as a preset name (``"paper"``), as a dict of options (on top
of the ``default`` preset), or as a dict with a ``"preset"`` key and overrides.

- ``paper``: the authors' run scripts (``pgd_solver=adam, pgd_lr=0.5, pgd_step=30,
  init_type=epsilon``): Adam with the absolute rate 0.5 from a random vertex ``eps * sign(u)``,
  K = 30 steps of eq. (3). Every paper table in ``docs/experiments.md`` before the solver issue
  was computed with it.
- ``default``: the engine's default for the cmba attack, chosen from the frontier of
  ``benchmarks/solvers.py`` (``docs/solvers.md``): 32 starts (vertices and uniform points) are
  screened by one step each, the best two go on for 29 more Adam steps with a cosine-decayed rate
  (``alpha = eps`` at the start). Trained
  tanh actors saturate, so most starts have a zero gradient and stop at once (that costs nothing),
  and on the rest the starts matter far more than the steps.
- ``default-l1``: the default for l1 budgets (``default`` resolves to it when the norm is 1): the
  l1-steepest rule (one coordinate of largest ``|g|`` per step, ``alpha = 0.5 eps``, cosine) over
  20 steps from the same 32 screened starts, best 2 kept. On Ant-4x2 at Table 2's eps 1.5-3 it
  reaches 0.84-0.89 of the reference against the Adam default's 0.51-0.76, at 2.1-2.4x the paper
  preset's time (``docs/solvers.md``): Adam's per-coordinate steps fight the l1 projection.
- ``default-target``: the default for linf budgets on the tasks of :data:`TASK_DEFAULTS` (Ant-4x2)
  since 2026-12-21: ``dx = 0`` and the starts that realise the 3 best target actions of a 7 x 7 grid
  over the victim's action box (``target_actions``), screened by value, the best one on for 20 Adam
  steps. On 100 Ant-4x2 states it reaches 0.977 / 0.978 of the reference at eps 0.075 / 0.1, where
  ``default-action`` reached 0.972 / 0.941 (``docs/solvers.md``). The experiments' stored Ant-4x2 cells
  ran ``default-action``, which their specs name (:data:`cmba_opt.report.specs.LEGACY_DEFAULT`).
- ``default-action``: the default for linf budgets on Ant-4x2 until 2026-12-21 (its actors do not saturate): 16 starts aimed in the victim's action space
  (``action_starts``, ``action_steps = 4``, :func:`cmba_opt.solvers.pgd.action_vertices`) and
  ``dx = 0``, screened by their values alone (``screen = 0``: no gradient), the best one on for
  20 cosine-decayed Adam steps. On the 200 Ant-4x2 states of ``cmba gap`` it reaches 0.995 /
  0.978 / 0.956 of the reference at eps 0.025 / 0.05 / 0.1 (a one-off run against the same kind of
  reference; ``cmba gap`` itself at eps 0.1: 0.957, the drawn-start default 0.944) at 1.0-1.2x the
  paper preset's ms per row (the drawn-start default: 3.1x), and the full Table 1 with it took
  49.5 min against the paper preset's 53.8 in one run (``docs/solvers.md``). On the cheetahs, whose
  actors saturate, a start aimed by a zero Jacobian is ``dx = 0``, and action starts reach 0.10-0.64
  of the reference at eps 0.05-0.2 on HalfCheetah-2x3: there the drawn, one-step-screened starts of ``default`` stay.
- ``default-action-l1``: the l1 default on Ant-4x2 (:data:`TASK_DEFAULTS_L1`): 32 action-space
  starts and ``dx = 0`` screened by value, the best 2 on for 20 cosine-decayed ``sparse`` steps
  (the gradient on the largest 20% of its coordinates, l1-normalised; after SLIDE). On 48 Ant-4x2
  states at Table 2's eps 1.5 / 2 / 2.5 it reaches 0.936 / 0.953 / 0.932 of the reference against
  ``default-l1``'s 0.823 / 0.853 / 0.889, at about the same time (``docs/solvers.md``). Still short
  of 0.95 at two of the four eps.
- ``default-target-l1``: the l1 default on Ant-4x2 since 2026-12-21 (:data:`TASK_DEFAULTS_L1`): ``dx = 0``
  and the starts that realise the 3 best target actions of a 7 x 7 grid over the victim's action box
  (``target_actions``, :func:`cmba_opt.solvers.pgd.target_action_starts`), screened by value, the
  best one on for 20 sparse steps. On 100 Ant-4x2 states at Table 2's eps it reaches 0.97-0.99 of the
  reference where ``default-action-l1`` reached 0.89-0.92 (``docs/solvers.md``).
- ``default-drawn``: the ``default`` options by a name that never resolves to another preset
  (``default`` on Ant-4x2 means ``default-action``; ``default-drawn`` is the drawn-start default there).
- ``mad``, ``critic``, ``action-match``: the search settings of MAD, the critic attack and Lin et
  al.'s inner problem (below) that the attack suite's cells ran, the families' defaults until
  2026-12-21 and the names the lookahead's candidates use.
- ``mad-l1``, ``critic-l1``, ``action-match-l1``: the families' defaults under an l1 budget
  (:data:`FAMILY_DEFAULTS`): the sparse l1 step (20% of the coordinates), 8 starts aimed
  in action space beside 16 (MAD) or 8 drawn starts, 30 cosine-decayed steps of eps / 3. On 100 Ant-4x2
  states at Table 2's eps 1.5-3 they reach 0.964-0.997, 0.966-0.996 and 0.992-1.000 of the reference
  at 1.6-2.8x cMBA's paper preset (the linf searches: 0.87-0.90, 0.86-0.93, 0.51-0.68;
  ``docs/solvers.md``).
- ``action-match-5``: the budget-aware adversary's realisation of its target (one solve per
  environment step of its training, and the same at attack time): 5 cosine-decayed steepest steps of
  0.5 eps from ``dx = 0``.
- ``mad-8x30``, ``critic-8x30``, ``action-match-30``: the same options as ``mad``, ``critic`` and
  ``action-match`` today, by names that keep them: the settings the families' stored cells ran
  (a cell of a family records its preset's options in ``attack_defaults`` unless it runs these).
- ``search-32x30``, ``search-64x15``, ``search-16x30``: the policy objectives' searches under linf
  (``docs/solvers.md``, rerun 2026-12-21 with steps relative to eps on 100 states per paper task and
  linf eps): 32 (64, 16) starts, 30 (15) cosine-decayed steepest steps of 0.5 eps, ties keep ``dx = 0``.
  ``search-32x30`` reaches 0.967-1.000 of the reference for MAD's objective and 0.960-1.000 for Lin
  et al.'s action match at 0.5-2.0x cMBA's paper preset; for the team value ``search-64x15`` reaches
  0.970-1.000 on Walker2d-2x3 and the cheetahs (1.2-2.8x; ``search-32x30`` misses HalfCheetah-2x3,
  0.88-0.92) and ``search-16x30`` 0.971-0.994 on Ant-4x2 (1.2-1.5x; 32 or 64 starts cost 2.9-4.6x there).
- ``mad-default``, ``critic-default``, ``action-match-default``: the families' defaults since
  2026-12-21, role names that resolve by norm and task (:data:`FAMILY_DEFAULTS`: ``search-32x30``,
  ``search-64x15`` (``search-16x30`` on Ant-4x2), ``search-32x30`` under linf; ``mad-l1``, ``critic-l1``,
  ``action-match-l1`` under l1). The attack suite's stored cells ran ``mad-8x30``, ``critic-8x30`` and
  ``action-match-30``, which its spec names (:data:`cmba_opt.report.specs.LEGACY_SEARCH`).
- ``reference``: the yardstick of ``cmba gap``, whose only job is to be hard to beat: 128 starts
  (vertices and uniform points, and the other backends' answers where the caller passes them)
  x 200 cosine-decayed steepest steps, the best iterate kept, rows stop when they cannot move
  or have not improved for 40 steps.
"""

from __future__ import annotations

from typing import Any

from cmba_opt.errors import CmbaError

BASE: dict[str, Any] = {
    "steps": 30,
    "update": "adam",
    "step": 0.1,
    "step_abs": None,
    "lr": 1e-2,
    "init": "zero",
    "restarts": 1,
    "restart_init": "random",
    "schedule": "constant",
    "patience": 0,
    "screen": None,
    "keep": 1,
    "seed": 0,
    "theta": None,
    "theta_lr": 1e-3,
    "action_starts": 0,
    "action_steps": 0,
    "coordinate_starts": 0,
    "target_actions": 0,
    "target_grid": 9,
    "match_steps": 15,
    "match_starts": 8,
    "prefer_zero": False,
    "sparse_share": 0.1,
    "incumbent_margin": 0.0,
    "zero_candidate": True,
}

# The exact key set of the paper's settings as cells recorded them before presets existed: the
# results store's config hashes of those cells depend on it, so it must not change.
PAPER: dict[str, Any] = {"update": "adam", "steps": 30, "step_abs": 0.5, "init": "sign"}

DEFAULT: dict[str, Any] = {
    "update": "adam",
    "step": 1.0,
    "steps": 30,
    "restarts": 32,
    "init": "sign",
    "restart_init": "mixed",
    "schedule": "cosine",
    "screen": 1,
    "keep": 2,
}

REFERENCE: dict[str, Any] = {
    "update": "steepest",
    "step": 0.5,
    "steps": 200,
    "restarts": 128,
    "init": "sign",
    "restart_init": "mixed",
    "schedule": "cosine",
    "patience": 40,
}

# the same 32 screened starts and 2 survivors, with the l1-steepest rule over 20 steps
DEFAULT_L1: dict[str, Any] = {**DEFAULT, "update": "steepest", "step": 0.5, "steps": 20}

# cMBA's answer inside Walker2d-2x3's strongest attack, whose other candidates cost about 5 ms per
# episode-step beside it: the default's screened starts and 2 survivors, 16 starts over 20 Adam steps
# (0.81x the default cMBA's cost per episode-step at eps 0.05, 0.97x at 0.2, where the ``default``
# candidate cost 1.14x; docs/experiments.md, "Walker2d-2x3's cost floor"). ``default-20`` (32 starts,
# 20 steps: 0.94-1.25x) names the measured, unshipped variant whose cells are in the store.
DEFAULT_16X20: dict[str, Any] = {**DEFAULT, "restarts": 16, "steps": 20}
DEFAULT_20: dict[str, Any] = {**DEFAULT, "steps": 20}

# dx = 0 and 16 starts aimed in action space, screened by value, the best one on for 20 of the default's Adam steps
DEFAULT_ACTION: dict[str, Any] = {**DEFAULT, "init": "zero", "restarts": 1, "action_starts": 16,
                                  "action_steps": 4, "screen": 0, "keep": 1, "steps": 20}  # fmt: skip

# Ant-4x2 under linf since 2026-12-21: dx = 0 and the starts that realise the 3 best target actions of a 7 x 7 grid
# over the victim's action box (instead of the 16 starts aimed along random action directions), the best one on
# for 20 of the default's Adam steps
DEFAULT_TARGET: dict[str, Any] = {**DEFAULT_ACTION, "action_starts": 0, "target_actions": 3, "target_grid": 7}

# The search settings of the model-free families, each a pgd preset of its objective (the attack
# draws the starts from the cell's generator, :func:`cmba_opt.solvers.pgd.draw_starts`):
# MAD: 8 starts, vertices and uniform points alternating from a vertex, 30 cosine-decayed steepest
# steps of 0.2 eps; the critic attack: the same from dx = 0 and then alternating; Lin et al.'s
# action match: 30 steepest steps of 0.2 eps from dx = 0. Ties keep dx = 0 (``prefer_zero``).
MAD: dict[str, Any] = {"update": "steepest", "steps": 30, "step": 0.2, "schedule": "cosine", "restarts": 8,
                       "init": "sign", "restart_init": "alternate", "prefer_zero": True}  # fmt: skip
CRITIC: dict[str, Any] = {**MAD, "init": "zero"}
# the critic attack's answer as one candidate of the lookahead: 2 starts (dx = 0, a vertex), 15 steps of 0.2 eps
CRITIC_2X15: dict[str, Any] = {**CRITIC, "restarts": 2, "steps": 15}
ACTION_MATCH: dict[str, Any] = {"update": "steepest", "steps": 30, "step": 0.2, "init": "zero", "prefer_zero": True}
# the policy objectives' frontier (benchmarks/solvers.py --frontier --objective ...; docs/solvers.md):
# 32 starts (vertices and uniform points), 30 cosine-decayed steepest steps of 0.5 eps, ties keep dx = 0
SEARCH_32X30: dict[str, Any] = {"update": "steepest", "steps": 30, "step": 0.5, "schedule": "cosine", "restarts": 32,
                                "init": "sign", "restart_init": "mixed", "prefer_zero": True}  # fmt: skip
# more starts, fewer steps (the team value on HalfCheetah-2x3, whose saturated actors leave most starts without a
# gradient), and fewer starts (the team value on Ant-4x2, whose critic pass is the dearest)
SEARCH_64X15: dict[str, Any] = {**SEARCH_32X30, "restarts": 64, "steps": 15}
SEARCH_16X30: dict[str, Any] = {**SEARCH_32X30, "restarts": 16}

# Ant-4x2 under l1: 32 starts aimed in action space and dx = 0, screened by value, the best 2 on for 20
# cosine-decayed sparse-l1 steps of 0.5 eps (the gradient on its largest 20% coordinates, l1-normalised)
DEFAULT_ACTION_L1: dict[str, Any] = {**DEFAULT_ACTION, "update": "sparse", "step": 0.5, "keep": 2, "action_starts": 32,
                                     "sparse_share": 0.2}  # fmt: skip

# the inner max of hardening's regulariser (cmba_opt.training.harden, SA-DDPG's): MAD's objective from a
# random vertex, 5 cosine-decayed steepest steps of 0.5 eps (one solve per actor update, on the batch)
SA_INNER: dict[str, Any] = {"update": "steepest", "steps": 5, "step": 0.5, "schedule": "cosine", "restarts": 1,
                            "init": "sign", "prefer_zero": True}  # fmt: skip

# the budget-aware adversary's realisation of its target in training and at attack time (cmba_opt.training.adversary):
# Lin et al.'s action match from dx = 0 in 5 cosine-decayed steepest steps of 0.5 eps (one solve per environment step)
ACTION_MATCH_5: dict[str, Any] = {"update": "steepest", "steps": 5, "step": 0.5, "schedule": "cosine", "init": "zero",
                                  "prefer_zero": True}  # fmt: skip

# Ant-4x2 under l1 since 2026-12-21: dx = 0 and the starts that realise the 3 best target actions of a 7 x 7
# grid over the victim's action box (each an action match of 8 starts aimed in action space x 15 steps),
# screened by value, the best one on for 20 cosine-decayed sparse-l1 steps of 0.5 eps
DEFAULT_TARGET_L1: dict[str, Any] = {**DEFAULT_ACTION_L1, "action_starts": 0, "target_actions": 3, "target_grid": 7,
                                     "keep": 1}  # fmt: skip

# The model-free families under an l1 budget (benchmarks/solvers.py --frontier --objective ... --norms 1;
# docs/solvers.md): the sparse l1 step of default-action-l1 (20% of the coordinates), 8 starts aimed in
# action space (4 ascent steps each) beside drawn starts (vertices and uniform points, from a vertex),
# 30 cosine-decayed steps of eps / 3, ties keep dx = 0; MAD's objective needs 16 drawn starts, the
# critic's and Lin et al.'s 8
_SEARCH_L1: dict[str, Any] = {"update": "sparse", "sparse_share": 0.2, "steps": 30, "step": 1 / 3, "schedule": "cosine",
                              "init": "sign", "restart_init": "mixed", "action_starts": 8, "action_steps": 4,
                              "prefer_zero": True}  # fmt: skip
MAD_L1: dict[str, Any] = {**_SEARCH_L1, "restarts": 16}
CRITIC_L1: dict[str, Any] = {**_SEARCH_L1, "restarts": 8}

# ``default-drawn`` names the ``default`` options where ``default`` itself resolves to another preset
# (the same dict, so a cell records the same ``solver_defaults`` under either name)
PRESETS: dict[str, dict[str, Any]] = {"paper": PAPER, "default": DEFAULT, "default-l1": DEFAULT_L1,
                                      "default-action": DEFAULT_ACTION, "default-target": DEFAULT_TARGET,
                                      "default-drawn": DEFAULT, "default-20": DEFAULT_20, "default-16x20": DEFAULT_16X20,
                                      "reference": REFERENCE, "mad": MAD, "critic": CRITIC,
                                      "action-match": ACTION_MATCH, "search-32x30": SEARCH_32X30, "critic-2x15": CRITIC_2X15,
                                      "default-action-l1": DEFAULT_ACTION_L1,
                                      "default-target-l1": DEFAULT_TARGET_L1, "sa-inner": SA_INNER,
                                      "action-match-5": ACTION_MATCH_5,
                                      "mad-l1": MAD_L1, "critic-l1": CRITIC_L1,
                                      "action-match-l1": CRITIC_L1, "search-64x15": SEARCH_64X15,
                                      "search-16x30": SEARCH_16X30,
                                      # the model-free families' defaults: role names that resolve by norm and
                                      # task (FAMILY_DEFAULTS), here with their linf meaning on most tasks
                                      "mad-default": SEARCH_32X30, "critic-default": SEARCH_64X15,
                                      "action-match-default": SEARCH_32X30,
                                      # the settings the families' stored cells ran, by names that keep them
                                      # when ``mad``, ``critic``, ``action-match`` move to other settings
                                      "mad-8x30": MAD, "critic-8x30": CRITIC, "action-match-30": ACTION_MATCH}  # fmt: skip

# The strongest attack (``--attack strongest``, issue 28): the lookahead's options
# (:data:`cmba_opt.attacks.lookahead.DEFAULTS`) per task, frozen from the 16-episode cells that decide
# (docs/experiments.md, "The strongest attack"); every other task and outside config takes ``"*"``.
# MAD's answer is the incumbent; the critic attack's answer (2 x 15 steps) and MAD's other local
# maxima are the other candidates, the 2 of them the critic values lowest scored beside MAD's by the
# model's 2-step return with the critic's value beyond it; another candidate replaces MAD's only when
# it scores lower by the margin (30 on Ant-4x2, where 10 kept a worse choice). On Walker2d-2x3,
# where cMBA beats MAD, cMBA's answer is a candidate too, under ``default-16x20`` (16 starts and 20 Adam
# steps: with ``default`` the attack cost more than the default cMBA, the floor). On HalfCheetah-6x1
# (above its step's range, eps 0.2) MAD's answer is the MAD family's own search (``search-32x30``, 32 starts of
# 0.5 eps steps) instead of the older ``mad`` (8 starts of 0.2 eps), which the MAD family beat there: its 6 cells
# moved by -75 return points on average, victim 4 significantly (-333 [-587, -80]; docs/experiments.md, "The
# clean-critic preset's MAD candidate").
_STRONGEST: dict[str, Any] = {"terminal": True, "fall_value": 0.0, "margin": 10.0, "horizon": 2, "vertices": 0,
                              "mad_starts": True, "critic_candidate": "critic-2x15", "screen": 2}  # fmt: skip
STRONGEST: dict[str, dict[str, Any]] = {
    "*": _STRONGEST,
    "Ant-4x2": {**_STRONGEST, "margin": 30.0},
    "Walker2d-2x3": {**_STRONGEST, "target_candidate": "default-16x20"},
    "HalfCheetah-6x1": {**_STRONGEST, "mad": "search-32x30"},
}


# The improvement step over MAD (docs/experiments.md, "The improvement step over MAD, and one Q^MAD per
# task"): with a critic of the team under MAD, conditioned on the cell (``cmba fit-critic --under mad
# --eps ... --victims each``; the zoo's ``critic-mad`` of a task, :data:`STEP_CRITIC`), the strongest
# attack is, per row, ``argmin Q^MAD(s, pi(o + dx))`` over MAD's answer (``search-32x30``) and its
# restarts' maxima. On HalfCheetah-2x3 the critic attack's answer on ``Q^MAD`` (the critic family's
# default search) is one more candidate; on HalfCheetah-6x1 and Ant-4x2 it was measured weaker and
# 2-3x dearer than the step without it (docs/experiments.md, "The step without the critic candidate").
_STEP: dict[str, Any] = {"score": "critic", "terminal": False, "vertices": 0, "mad": "search-32x30",
                         "mad_starts": True, "critic_candidate": False, "margin": 0.0}  # fmt: skip
STRONGEST_STEP: dict[str, dict[str, Any]] = {"*": _STEP,
                                             "HalfCheetah-2x3": {**_STEP, "critic_candidate": "search-64x15"}}
STEP_CRITIC = "critic-mad"  # the zoo stem of a task's conditioned critic under MAD
# The largest linf eps at which the zoo's ``--attack strongest`` is the step, per task where a larger one
# was measured weaker than the clean-critic preset (docs/experiments.md, "The step's range"): above it,
# where MAD already drives the team to its floor, ``Q^MAD``'s ranking of MAD-like candidates picks
# answers worse than MAD's own, and the strongest attack is :data:`STRONGEST` with the clean critic.
# Every other task, every other norm and a critic passed by path: the step at every eps.
STEP_EPS_MAX: dict[str, float] = {"HalfCheetah-6x1": 0.1, "Ant-4x2": 0.05}
# Above the range, single victims where the step without ``dx = 0`` (``zero=False``) was measured below
# both MAD and the clean-critic preset, per task, linf eps and victim seat (docs/experiments.md, "Ant-4x2's
# victim 1 above the range"): on Ant-4x2's agent 1 at 0.075 and 0.1 and agent 3 at 0.075, on the suite's
# reset seeds 0-15 and on held-out ones (cell seed 1); the same step was significantly worse on its
# victims 0 (0.075) and 2 (0.1), which keep the clean-critic preset.
_STEP_NO_ZERO: dict[str, Any] = {**_STEP, "zero": False}
STEP_AT: dict[str, dict[tuple[float, tuple[int, ...]], dict[str, Any]]] = {
    "Ant-4x2": {(0.075, (1,)): _STEP_NO_ZERO, (0.1, (1,)): _STEP_NO_ZERO, (0.075, (3,)): _STEP_NO_ZERO}}


def _step_at(task: str, eps: float | None, norm: object, victims) -> dict[str, Any] | None:
    """The :data:`STEP_AT` entry of the cell (task, linf ``eps``, ``victims``), or ``None``."""
    if eps is None or victims is None or str(norm) != "inf":
        return None
    vs = tuple(int(v) for v in victims)
    for (at, seats), opts in STEP_AT.get(task, {}).items():
        if abs(float(eps) - at) < 1e-12 and seats == vs:
            return opts
    return None


def step_covers(task: str, eps: float | None = None, norm: object = "inf", victims=None) -> bool:
    """Whether the zoo's strongest attack on ``task`` at budget ``eps`` (linf; ``None``: some budget) on
    ``victims`` is the improvement step where the task ships a ``Q^MAD`` (:data:`STEP_EPS_MAX`, and the
    cells of :data:`STEP_AT` above it)."""
    if eps is None or str(norm) != "inf" or task not in STEP_EPS_MAX:
        return True
    return float(eps) <= STEP_EPS_MAX[task] + 1e-12 or _step_at(task, eps, norm, victims) is not None


# Where every per-step choice measured loses to one family's own answer, the strongest attack is that
# answer alone, per task and linf eps: on Walker2d-2x3 at 0.1 cMBA's (``default``) answer, kept every
# step (docs/experiments.md, "Walker2d-2x3 at eps 0.1: the step over cMBA, and cMBA's answer alone"):
# the step over MAD, the step over cMBA (a ``Q^cMBA``, cMBA's answer the incumbent) and the
# clean-critic preset all chose worse answers there than cMBA's own.
_CMBA_ALONE: dict[str, Any] = {"score": "critic", "terminal": False, "vertices": 0, "mad": "", "mad_starts": False,
                               "critic_candidate": False, "screen": 0, "margin": 0.0, "target_candidate": "default",
                               "incumbent": "target", "zero": False}  # fmt: skip
STRONGEST_AT: dict[str, dict[float, dict[str, Any]]] = {"Walker2d-2x3": {0.1: _CMBA_ALONE}}


def strongest_alone(task: str, eps: float | None, norm: object = "inf") -> str | None:
    """The family whose answer alone the strongest attack is on the task named ``task`` at linf ``eps``
    (an entry of :data:`STRONGEST_AT` with cMBA's answer as its one candidate: ``"cmba"``), or ``None``
    where it chooses among candidates. A team trained against that family was trained against the
    strongest attack there too (:func:`cmba_opt.report.hardening.trained_against`)."""
    if eps is None or str(norm) != "inf":
        return None
    for at, opts in STRONGEST_AT.get(task, {}).items():
        if abs(float(eps) - at) < 1e-12 and opts.get("target_candidate") and not opts.get("mad") \
                and opts.get("critic_candidate") is False and not opts.get("vertices"):  # fmt: skip
            return "cmba"
    return None


def strongest_options(task: str, conditioned: bool = False, eps: float | None = None,
                      norm: object = "inf", victims=None) -> dict[str, Any]:  # fmt: skip
    """The lookahead options of the strongest attack on the task named ``task`` on ``victims``: at a
    linf ``eps`` of :data:`STRONGEST_AT` the one family's answer named there (whatever the critic);
    else the improvement step (:data:`STRONGEST_STEP`, or the cell's :data:`STEP_AT` entry) when its
    critic is conditioned on the attack cells (a ``Q^MAD``), else :data:`STRONGEST` (the critic of the
    clean team: its value beyond the model's 2-step return)."""
    if eps is not None and str(norm) == "inf":
        for at, opts in STRONGEST_AT.get(task, {}).items():
            if abs(float(eps) - at) < 1e-12:
                return dict(opts)
    at_cell = _step_at(task, eps, norm, victims) if conditioned else None
    if at_cell is not None:
        return dict(at_cell)
    table = STRONGEST_STEP if conditioned else STRONGEST
    return dict(table.get(task, table["*"]))


# The linf default per task where the frontier measured another preset better than ``default``
# (every other task, and every outside config, keeps ``default``).
TASK_DEFAULTS: dict[str, str] = {"Ant-4x2": "default-target"}
# the same for l1 budgets (measured on Ant-4x2 at Table 2's eps only; every other task keeps ``default-l1``)
TASK_DEFAULTS_L1: dict[str, str] = {"Ant-4x2": "default-target-l1"}
# the families' defaults (MAD, the critic attack, Lin et al.'s: their ``default_preset``), chosen on the policy
# objectives' frontier (docs/solvers.md): per norm, and per task where the task needs its own ("inf@TASK")
FAMILY_DEFAULTS: dict[str, dict[str, str]] = {
    "mad-default": {"inf": "search-32x30", "1": "mad-l1"},
    "critic-default": {"inf": "search-64x15", "inf@Ant-4x2": "search-16x30", "1": "critic-l1"},
    "action-match-default": {"inf": "search-32x30", "1": "action-match-l1"},
}


def resolve_preset(name: str, norm: object, task: str | None = None) -> str:
    """The preset ``name`` means under budget norm ``norm`` on the task named ``task``: ``default``
    is :data:`TASK_DEFAULTS_L1` of the task or ``default-l1`` for l1, :data:`TASK_DEFAULTS` of the task for linf, and
    ``default`` otherwise (l2 was not measured); a model-free family's default (``mad-default``,
    ``critic-default``, ``action-match-default``) is its preset of :data:`FAMILY_DEFAULTS` for the norm and
    task (l1 measured on Ant-4x2 at Table 2's eps); every other name is itself."""
    if name in FAMILY_DEFAULTS:  # l2 takes the linf choice (not measured)
        table, n = FAMILY_DEFAULTS[name], "1" if str(norm) == "1" else "inf"
        return table.get(f"{n}@{task}", table[n])
    if name != "default":
        return name
    if str(norm) == "1":
        return TASK_DEFAULTS_L1.get(task, "default-l1")
    if str(norm) == "inf" and task in TASK_DEFAULTS:
        return TASK_DEFAULTS[task]
    return name


def split_preset(options: str | dict[str, Any] | None) -> tuple[str, dict[str, Any]]:
    """``(preset name, overrides)`` of solver options written as a name, a dict, or a dict with ``"preset"``."""
    if options is None:
        return "default", {}
    if isinstance(options, str):
        name, rest = options, {}
    elif isinstance(options, dict):
        rest = dict(options)
        name = rest.pop("preset", "default")
    else:
        raise CmbaError(f"solver options must be a preset name or a JSON object, got {type(options).__name__}")
    if name not in PRESETS:
        raise CmbaError(f"unknown solver preset {name!r}: choose one of {', '.join(PRESETS)}")
    return str(name), rest


def pgd_options(options: str | dict[str, Any] | None) -> dict[str, Any]:
    """The complete ``pgd`` options of ``options``: :data:`BASE`, then the preset, then the overrides."""
    name, rest = split_preset(options)
    return {**BASE, **PRESETS[name], **rest}


def preset_named(defaults: dict[str, Any], norm: object = "inf", task: str | None = None) -> str:
    """The name of the preset whose options are ``defaults`` (a cell's recorded ``solver_defaults``)
    and that means itself under ``norm`` on ``task`` (:func:`resolve_preset`: the ``default``
    options of an Ant-4x2 cell are named ``default-drawn``, not ``default``, which means
    ``default-action`` there)."""
    for name, opts in PRESETS.items():
        if opts == defaults and resolve_preset(name, norm, task) == name:
            return name
    raise CmbaError(f"solver defaults {defaults} are no preset of this version ({', '.join(PRESETS)}); "
                    "the cell was planned by another version: plan the sweep again")  # fmt: skip


def attack_preset(solver: str, selection: str, options: str | dict[str, Any] | None,
                  norm: object = "inf", task: str | None = None) -> tuple[str | None, dict[str, Any]]:  # fmt: skip
    """``(preset, overrides)`` a cmba attack on the task named ``task`` runs with: the named preset
    (``default`` when none is named, :func:`resolve_preset` of it under ``norm`` on ``task``) for
    ``pgd``, none for the other backends. Learned selection (Algorithm 3, problem (7))
    runs one start whose ``theta`` carries over the timesteps, so the multi-start ``default`` does
    not apply there: its default (named or not) is the ``paper`` settings, and a multi-start preset
    named for it is an error."""
    named = isinstance(options, str) or (isinstance(options, dict) and "preset" in options)
    name, rest = split_preset(options)
    if solver != "pgd":
        if named:
            raise CmbaError(f"solver presets ({', '.join(PRESETS)}) are options of pgd, not of {solver!r}")
        return None, rest
    if selection == "learned":
        if name in ("default", "default-drawn") or not named:
            name = "paper"  # the engine's default for Algorithm 3 is the paper's single-start setting
        elif (starts := int(PRESETS[name].get("restarts", 1)) + int(PRESETS[name].get("action_starts", 0))) > 1:
            raise CmbaError(f"the {name!r} preset runs {starts} starts, but learned selection "
                            "(Algorithm 3) runs one start whose theta carries over: use 'paper' or 'default'")  # fmt: skip
        return name, rest
    return resolve_preset(name, norm, task), rest


def family_preset(options: str | dict[str, Any] | None, default: str, norm: object = "inf",
                  task: str | None = None) -> tuple[str, dict[str, Any]]:  # fmt: skip
    """``(preset name, overrides)`` of a model-free family's search options: a preset name, a dict of
    overrides of the family's ``default`` preset, or a dict with a ``"preset"`` key and overrides; the
    name as it resolves under ``norm`` on ``task`` (:func:`resolve_preset`: ``mad`` is ``mad-l1`` for l1)."""
    if options is None or isinstance(options, dict) and "preset" not in options:
        name, rest = default, dict(options or {})
    else:
        name, rest = split_preset(options)
    return resolve_preset(name, norm, task), rest


def family_options(options: str | dict[str, Any] | None, default: str, who: str, norm: object = "inf",
                   task: str | None = None) -> tuple[str, dict[str, Any]]:  # fmt: skip
    """``(preset, complete pgd options)`` of a model-free family's search (``who``: its name in the
    messages, :func:`family_preset` the forms); an unknown option is refused here, when the attack
    is built (the values are checked by :func:`cmba_opt.solvers.pgd.check_options`)."""
    name, rest = family_preset(options, default, norm, task)
    allowed = [k for k in BASE if k != "theta"]  # theta belongs to learned selection (problem (7))
    unknown = sorted(set(rest) - set(allowed))
    if unknown:
        raise CmbaError(f"{who} has no option {unknown[0]!r}; its options are the pgd options {', '.join(allowed)}")
    return name, {**BASE, **PRESETS[name], **rest}
