"""Regression test on optimality gaps: the default solver keeps its share of the reference decrease.

The fixture (``tests/data/reference_objectives.*``, written by ``make_reference_fixture.py`` beside
it) holds real states of every paper task on which the reference solve decreases problem (1)
(linf, eps 0.1, victim agent 0, the paper's target), with ``f_0`` and the reference's objective
``f_ref``. The engine's ``default`` preset (as it resolves on each task: ``default-target`` on
Ant-4x2) must reach ``SHARE`` of the total reference decrease,
``sum (f_0 - f) / sum (f_0 - f_ref)``, on every task. A weakened solver (one start, the solver's
neutral options) must fail the same check: that is what shows the test can fail.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

from cmba_opt.agents import load_agents
from cmba_opt.dynamics import load_dynamics
from cmba_opt.experiments.gap import decrease_shares
from cmba_opt.experiments.sweep import model_id
from cmba_opt.formulations.problems import FixedVictimProblem
from cmba_opt.solvers import get_solver
from cmba_opt.solvers.pgd import action_directions, action_vertices, initial_point
from cmba_opt.solvers.presets import pgd_options, resolve_preset
from cmba_opt.tasks import PAPER_TASKS, get_task

FIXTURE = Path(__file__).parent / "data" / "reference_objectives"
# The agreed floor: on these states (every one moves) the default reaches 0.97-1.00 of the
# reference; 0.9 leaves room for float32 rounding on other CPUs and fails any solver that loses a
# tenth of the decrease (one zero start reaches 0.57-0.82 of it, the paper settings 0.48-0.87).
SHARE = 0.9
# the default's rule from one zero start (no drawn, action-space, coordinate or target-action starts)
WEAKENED = {"restarts": 1, "screen": None, "init": "zero", "action_starts": 0, "coordinate_starts": 0,
            "target_actions": 0}


@pytest.fixture(scope="module")
def fixture():
    meta = json.loads(FIXTURE.with_suffix(".json").read_text())
    return meta, load_file(str(FIXTURE.with_suffix(".safetensors")))


def _problem(fixture, name: str) -> FixedVictimProblem:
    meta, data = fixture
    task = get_task(name)
    for kind in ("agents", "dynamics"):
        if model_id(kind, "zoo", name) != meta["tasks"][name][kind]:
            pytest.fail(f"the zoo {kind} of {name} changed since the fixture was made: "
                        "run python tests/data/make_reference_fixture.py")  # fmt: skip
    team, dyn = load_agents("zoo", task), load_dynamics("zoo", task)
    obs, st = data[f"{name}/obs"], data[f"{name}/state"]
    return FixedVictimProblem.build(task, team, dyn, obs, st, eps=meta["eps"], norm=meta["norm"],
                                    victims=tuple(meta["victims"]))  # fmt: skip


def _default(fixture, name: str) -> str:
    return resolve_preset("default", fixture[0]["norm"], name)


def _share(fixture, name: str, options) -> float:
    meta, data = fixture
    prob = _problem(fixture, name)
    f0 = prob.clean_value()
    np.testing.assert_allclose(f0, data[f"{name}/f0"], rtol=1e-5)  # the same problem as when it was made
    sol = get_solver("pgd").solve(prob, **pgd_options(options))
    return decrease_shares(f0, sol.objective, np.minimum(data[f"{name}/f_ref"], sol.objective))["share_of_reference"]


@pytest.mark.parametrize("name", PAPER_TASKS)
def test_default_keeps_its_share_of_the_reference_decrease(fixture, name):
    share = _share(fixture, name, _default(fixture, name))
    assert share >= SHARE, f"{name}: the default solver reaches {share:.3f} of the reference decrease (< {SHARE})"


@pytest.mark.parametrize("name", PAPER_TASKS)
def test_a_weakened_solver_fails_the_check(fixture, name):
    assert _share(fixture, name, {"preset": _default(fixture, name), **WEAKENED}) < SHARE
    assert _share(fixture, name, "paper") < SHARE  # the paper's settings are weaker too


def test_l1_budgets_get_the_l1_default_and_it_beats_adam_there():
    """``default`` means ``default-l1`` under an l1 budget (attack, sweep, gap), ``default-target-l1``
    on Ant-4x2; on real Ant-4x2 states at Table 2's eps 2.0 the l1-steepest rule finds clearly more
    decrease than the linf default's Adam rule (0.85 against 0.63 of the reference on 48 states,
    ``docs/solvers.md``), Ant's action starts with sparse l1 steps more again, and the starts that
    realise the best target actions more than those (1.06-1.22x over seeds 0-2 of these 32 states)."""
    from cmba_opt.attacks import make_attack
    from cmba_opt.experiments.gap import sample_states
    from cmba_opt.experiments.sweep import cells
    from cmba_opt.solvers.presets import DEFAULT, DEFAULT_L1, DEFAULT_TARGET, DEFAULT_TARGET_L1

    task = get_task("Ant-4x2")
    team, dyn = load_agents("zoo", task), load_dynamics("zoo", task)
    assert make_attack("cmba", task, eps=2.0, norm=1, team=team, dynamics=dyn).config()["solver_preset"] == "default-target-l1"
    assert make_attack("cmba", task, eps=0.1, team=team, dynamics=dyn).config()["solver_preset"] == "default-target"
    walker = get_task("Walker2d-2x3")
    assert make_attack("cmba", walker, eps=0.1, team=load_agents("zoo", walker), dynamics=load_dynamics("zoo", walker)
                       ).config()["solver_preset"] == "default"  # fmt: skip
    spec = {"sweep": {"solver_options": "default"},
            "grid": [{"tasks": ["Ant-4x2", "Walker2d-2x3"], "attacks": ["cmba"], "norms": [1, "inf"], "eps": [0.1]}]}
    want = {("Ant-4x2", "1"): DEFAULT_TARGET_L1, ("Ant-4x2", "inf"): DEFAULT_TARGET, ("Walker2d-2x3", "1"): DEFAULT_L1,
            ("Walker2d-2x3", "inf"): DEFAULT}  # fmt: skip
    assert {(c["task"], c["norm"]): c["solver_defaults"] for c in cells(spec)} == want
    obs, st = sample_states(task, team, 32, seed=0, episodes=2)  # 1.29x here; 1.29-1.43x over the seeds tried
    prob = FixedVictimProblem.build(task, team, dyn, obs, st, eps=2.0, norm=1, victims=(0,))
    f0 = prob.clean_value()
    gain = {p: float((f0 - get_solver("pgd").solve(prob, **pgd_options(p)).objective).sum())
            for p in ("default-drawn", "default-l1", "default-action-l1", "default-target-l1")}  # fmt: skip
    assert gain["default-l1"] > 1.15 * gain["default-drawn"] > 0, gain
    assert gain["default-action-l1"] > 1.1 * gain["default-l1"], gain  # 1.23x on these 32 states
    assert gain["default-target-l1"] > 1.03 * gain["default-action-l1"], gain  # 1.06x on these 32 states


def test_the_model_free_families_get_their_l1_presets_and_they_find_more_there():
    """Under an l1 budget MAD, the critic attack and Lin et al.'s attack run ``mad-l1``, ``critic-l1`` and
    ``action-match-l1`` (the attack, its sweep cell, ``cmba gap``'s resolution), under linf the frontier's
    searches (``search-16x30`` for the team value on Ant-4x2). On 32 real Ant-4x2 states at Table 2's eps 2, each finds clearly more of its own
    objective than the linf search it replaces (measured over seeds 0-2: MAD 1.10-1.17x, the critic
    1.03-1.13x; Lin et al.'s 1.56-1.98x over seeds 0-1)."""
    from cmba_opt.agents.adversary import load_adversary
    from cmba_opt.agents.critic import load_critic
    from cmba_opt.attacks import make_attack
    from cmba_opt.experiments.gap import sample_states
    from cmba_opt.experiments.sweep import cells
    from cmba_opt.solvers.presets import MAD_L1, SEARCH_32X30

    task = get_task("Ant-4x2")
    team = load_agents("zoo", task)
    models = {"mad": {}, "critic": {"critic": load_critic("zoo", task)},
              "adversarial-policy": {"adversary": load_adversary("zoo", task, agent=0)}}
    legacy = {"mad": "mad-8x30", "critic": "critic-8x30", "adversarial-policy": "action-match-30"}
    want = {"mad": ("mad-l1", "search-32x30", 1.05), "critic": ("critic-l1", "search-16x30", 1.05),
            "adversarial-policy": ("action-match-l1", "search-32x30", 1.3)}  # fmt: skip
    spec = {"grid": [{"tasks": ["Ant-4x2"], "attacks": ["mad"], "norms": [1, "inf"], "eps": [2.0]}]}
    assert {c["norm"]: c.get("attack_defaults") for c in cells(spec)} == {"1": MAD_L1, "inf": SEARCH_32X30}
    assert resolve_preset("critic-default", 1, "Ant-4x2") == "critic-l1" and resolve_preset("mad-8x30", 1) == "mad-8x30"
    obs, st = sample_states(task, team, 32, seed=0, episodes=2)
    for fam, (l1, linf, ratio) in want.items():
        assert make_attack(fam, task, eps=0.1, team=team, **models[fam]).preset == linf
        gain = {}
        for opts in (None, legacy[fam]):
            att = make_attack(fam, task, eps=2.0, norm=1, team=team, attack_options=opts, **models[fam])
            prob = att.problem(obs, st)
            gain[att.preset] = float((prob.clean_value() - get_solver("pgd").solve(prob, **att.options).objective).sum())
        assert gain[l1] > ratio * gain[legacy[fam]] > 0, (fam, gain)


@pytest.mark.parametrize("victims", [None, (0, 2)])
def test_action_starts_are_feasible_and_push_the_victims_action_along_their_direction(fixture, victims):
    """The starts of ``action_starts`` (Ant-4x2's default) lie in the set, and each moves the joint
    action along its direction ``u_j`` (``u_j . (pi(o + y_j) - pi(o)) > 0``), on average more than
    twice as far as a random vertex of the same ball does: that is what makes them better starts
    than drawn ones where the actors do not saturate. With two victims both actors move (the starts
    are computed actor by actor)."""
    import torch

    prob = _problem(fixture, "Ant-4x2")
    if victims is not None:
        prob = FixedVictimProblem.build(prob.task, prob.team, prob.objective.dynamics, prob.obs, prob.state,
                                        eps=fixture[0]["eps"], norm=fixture[0]["norm"], victims=victims)  # fmt: skip
    obs = torch.as_tensor(prob.obs, dtype=torch.float32)
    dirs = action_directions(8, prob.task.act_dim, seed=0)
    ys = action_vertices(prob.team, obs, prob.cset, dirs, steps=4)
    assert ys.shape == (8, prob.batch, prob.task.obs_dim)
    with torch.no_grad():
        a0 = prob.team(obs).double()
        moved = torch.stack([(prob.team(obs + y.float()).double() - a0) @ u for y, u in zip(ys, dirs)])
        gen = torch.Generator().manual_seed(0)
        rand = torch.stack([(prob.team(obs + initial_point("sign", prob.cset, gen).float()).double() - a0) @ u
                            for u in dirs])  # fmt: skip
    assert all(bool(prob.cset.is_feasible(y).all()) for y in ys)
    assert bool((moved > 0).all()), f"{int((moved <= 0).sum())} of {moved.numel()} starts do not move along u"
    # 1.08 against 0.30 here; without the 4 ascent steps some starts move backwards (min -0.61)
    assert float(moved.mean()) > 2 * float(rand.abs().mean()), (float(moved.mean()), float(rand.abs().mean()))
    # every victim's actor moves, and no other agent's action changes
    with torch.no_grad():
        acts = torch.stack([prob.team(obs + y.float()).double() - a0 for y in ys])  # (S, R, A)
    for i, sl in enumerate(prob.task.act_slices):
        change = acts[..., sl].abs().amax(-1)  # (S, R)
        if i in (victims or tuple(fixture[0]["victims"])):
            assert bool((change > 0).all()), f"agent {i} is a victim but its action does not move"
        else:
            assert float(change.max()) == 0.0, f"agent {i} is not a victim but its action moves"


def test_learned_selection_refuses_action_starts():
    from cmba_opt.errors import CmbaError
    from cmba_opt.solvers.presets import attack_preset

    with pytest.raises(CmbaError, match="learned selection"):
        attack_preset("pgd", "learned", "default-action", "inf", "Ant-4x2")
    assert attack_preset("pgd", "learned", None, "inf", "Ant-4x2")[0] == "paper"


def test_every_cell_runs_the_preset_it_records():
    """A sweep cell records its preset's options (``solver_defaults``); the name the worker gives the
    attack back must mean those options on that task and norm: on Ant-4x2, ``default`` means
    ``default-target``, a cell planned with ``default-drawn`` must not run it, and one planned with
    ``default-action`` (what the experiments' stored cells ran) runs ``default-action``."""
    from cmba_opt.experiments.sweep import cells
    from cmba_opt.solvers.presets import DEFAULT, DEFAULT_ACTION, DEFAULT_TARGET, PRESETS, attack_preset, preset_named

    seen = {}
    for options in ("default", "default-drawn", "default-action", "paper"):
        spec = {"sweep": {"solver_options": options},
                "grid": [{"tasks": ["Ant-4x2", "Walker2d-2x3"], "attacks": ["cmba"], "norms": [1, "inf"], "eps": [0.1]}]}
        for c in cells(spec):
            name = preset_named(c["solver_defaults"], c["norm"], c["task"])
            ran, _ = attack_preset("pgd", "fixed", {"preset": name}, c["norm"], c["task"])
            assert PRESETS[ran] == c["solver_defaults"], (options, c["task"], c["norm"], name, ran)
            seen[(options, c["task"], c["norm"])] = c["solver_defaults"]
    assert seen[("default", "Ant-4x2", "inf")] == DEFAULT_TARGET
    assert seen[("default-action", "Ant-4x2", "inf")] == DEFAULT_ACTION
    assert seen[("default-drawn", "Ant-4x2", "inf")] == DEFAULT == seen[("default", "Walker2d-2x3", "inf")]
