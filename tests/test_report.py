"""``cmba reproduce``: specs, tables beside the paper's numbers, resume through the store, traces, frames."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cmba_opt.cli import main
from cmba_opt.errors import CmbaError
from cmba_opt.experiments.store import ResultStore
from cmba_opt.report import reproduce
from cmba_opt.report.paper_tables import TABLE1, TABLE2
from cmba_opt.report.specs import LINF_EPS, N_AGENTS, spec
from cmba_opt.report.tables import label, summarise


def test_specs_cover_the_papers_rows():
    from cmba_opt.experiments.sweep import cells

    t1 = {label(c, 4) for c in cells(spec("table1"))} - {"No attack"}
    assert t1 == set(TABLE1) and set(TABLE1) == set(TABLE2)
    t2 = cells(spec("table2"))
    assert {c["norm"] for c in t2 if c["attack"] != "none"} == {"1"}
    grid = cells(spec("linf-grid"))
    want = sum(3 * N_AGENTS[t] * len(LINF_EPS[t]) for t in LINF_EPS) + len(LINF_EPS)
    assert len(grid) == want  # every task x single victim x eps x {uniform, gaussian, cmba}, plus clean
    with pytest.raises(CmbaError, match="no sweep spec"):
        spec("table3")
    with pytest.raises(CmbaError, match="unknown experiment"):
        reproduce("table3")


def test_quick_grid_report_reads_the_store_and_resumes(tmp_path):
    out = tmp_path / "r"
    first = reproduce("linf-grid", quick=True, out_dir=out, workers=1, progress=False, tasks=("HalfCheetah-2x3",))
    n_cells = 3 * 2 * 3 + 1
    assert first["cells"] == {"run": n_cells, "skipped": 0, "failed": 0}
    store = ResultStore(out / "store.sqlite")
    assert store.count() == 2 * n_cells
    rows = store.rows()
    assert max(r["max_budget_violation"] or 0.0 for r in rows) <= 1e-9
    recs = summarise(store, spec("linf-grid", episodes=2, max_steps=30, tasks=("HalfCheetah-2x3",)))
    store.close()
    r = next(x for x in recs if x["label"] == "cMBA (agent 1)" and x["eps"] == 0.1)
    mine = [x["return"] for x in rows if x["attack"] == "cmba" and x["victims"] == "[1]" and x["eps"] == 0.1]
    assert r["mean"] == pytest.approx(np.mean(mine)) and r["std"] == pytest.approx(np.std(mine))
    md = (out / "linf_grid.md").read_text()
    assert f"in **{first['cmba_lowest']} of 6** cells" in md and md.count("| HalfCheetah-2x3 |") == 6
    assert "bootstrap interval" in md and md.count(" [") == 6 + 1  # [lo, hi] in every row, and the header
    again = reproduce("linf-grid", quick=True, out_dir=out, workers=1, progress=False, tasks=("HalfCheetah-2x3",))
    assert again["cells"] == {"run": 0, "skipped": n_cells, "failed": 0}  # nothing recomputed, nothing doubled
    assert again["cmba_lowest"] == first["cmba_lowest"]
    # a horizon adds only its cMBA cells; the noise cells and the one-step report are kept
    before = (out / "linf_grid.md").read_text()
    h = reproduce("linf-grid", quick=True, out_dir=out, workers=1, progress=False, tasks=("HalfCheetah-2x3",), horizon=2)
    assert h["cells"] == {"run": 2 * 3, "skipped": n_cells - 2 * 3, "failed": 0} and h["cells_compared"] == 6
    assert (out / "linf_grid.md").read_text() == before
    assert "T = 2" in (out / "linf_grid_T2.md").read_text() and (out / "linf-grid_T2.json").exists()
    # a report at other than 16 episodes (here of nothing: the store has no 64-episode cells) has its own files
    e64 = reproduce("linf-grid", episodes=64, run=False, out_dir=out, db=out / "store.sqlite", progress=False,
                    tasks=("HalfCheetah-2x3",))  # fmt: skip
    assert e64["cells_compared"] == 0 and "0 of 0" in (out / "linf_grid_E64.md").read_text()
    assert (out / "linf_grid.md").read_text() == before and (out / "linf-grid_E64.json").exists()
    with pytest.raises(CmbaError, match="linf-grid only"):
        reproduce("table1", quick=True, out_dir=out, horizon=2)


@pytest.mark.parametrize(("name", "kw"), [("linf-grid", {}), ("table1", {}), ("table2", {}), ("figure11", {}),
                                        ("linf-grid", {"episodes": 64, "preset": "paper"}),
                                        ("linf-grid", {"episodes": 64, "preset": "default"}),
                                        ("attack-suite", {"episodes": 64}),
                                        ("cmba-d", {"episodes": 64, "preset": "default"}),
                                        ("timed", {"episodes": 64, "preset": "default", "tasks": ("Ant-4x2",)})])  # fmt: skip
def test_the_shipped_store_holds_every_cell_of_the_reports_under_todays_hashes(name, kw):
    """The committed results were computed under the cell hashing of today's code: a change of the
    config keys (e.g. a new option that is not left out at its default) would orphan them. The two
    64-episode linf grids (paper and ``default`` preset), the attack suite's own cells, cMBA-D under
    the default preset and Ant-4x2's timed-attack curve are reported cell by cell in the docs."""
    from pathlib import Path

    from cmba_opt.attacks import code_marker
    from cmba_opt.experiments.sweep import cells

    store = ResultStore(Path(__file__).parents[1] / "docs" / "results" / "store.sqlite")
    try:
        got = summarise(store, spec(name, **kw))
    finally:
        store.close()
    want = spec(name, **kw)
    assert len(got) == len(cells(want))
    assert all(len(r["returns"]) == want["sweep"]["episodes"] for r in got)
    # every figure the docs quote comes from cells of the current code (a family's version is bumped by
    # any change that moves its numbers: then this fails until the quoted cells are recomputed)
    stale = [(r["task"], r["label"], r["eps"], r["code"]) for r in got if r["code"] != [code_marker(r["attack"])]]
    assert not stale, f"{len(stale)} cells of {name} were computed by other code, e.g. {stale[0]}"


def test_the_64_episode_replicate_reads_each_cells_first_16_episodes():
    """``linf_grid_E64.md``'s second 16-episode run is the store's episodes 0-15 of the 64-episode
    cells, and the 16-episode grid replicates itself exactly."""
    from pathlib import Path

    from cmba_opt.report.tables import first_episodes, replicate_check

    hc = ("HalfCheetah-2x3", "HalfCheetah-6x1")
    store = ResultStore(Path(__file__).parents[1] / "docs" / "results" / "store.sqlite")
    try:
        r64, r16 = summarise(store, spec("linf-grid", episodes=64, tasks=hc)), summarise(store, spec("linf-grid", tasks=hc))
    finally:
        store.close()
    assert len(r64) == len(r16) == 2 + 3 * 3 * (2 + 6)  # the clean cells and every attack, victim and eps
    cut = first_episodes(r64, 16)
    assert all(c["episodes"] == 16 and c["mean"] == pytest.approx(np.mean(r["returns"][:16])) for c, r in zip(cut, r64))
    _, same = replicate_check(r16, r16)
    assert same["verdicts_flipped"] == 0 and same["cmba_mean_moved_max"] == 0 and same["cells_with_16_episode_grid"] == 24
    _, rep = replicate_check(r64, r16)
    assert rep["cells_with_16_episode_grid"] == 24 and 0 <= rep["verdicts_flipped"] <= 24


def test_mean_difference_interval_covers_a_known_shift_and_is_reproducible():
    from cmba_opt.report.bootstrap import mean_difference_ci

    rng = np.random.default_rng(3)
    cover = 0
    for _ in range(40):
        a, b = rng.normal(100.0, 50.0, 16), rng.normal(0.0, 50.0, 16)
        d, lo, hi = mean_difference_ci(a, b)
        assert lo < d < hi and d == pytest.approx(a.mean() - b.mean())
        cover += lo <= 100.0 <= hi
    assert cover >= 33  # a 95% interval (the percentile bootstrap runs a little narrow at n = 16)
    assert mean_difference_ci(a, b) == mean_difference_ci(a, b)
    # one catastrophic episode among 16 widens the interval over 0: the loss is not resolved
    flat = np.full(16, 4800.0) + rng.normal(0, 50, 16)
    flipped = flat.copy()
    flipped[0] = 1600.0
    d, lo, hi = mean_difference_ci(flat - 100.0, flipped)
    assert d > 0 and lo < 0 < hi


def test_reproduce_cli_figure1_and_traces(tmp_path, capsys):
    out = tmp_path / "f"
    assert main(["reproduce", "figure1", "--quick", "--out", str(out), "--workers", "1", "--tasks", "HalfCheetah-2x3",
                 "--no-progress"]) == 0  # fmt: skip
    assert (out / "figure1.png").stat().st_size > 10_000
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["cells"]["failed"] == 0
    assert main(["reproduce", "table1", "--tasks", "Hopper-3x1"]) == 2
    assert "not a paper task" in capsys.readouterr().err
    summary = reproduce("traces", quick=True, out_dir=out)
    for task in ("HalfCheetah-2x3", "Walker2d-2x3"):
        res = summary["results"][task]
        assert all((out / f"traces_{task}_{k}.png").exists() for k in ("state", "noise"))
        assert 0 < res["cmba"]["mean_abs_dx_over_eps"] <= 1.0 and res["none"]["length"] == 30


def test_frames_render_or_say_why(tmp_path):
    summary = reproduce("frames", quick=True, out_dir=tmp_path)
    res = summary["results"]
    if "skipped" in res:
        assert "GL backend" in res["skipped"]
    else:
        assert (tmp_path / "frames_Ant-4x2.png").stat().st_size > 10_000


@pytest.mark.slow
def test_quick_figure4_has_every_selection_variant(tmp_path):
    summary = reproduce("figure4", quick=True, out_dir=tmp_path, workers=1, progress=False, tasks=("HalfCheetah-2x3",))
    variants = {r["variant"].split(" (")[0] for r in summary["rows"]}
    assert variants == {"Best fixed agent", "Random agent", "Greedy", "Learned victim selection"}
    assert all(r["episodes"] == 2 for r in summary["rows"]) and (tmp_path / "figure4.png").exists()
    best = [r for r in summary["rows"] if r["variant"].startswith("Best fixed")]
    assert len(best) == 3  # one per eps, each the lower of the two fixed agents
    md = (tmp_path / "figure4.md").read_text().splitlines()
    assert len([x for x in md if x.startswith("| HalfCheetah-2x3 |")]) == 4  # one line per variant
    assert all(line.count("eps ") == 3 and "n/a" not in line for line in md if line.startswith("| HalfCheetah"))


def test_paired_interval_removes_the_shared_episode_noise_and_covers_the_shift():
    from cmba_opt.report.bootstrap import mean_difference_ci, paired_difference_ci

    rng = np.random.default_rng(5)
    cover = 0
    for _ in range(40):
        episode = rng.normal(4000.0, 800.0, 64)  # the same reset seeds: a shared per-episode level
        a, b = episode - 100.0 + rng.normal(0, 30, 64), episode + rng.normal(0, 30, 64)
        d, lo, hi = paired_difference_ci(a, b)
        _, ulo, uhi = mean_difference_ci(a, b)
        assert lo < d < hi < 0 and (hi - lo) < 0.2 * (uhi - ulo)  # resolved; unpaired it is not
        cover += lo <= -100.0 <= hi
    assert cover >= 34
    with pytest.raises(ValueError, match="same episodes"):
        paired_difference_ci(a, b[:10])


def test_recovered_share_covers_a_known_share_and_has_no_gap_without_one():
    """Clean 4000, worst 1000 before and 2500 after on a shared per-episode level: half the gap is
    recovered; the interval covers 0.5 in most of 40 draws; a baseline with no gap has no share."""
    from cmba_opt.report.bootstrap import recovered_share_ci

    rng = np.random.default_rng(6)
    cover = 0
    for _ in range(40):
        level = rng.normal(0.0, 300.0, 64)
        clean, worst_b, worst_h = (level + m + rng.normal(0, 100, 64) for m in (4000.0, 1000.0, 2500.0))
        r, lo, hi = recovered_share_ci(clean, worst_b, worst_h)
        assert lo <= r <= hi and abs(r - 0.5) < 0.1
        cover += lo <= 0.5 <= hi
    assert cover >= 34
    assert np.isnan(recovered_share_ci(worst_b, clean, worst_h)[0])
    with pytest.raises(ValueError, match="same episodes"):
        recovered_share_ci(clean, worst_b[:10], worst_h)


def test_lowest_mean_odds_split_ties_and_follow_the_sample():
    """The bootstrap odds of the lowest mean: a cell far below the others has it in every resample, two
    identical cells share it equally, the odds of a cell sum to 1, and unpaired cells are refused."""
    from cmba_opt.report.bootstrap import lowest_mean_odds

    rng = np.random.default_rng(1)
    a = rng.normal(0, 10, 64)
    far = lowest_mean_odds({"low": a - 100, "high": a + rng.normal(0, 10, 64)})
    assert far == {"low": 1.0, "high": 0.0}
    same = lowest_mean_odds({"x": a, "y": a.copy(), "above": a + 50})
    assert same == {"x": 0.5, "y": 0.5, "above": 0.0}
    close = lowest_mean_odds({"x": a, "y": a + rng.normal(0, 10, 64), "z": a + rng.normal(0, 10, 64)})
    assert abs(sum(close.values()) - 1) < 1e-12 and all(0 < v < 1 for v in close.values())
    with pytest.raises(ValueError, match="same episodes"):
        lowest_mean_odds({"x": a, "y": a[:10]})
