"""The timed attack: cMBA on a fraction k of each episode's steps, chosen online by the predicted
decrease (cmba_opt/attacks/timed.py), on the real Walker2d-2x3 team and model."""

from __future__ import annotations

import numpy as np
import pytest

from cmba_opt.agents import load_agents
from cmba_opt.attacks import load_models, make_attack
from cmba_opt.dynamics import load_dynamics
from cmba_opt.errors import CmbaError
from cmba_opt.evaluation import evaluate
from cmba_opt.experiments.store import config_hash
from cmba_opt.tasks import get_task

STEPS = 60


@pytest.fixture(scope="module")
def walker():
    task = get_task("Walker2d-2x3")
    return task, load_agents("zoo", task), load_dynamics("zoo", task)


def _run(walker, fraction, timing="decrease"):
    task, team, dyn = walker
    attack = make_attack("cmba", task, eps=0.1, victims=(0,), team=team, dynamics=dyn,
                         solver_options={"preset": "paper"}, fraction=fraction, timing=timing)  # fmt: skip
    return evaluate(task, team, attack, episodes=2, seed=3, max_steps=STEPS)


def test_attacked_share_and_choice(walker):
    """At k = 0.25: at most k + 1/T of each episode's steps are attacked, unattacked steps get
    dx = 0 (the clean observation, bit for bit), and every attacked step's predicted decrease is
    at least the running (1 - k)-quantile of the episode's decreases so far."""
    k = 0.25
    res = _run(walker, k)
    att, crit = res.solver_stats["attacked"], res.solver_stats["predicted_decrease"]
    for e, length in enumerate(res.lengths):
        a, c = att[e, :length], crit[e, :length]
        assert a.sum() <= k * length + 1 and a.sum() >= 1
        for t in np.flatnonzero(a):
            assert c[t] >= np.quantile(c[: t + 1], 1 - k)
        assert np.all(res.norms["linf"][e, :length][a == 0] == 0)
        assert np.all(res.norms["linf"][e, :length][a == 1] > 0)


def test_fraction_one_is_the_base_attack_and_zero_is_clean(walker):
    """k = 1 attacks every step (the same returns as plain cMBA, same path); k = 0 none (the clean
    returns)."""
    task, team, dyn = walker
    full = _run(walker, 1.0)
    plain = evaluate(task, team, make_attack("cmba", task, eps=0.1, victims=(0,), team=team, dynamics=dyn,
                                             solver_options={"preset": "paper"}),
                     episodes=2, seed=3, max_steps=STEPS)  # fmt: skip
    assert np.all(full.solver_stats["attacked"][~np.isnan(full.solver_stats["attacked"])] == 1)
    np.testing.assert_array_equal(full.returns, plain.returns)
    none = _run(walker, 0.0)
    clean = evaluate(task, team, None, episodes=2, seed=3, max_steps=STEPS)
    np.testing.assert_array_equal(none.returns, clean.returns)


def test_random_timing_keeps_the_share_and_ignores_the_criterion(walker):
    """The blind baseline: the same share bound, and some attacked step below the running quantile
    (so it is not the criterion's choice)."""
    k = 0.25
    res = _run(walker, k, timing="random")
    att, crit = res.solver_stats["attacked"], res.solver_stats["predicted_decrease"]
    below = 0
    for e, length in enumerate(res.lengths):
        a, c = att[e, :length], crit[e, :length]
        assert 1 <= a.sum() <= k * length + 1
        below += sum(c[t] < np.quantile(c[: t + 1], 1 - k) for t in np.flatnonzero(a))
    assert below > 0


def test_bad_fraction_and_base(walker):
    task, team, dyn = walker
    with pytest.raises(CmbaError, match=r"in \[0, 1\]"):
        make_attack("cmba", task, eps=0.1, team=team, dynamics=dyn, fraction=1.5)
    with pytest.raises(CmbaError, match="timing"):
        make_attack("cmba", task, eps=0.1, team=team, dynamics=dyn, fraction=0.5, timing="often")
    with pytest.raises(CmbaError, match="an option of cmba, adversarial-policy, mad, critic, lookahead, strongest, not of .uniform."):
        make_attack("uniform", task, eps=0.1, fraction=0.5)


@pytest.mark.parametrize("family", ["mad", "critic"])
def test_timed_attack_runs_with_the_model_free_families(walker, family):
    """MAD and the critic attack solve a problem through the solver layer each step, so they report the
    decrease of their objective and the timed attack can choose their steps: k = 0.25 attacks at most
    k + 1/T of each episode's steps, the unattacked ones get dx = 0, and every step's criterion is the
    decrease the solver re-checked (>= 0, since dx = 0 is a candidate)."""
    task, team, _ = walker
    k = 0.25
    models = load_models(family, task, team=team)
    attack = make_attack(family, task, eps=0.1, victims=(0,), fraction=k, **models)
    res = evaluate(task, team, attack, episodes=2, seed=3, max_steps=STEPS)
    att, crit = res.solver_stats["attacked"], res.solver_stats["predicted_decrease"]
    lengths = res.lengths
    for e in range(2):
        a = att[e, : lengths[e]]
        assert 0 < a.sum() <= k * lengths[e] + 1
        off = a == 0
        assert np.all(res.agent_norms["linf"][e, : lengths[e]][off] == 0.0)  # unattacked: the clean observation
        assert np.all(crit[e, : lengths[e]] >= 0)
    assert res.attack["attacked_fraction"] == k and res.attack["attack"] == family
    full = evaluate(task, team, make_attack(family, task, eps=0.1, victims=(0,), **models), episodes=2, seed=3,
                    max_steps=STEPS)  # fmt: skip
    assert np.nanmean(full.agent_norms["linf"][..., 0] > 0) > np.nanmean(res.agent_norms["linf"][..., 0] > 0)


def test_timed_cells_in_the_sweep_and_the_store(walker, tmp_path):
    """The timed attack as sweep cells (grid keys fractions, timings): k = 1 is the linf grid's plain
    cMBA cell (the same hash, so its stored episodes serve the curve), k < 1 cells carry k and their
    timing, and a stored cell's episodes are those of evaluate (one path) with the realised share
    of attacked steps per episode."""
    from cmba_opt.experiments.store import ResultStore
    from cmba_opt.experiments.sweep import cells, run_sweep, with_model_ids
    from cmba_opt.report.specs import spec
    from cmba_opt.report.tables import summarise

    timed = {config_hash(with_model_ids(c)): c for c in cells(spec("timed", episodes=64, preset="default"))}
    grid = {config_hash(with_model_ids(c)) for c in cells(spec("linf-grid", episodes=64, preset="default"))}
    plain = [h for h, c in timed.items() if c["attack"] == "cmba" and "fraction" not in c]
    assert len(plain) == 2 and set(plain) <= grid  # Walker2d agent 0 at 0.1 and Ant agent 0 at 0.05
    ks = sorted((c["task"], c["fraction"], c["timing"]) for c in timed.values() if "fraction" in c)
    assert ks == sorted((t, k, tm) for t in ("Ant-4x2", "Walker2d-2x3") for k in (0.1, 0.25, 0.5)
                        for tm in ("decrease", "random"))  # fmt: skip

    task, team, dyn = walker
    one = {"sweep": {"episodes": 2, "max_steps": STEPS, "solver_options": "paper"},
           "grid": [{"tasks": [task.name], "attacks": ["cmba"], "eps": [0.1], "victims": [[0]], "fractions": [0.25],
                     "seeds": [3]}]}
    store = ResultStore(tmp_path / "store.sqlite")
    assert run_sweep(one, store, workers=1, progress=False)["run"] == 1
    (rec,) = summarise(store, one)
    rows = sorted(store.rows(), key=lambda r: r["episode"])
    store.close()
    res = _run(walker, 0.25)
    np.testing.assert_array_equal(rec["returns"], res.returns)
    share = [float(np.nanmean(a)) for a in res.solver_stats["attacked"]]
    np.testing.assert_array_equal([r["attacked_fraction"] for r in rows], share)
    assert rec["label"] == "cMBA [k=0.25] (agent 0)" and 0 < rec["attacked_fraction"] <= 0.25 + 1 / STEPS


def test_timed_grid_keys_are_checked(tmp_path):
    from cmba_opt.experiments.sweep import cells

    for bad, match in (({"fractions": [1.5]}, r"fractions are attacked shares"), ({"fractions": [0]}, r"in \(0, 1\]"),
                       ({"timings": ["often"]}, "timings")):  # fmt: skip
        with pytest.raises(CmbaError, match=match):
            cells({"grid": [{"attacks": ["cmba"], **bad}]})
