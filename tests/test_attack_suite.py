"""The attack suite: its cells (every family on every single victim, Lin et al. on the zoo's seat,
sharing the linf grid's cells), and the verdict rule of its report (paired intervals; a cell where
no attack moves the team is neither a win nor a loss)."""

from __future__ import annotations

import numpy as np

from cmba_opt.experiments.sweep import cells
from cmba_opt.report.specs import LINF_EPS, N_AGENTS, adversary_seat, spec
from cmba_opt.report.tables import attack_suite_table


def test_suite_cells():
    got = cells(spec("attack-suite", episodes=64))
    by = {}
    for c in got:
        by.setdefault(c["attack"], []).append(c)
    n_single = sum(N_AGENTS[t] * len(LINF_EPS[t]) for t in LINF_EPS)
    assert len(by["mad"]) == len(by["critic"]) == len(by["strongest"]) == n_single == 46
    # the improvement step (margin 0) where the zoo ships the task's critic under MAD, else the clean-critic preset
    from cmba_opt.attacks.lookahead import StrongestAttack
    from cmba_opt.solvers.presets import STRONGEST_AT

    def margin(c):  # the step within the task's STEP_EPS_MAX, the clean-critic preset above it (one family's
        # answer alone where STRONGEST_AT names the cell: its own margin)
        if c["eps"] in STRONGEST_AT.get(c["task"], {}):
            return STRONGEST_AT[c["task"]][c["eps"]]["margin"]
        if StrongestAttack.zoo_critic(c["task"], c["eps"], victims=c["victims"]) != "critic":
            return 0.0
        return 30.0 if c["task"] == "Ant-4x2" else 10.0

    assert all(c["attack_options"]["margin"] == margin(c) for c in by["strongest"])
    # above Ant-4x2's range, its victim 1 at 0.075 and 0.1 runs the step without dx = 0 (STEP_AT), the others not
    ant = {(c["eps"], c["victims"][0]): c["attack_options"] for c in by["strongest"] if c["task"] == "Ant-4x2"}
    assert [ant[(e, 1)].get("zero", True) for e in (0.05, 0.075, 0.1)] == [True, False, False]
    assert [ant[(e, 3)].get("zero", True) for e in (0.05, 0.075, 0.1)] == [True, False, True]
    assert ant[(0.075, 1)]["margin"] == 0.0 and ant[(0.075, 0)]["margin"] == 30.0 and "zero" not in ant[(0.075, 0)]
    assert {margin(c) for c in by["strongest"] if c["task"] == "HalfCheetah-2x3"} == {0.0}
    assert {c["eps"]: margin(c) for c in by["strongest"] if c["task"] == "HalfCheetah-6x1"} == {0.05: 0.0, 0.1: 0.0, 0.2: 10.0}
    # above HalfCheetah-6x1's range the clean-critic preset's incumbent is the MAD family's own search
    hc6 = {c["eps"]: c["attack_options"]["mad"] for c in by["strongest"] if c["task"] == "HalfCheetah-6x1"}
    assert hc6 == {0.05: "search-32x30", 0.1: "search-32x30", 0.2: "search-32x30"}
    assert {c["attack_options"]["mad"] for c in by["strongest"] if c["task"] == "Ant-4x2" and c["eps"] == 0.1
            and c["victims"] == [0]} == {"mad"}  # Ant-4x2 keeps the older search (the other not measured there)
    lin = by["adversarial-policy"]
    assert {(c["task"], tuple(c["victims"])) for c in lin} == {
        (t, (adversary_seat(t),)) for t in LINF_EPS if adversary_seat(t) is not None}
    assert len(by["none"]) == 4 and all(c["episodes"] == 64 for c in got)
    # the suite's Uniform, Gaussian and cMBA cells are the linf grid's (same configs, so the same store rows)
    grid = {(c["task"], c["attack"], c["eps"], tuple(c["victims"])) for c in cells(spec("linf-grid", episodes=64))}
    assert ("Ant-4x2", "cmba", 0.1, (2,)) in grid and not any(c["attack"] in ("mad", "critic") for c in
                                                              cells(spec("linf-grid", episodes=64)))


def _rec(task, label, eps, returns):
    r = np.asarray(returns, dtype=float)
    return {"task": task, "label": label, "eps": eps, "episodes": len(r), "returns": r.tolist(), "mean": r.mean(),
            "std": r.std()}  # fmt: skip


def test_verdict_rule():
    rng = np.random.default_rng(0)
    clean = 1000 + rng.normal(0, 5, 64)
    t = "Walker2d-2x3"
    paper = [_rec(t, "No attack", 0.0, clean)]
    default, extra = [], []
    def zero_mean(scale):
        z = rng.normal(0, scale, 64)
        return z - z.mean()

    # eps 0.05: nothing moves the team (every attack is the clean return plus noise of mean 0)
    for lab in ("Uniform noise", "Gaussian noise", "cMBA"):
        paper.append(_rec(t, f"{lab} (agent 0)", 0.05, clean + zero_mean(1)))
    default.append(_rec(t, "cMBA (agent 0)", 0.05, clean + zero_mean(1)))
    # eps 0.1: the default preset lowers the return by 300, the others by 100
    for lab in ("Uniform noise", "Gaussian noise", "cMBA"):
        paper.append(_rec(t, f"{lab} (agent 0)", 0.1, clean - 100 + rng.normal(0, 5, 64)))
    extra.append(_rec(t, "MAD (agent 0)", 0.1, clean - 100 + rng.normal(0, 5, 64)))
    extra.append(_rec(t, "strongest (agent 0)", 0.1, clean - 298 + rng.normal(0, 5, 64)))  # tied with the default cMBA
    default.append(_rec(t, "cMBA (agent 0)", 0.1, clean - 300 + rng.normal(0, 5, 64)))
    extra[-2]["solve_s"], default[-1]["solve_s"] = 120.0, 300.0  # the cells' solve seconds, as summarise reads them
    md, rows, stats = attack_suite_table(paper, default, extra)
    assert stats["solve_s"] == {t: {"MAD": [120.0], "cMBA default": [300.0]}}
    assert "| Walker2d-2x3 | 120 [120, 120], sum 2 min (1 cells) | 300 [300, 300], sum 5 min (1 cells) |" in md
    quiet = next(r for r in rows if r["eps"] == 0.05)
    loud = next(r for r in rows if r["eps"] == 0.1)
    assert quiet["moves"] is False and loud["moves"] is True
    assert stats["cells_no_attack_moves"] == 1 and stats["cells_compared"] == 1
    assert loud["vs Uniform verdict"] == loud["vs MAD verdict"] == loud["vs cMBA paper verdict"] == "lower"
    # the quiet cell is counted for no attack, whatever its (noise) verdicts
    assert stats["counts"]["Uniform"] == {"lower": 1, "higher": 0, "no": 0}
    assert stats["counts"]["critic"] == {"lower": 0, "higher": 0, "no": 0}  # absent: not compared
    assert "no attack moves the team" in md
    # issue 28's rule, on the one moving cell: cMBA default and the strongest attack tie, both below MAD
    fam = stats["families"]
    odds = {a: c.pop("lowest_odds") for a, c in fam.items()}
    assert fam["strongest"] == {"cells": 1, "best_or_tied": 1, "lowest_mean": 0, "below_mad": 1}
    assert fam["cMBA default"] == {"cells": 1, "best_or_tied": 1, "lowest_mean": 1, "below_mad": 1}
    assert fam["MAD"]["best_or_tied"] == 0 and fam["Uniform"]["best_or_tied"] == 0
    # 2 return points apart at a paired noise of about 1: the lowest mean is cMBA's in most resamples, the
    # strongest attack's in a few; the families 200 points above never have it; one cell, so the odds sum to 1
    assert 0 < odds["strongest"] < 0.2 and odds["cMBA default"] > 0.8 and odds["MAD"] == odds["Uniform"] == 0
    assert abs(sum(odds.values()) - 1) < 1e-9
    assert f"| strongest | 1 | 1 | 0 | {odds['strongest']:.1f} | 1 |" in md


def test_the_suite_report_says_which_recipe_each_tasks_strongest_cells_ran():
    """The header of ``attack_suite.md`` names, per task, the recipe its strongest cells ran: the
    improvement step where the zoo ships the task's ``critic-mad``, else the frozen preset."""
    from cmba_opt.attacks.lookahead import StrongestAttack
    from cmba_opt.report.reproduce import strongest_recipes

    text = strongest_recipes(list(LINF_EPS))
    step, _, preset = text.partition("the lookahead with its frozen preset")
    for t in LINF_EPS:
        assert (t in step) == (StrongestAttack.zoo_critic(t) != "critic") and (t in step or t in preset)
    assert "HalfCheetah-2x3" in step and "improvement step" in strongest_recipes(["HalfCheetah-2x3"])
    # and whether the task's step has the critic attack's answer among its candidates
    from cmba_opt.solvers.presets import strongest_options

    for t in ("HalfCheetah-2x3", "Ant-4x2"):
        has = bool(strongest_options(t, conditioned=True)["critic_candidate"])
        assert ("as a candidate" in strongest_recipes([t])) == has, t
    # and the budgets at which it is one family's answer alone (STRONGEST_AT)
    assert "Walker2d-2x3; at linf eps 0.1 cMBA's answer (`default`) alone" in strongest_recipes(["Walker2d-2x3"])
    assert "alone" not in strongest_recipes(["HalfCheetah-6x1"])


def test_a_strongest_at_entry_that_is_not_one_answer_alone_is_named_by_its_options(monkeypatch):
    """``alone_text`` says "alone" only for an entry with one family's answer as its only candidate;
    any other entry of :data:`~cmba_opt.solvers.presets.STRONGEST_AT` is named by its options."""
    from cmba_opt.report.robustness import alone_text
    from cmba_opt.solvers import presets

    mixed = {**presets.STRONGEST["Walker2d-2x3"]}
    monkeypatch.setitem(presets.STRONGEST_AT, "Walker2d-2x3", {0.1: presets.STRONGEST_AT["Walker2d-2x3"][0.1],
                                                               0.2: mixed})  # fmt: skip
    text = alone_text("Walker2d-2x3")
    assert "at linf eps 0.1 cMBA's answer (`default`) alone, every step" in text
    assert "at linf eps 0.2 the options `" in text and f'"target_candidate": "{mixed["target_candidate"]}"' in text
    assert text.count("alone") == 1
