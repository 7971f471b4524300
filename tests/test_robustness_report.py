"""``cmba report``: the main job for a user, on real tasks, teams and models (short episodes).

It must cover every cell it promises (clean, both baselines and cMBA on every victim at every
eps, greedy selection), resume from the store without recomputing, take a team from outside the
zoo format, and say how it got a team and a model where the zoo has none.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from cmba_opt.agents import export_torchscript, load_agents
from cmba_opt.cli import main
from cmba_opt.experiments.store import ResultStore
from cmba_opt.report.robustness import robustness_report
from cmba_opt.tasks import get_task


def _table_rows(text: str, victim: int, eps: float) -> list[str]:
    return [line for line in text.splitlines() if line.startswith(f"| {victim} | {eps:g} |")]


def test_report_covers_every_cell_and_resumes_without_recomputing(tmp_path):
    task = get_task("HalfCheetah-2x3")
    kw = {"eps": [0.05, 0.1], "episodes": 2, "max_steps": 12, "preset": "paper", "out": tmp_path, "workers": 1,
          "progress": False}  # fmt: skip
    path = robustness_report(task, **kw)
    text = path.read_text()
    assert (tmp_path / "returns.png").stat().st_size > 10_000
    # 1 clean + 2 victims x 2 eps x 6 families + 2 greedy + 2 of Lin et al. (the zoo's adversary sits in seat 0)
    assert "this call computed 29 cells and took 0 from the store" in text
    assert "- Lin et al.: the zoo's adversarial policy for agent 0's seat" in text and "transferred" not in text
    for v in (0, 1):
        for e in (0.05, 0.1):
            returns, worst = _table_rows(text, v, e)
            assert returns.count("n/a") == v and "too few episodes" in returns  # 2 episodes: no verdict is claimed
            assert "too few episodes" in worst and worst.count("[") == 7 - v  # its mean and a paired interval per other
    assert re.search(r"\| 0\.1 \| \d+ \[", text)  # the greedy row
    assert "Clean team: mean return" in text and "most vulnerable agent" in text
    assert "critic: the zoo critic" in text
    n = ResultStore(tmp_path / "store.sqlite").count()
    assert n == 29 * 2
    text2 = robustness_report(task, **kw).read_text()
    assert "this call computed 0 cells and took 29 from the store" in text2
    assert ResultStore(tmp_path / "store.sqlite").count() == n
    # --report-only on a larger grid: nothing runs, the stored cells are reported as they were, the rest named
    only = robustness_report(task, **{**kw, "eps": [0.05, 0.1, 0.2]}, run=False).read_text()
    assert "this call computed 0 cells and took 29 from the store" in only
    assert "**14 cells are not in the store yet**" in only  # 2 victims x 6 families + greedy + Lin et al. at 0.2
    assert ResultStore(tmp_path / "store.sqlite").count() == n
    for v in (0, 1):
        assert _table_rows(only, v, 0.1)[0] == _table_rows(text, v, 0.1)[0]


def test_report_takes_a_torchscript_team(tmp_path):
    task = get_task("HalfCheetah-2x3")
    export_torchscript(load_agents("zoo", task), tmp_path / "ts")
    path = robustness_report(task, agents=str(tmp_path / "ts"), eps=[0.1], episodes=2, max_steps=8, preset="paper",
                             out=tmp_path / "r", workers=1, critic_steps=50, critic_episodes=1, progress=False)  # fmt: skip
    text = path.read_text()
    assert f"the user's team `{tmp_path / 'ts'}` (torchscript)" in text
    assert "this call computed 15 cells" in text  # 1 clean + 2 x 6 + 1 greedy + Lin et al. on seat 0
    assert "so **transferred** to this team" in text
    assert "critic: fitted here for this team (fitted Q evaluation, 50 steps" in text  # the zoo critic is another team's
    rows = ResultStore(tmp_path / "r" / "store.sqlite").rows()
    assert {r["agents"].split("@")[0] for r in rows} == {str(tmp_path / "ts")}  # hashed by the TorchScript files


def test_report_without_a_zoo_team_says_what_to_do(capsys, tmp_path):
    rc = main(["report", "--task", "Hopper-3x1", "--out", str(tmp_path), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "the zoo has no team for Hopper-3x1" in err[0] and "--train-steps" in err[0]


def test_report_fits_a_dynamics_model_where_the_zoo_has_none(tmp_path):
    path = robustness_report(get_task("Hopper-3x1"), agents="random", eps=[0.1], episodes=2, max_steps=6,
                             preset="paper", out=tmp_path, workers=1, collect_steps=3000, epochs=1, critic_steps=50, critic_episodes=1,
                             progress=False)  # fmt: skip
    text = path.read_text()
    assert "dynamics model: fitted here (Algorithm 2): 3000 transitions" in text
    assert (tmp_path / "critic.safetensors").exists() and "| strongest |" in text
    assert "towards the target `torso_height=0` (not a paper target)" in text
    assert (tmp_path / "dynamics.safetensors").exists()


@pytest.mark.parametrize("bad,match", [(["--eps", "a,b"], "not a comma-separated list"),
                                       (["--episodes", "0"], "--episodes >= 1"),
                                       (["--critic-steps", "0"], "--critic-steps must be >= 1"),
                                       (["--critic", "no/such/critic"], "no/such/critic.safetensors does not exist"),
                                       (["--report-only"], "store.sqlite does not exist: give --db")])  # fmt: skip
def test_report_bad_input(capsys, tmp_path, bad, match):
    rc = main(["report", "--task", "HalfCheetah-2x3", "--out", str(tmp_path), *bad])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and match in err[0]


def test_report_against_a_baseline_compares_the_two_teams(tmp_path):
    """A team hardened by ``cmba harden`` (a short real run) against the zoo team it came from: both
    run the same cells; the comparison has a row per victim over every family and over those it was
    not trained against (MAD left out), the baseline's cells are the zoo team's own (a plain report
    of the zoo team takes them from the store, but for its strongest attack's), and every certified
    bound lies above MAD's estimate."""
    from cmba_opt.training.harden import HardenConfig, harden
    from cmba_opt.training.maddpg import TrainConfig

    task = get_task("HalfCheetah-2x3")
    small = TrainConfig(learning_starts=200, batch_size=64, eval_every=10_000, eval_episodes=1, checkpoint_every=10_000,
                        actor_lr=1e-3)  # fmt: skip
    harden(task, load_agents("zoo", task), source="zoo", hcfg=HardenConfig(kappa=10.0, critic_warmup=0, kappa_ramp=0,
           eval_attack="sa-inner"), steps=300, seed=0, out=tmp_path / "run", config=small, progress=False)  # fmt: skip
    hardened = str(tmp_path / "run" / "team_last")
    kw = {"eps": [0.1], "episodes": 2, "max_steps": 8, "preset": "paper", "workers": 1, "critic_steps": 50,
          "critic_episodes": 1, "progress": False}  # fmt: skip
    text = robustness_report(task, agents=hardened, baseline="zoo", bound_states=12, out=tmp_path / "r", **kw).read_text()
    assert "this call computed 30 cells" in text and "- baseline: the zoo team" in text
    section = text.split("## Against the baseline team")[1].split("## Budget use")[0]
    every, rest = section.split("Over the families this team was not trained against (it was trained against MAD)")
    untrained, bounds_part = rest.split("Per agent, the certified bound")
    for part in (every, untrained):
        assert len(_table_rows(part, 0, 0.1)) == 1 and len(_table_rows(part, 1, 0.1)) == 1
    assert " MAD " not in "".join(_table_rows(untrained, 0, 0.1) + _table_rows(untrained, 1, 0.1))
    bounds = [line.split(" | ") for line in bounds_part.splitlines() if re.match(r"\| [01] \| 0\.1 \| \d", line)]
    assert len(bounds) == 2 and all(len(b) == 6 for b in bounds)
    for b in bounds:
        bound_b, bound_h, est_b, est_h = (float(x.strip(" |")) for x in b[2:])
        assert est_b <= bound_b + 1e-6 and est_h <= bound_h + 1e-6
    # the strongest attack ran one recipe on both teams: the baseline's with the zoo's clean critic, as the
    # hardened team has no critic under MAD; a plain report of the zoo team runs its own (the improvement
    # step on the zoo's critic-mad) and takes every other cell from the store
    assert "on both teams: the baseline's with the zoo's clean critic" in text
    zoo = robustness_report(task, agents="zoo", out=tmp_path / "r", **kw).read_text()
    assert "this call computed 2 cells and took 13 from the store" in zoo and "`Q^MAD` (the zoo's `critic-mad`)" in zoo


@pytest.mark.parametrize("bad,match", [(["--baseline", "zoo"], "is the team itself"),
                                       (["--baseline", "no/such/team"], "no/such/team"),
                                       (["--bound-states", "0"], "--bound-states must be >= 1"),
                                       (["--batch-rows", "0"], "--batch-rows must be >= 1")])  # fmt: skip
def test_report_bad_baseline(capsys, tmp_path, bad, match):
    rc = main(["report", "--task", "HalfCheetah-2x3", "--out", str(tmp_path), "--no-progress", *bad])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and match in err[0]


def test_a_team_trained_against_cmba_too_leaves_cmba_and_its_answer_alone_out_of_the_untrained_worst():
    """A team whose attacked rollouts drew cMBA too (``--rollout-attack mad,cmba``) was trained against
    MAD and cMBA at every budget, and against the strongest attack where that is cMBA's answer alone
    (Walker2d-2x3 at linf 0.1, ``STRONGEST_AT``): the report's untrained worst leaves those out."""
    from cmba_opt.report.hardening import baseline_markdown, trained_against

    meta = {"hardening": {"method": "sa-adversarial", "rollout_attack": "mad,cmba"}}
    assert trained_against(meta, "Walker2d-2x3", 0.1) == ("mad", "cmba", "strongest")
    assert trained_against(meta, "Walker2d-2x3", 0.05) == ("mad", "cmba")
    assert trained_against(meta, "Walker2d-2x3", 0.1, norm="1") == ("mad", "cmba")
    assert trained_against({"hardening": {"method": "sa"}}, "Walker2d-2x3", 0.1) == ("mad",)  # MAD's alone
    assert trained_against({"hardening": {"rollout_attack": "mad"}}, "HalfCheetah-2x3", 0.1) == ("mad",)
    assert trained_against({"algorithm": "MATD3"}, "Walker2d-2x3", 0.1) == ()  # not a hardened team
    task = get_task("Walker2d-2x3")
    fam = {"none": [3000.0, 3100.0], "mad": [900.0, 1000.0], "cmba": [100.0, 200.0], "strongest": [100.0, 200.0],
           "critic": [2000.0, 2100.0]}  # fmt: skip
    recs = {(a, e, v): {"returns": np.asarray(r), "mean": float(np.mean(r))}
            for a, r in fam.items() for e in (0.05, 0.1) for v in (0, 1)}  # fmt: skip

    def find(rs, attack, eps, victim=0):
        return rs.get((attack, eps if attack != "none" else 0.05, victim))

    from cmba_opt.report.hardening import baseline_rows
    from cmba_opt.report.robustness import NAMES

    trained = {e: trained_against(meta, task.name, e) for e in (0.05, 0.1)}
    rows = baseline_rows(task, recs, recs, [0.05, 0.1], ["mad", "cmba", "critic", "strongest"], trained, find)
    assert len(rows) == 4
    for r in rows:  # at 0.05 the strongest attack chooses among candidates: not trained against there
        assert r["all"]["hardened"][0] == "cmba"
        assert r["untrained"]["hardened"][0] == ("critic" if r["eps"] == 0.1 else "strongest")
    text = "\n".join(baseline_markdown(rows, (3050.0, 3050.0), trained, NAMES, {}, 0))
    assert "(it was trained against MAD, cMBA, strongest at eps 0.1, cMBA's answer alone there)" in text
