"""Sweeps and the results store: a killed sweep resumes without losing or doubling episodes; Ray == local."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time

import pytest

from cmba_opt.errors import CmbaError
from cmba_opt.experiments.store import ResultStore, config_hash
from cmba_opt.experiments.sweep import cells, load_spec, run_sweep

SPEC = """
[sweep]
episodes = 2
max_steps = 150
agents = "random"

[[grid]]
tasks = ["HalfCheetah-2x3"]
attacks = ["none", "uniform", "gaussian"]
eps = [0.05, 0.2]
norms = ["inf"]
victims = [[0], [1]]
seeds = [0]
"""


# Every run below uses batch_rows = 2 (= the episodes of one cell), so each cell runs alone in its
# batch however the sweep was split, killed or distributed: the same computation path each time,
# so the numbers must match exactly (a batch of several cells would be another path, see
# tests/tolerances.py).
ONE_CELL = 2


def _key(rows):
    return sorted((r["config_hash"], r["episode"], r["return"], r["length"]) for r in rows)


def test_spec_expansion_dedupes_and_validates(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(SPEC)
    cs = cells(load_spec(p))
    assert len(cs) == 1 + 2 * 2 * 2  # "none" collapses to one cell
    p.write_text(SPEC.replace("seeds", "sedes"))
    with pytest.raises(CmbaError, match="unknown \\[\\[grid\\]\\] key 'sedes'"):
        load_spec(p)
    p.write_text(SPEC.replace("victims = [[0], [1]]", "victims = [0, 1]"))
    with pytest.raises(CmbaError, match="list of lists"):
        cells(load_spec(p))
    p.write_text(SPEC.replace('"uniform"', '"unifrom"'))
    with pytest.raises(CmbaError, match="unknown attack 'unifrom'"):
        cells(load_spec(p))
    p.write_text(SPEC.replace("eps = [0.05, 0.2]", "eps = [0.05, 0.05, 0.2]").replace('norms = ["inf"]', 'norms = ["inf", "linf"]'))
    assert len(cells(load_spec(p))) == 1 + 2 * 2 * 2  # the same cell spelled twice runs once
    p.write_text("[[grid\n")
    with pytest.raises(CmbaError, match="not valid TOML"):
        load_spec(p)


def test_killed_sweep_resumes_without_loss_or_doubles(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC)
    db = tmp_path / "r.sqlite"
    cmd = [sys.executable, "-m", "cmba_opt.cli", "sweep", str(spec), "--db", str(db), "--workers", "1", "--batch-rows", str(ONE_CELL), "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 600  # generous: on a loaded machine the subprocess takes a while to start
    n = 0
    while time.time() < deadline and n < 4:
        time.sleep(0.2)
        assert proc.poll() is None, f"the sweep exited (status {proc.returncode}) before it could be killed"
        if db.exists():
            try:
                n = sqlite3.connect(db).execute("SELECT COUNT(*) FROM episodes").fetchone()[0]
            except sqlite3.OperationalError:
                n = 0
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    store = ResultStore(db)
    part = store.count()
    total_cells = len(cells(load_spec(spec)))
    assert 0 < part < 2 * total_cells and part % 2 == 0  # whole cells only
    counts = run_sweep(load_spec(spec), store, workers=1, progress=False, batch_rows=ONE_CELL)
    assert counts["skipped"] == part // 2 and counts["run"] == total_cells - part // 2 and counts["failed"] == 0
    resumed = store.rows()
    assert len(resumed) == 2 * total_cells == len({(r["config_hash"], r["episode"]) for r in resumed})
    fresh = ResultStore(tmp_path / "fresh.sqlite")
    run_sweep(load_spec(spec), fresh, workers=2, progress=False, batch_rows=ONE_CELL)
    assert _key(fresh.rows()) == _key(resumed)  # same numbers as an uninterrupted run
    assert run_sweep(load_spec(spec), store, workers=1, progress=False) == {"run": 0, "skipped": total_cells, "failed": 0}
    out = store.export_csv(tmp_path / "r.csv")
    assert out.read_text().count("\n") == 1 + 2 * total_cells


def test_ray_executor_gives_the_same_rows_as_local(tmp_path):
    ray = pytest.importorskip("ray")
    spec = load_spec_text(tmp_path, SPEC.replace('attacks = ["none", "uniform", "gaussian"]', 'attacks = ["uniform"]'))
    local, remote = ResultStore(tmp_path / "l.sqlite"), ResultStore(tmp_path / "r.sqlite")
    run_sweep(spec, local, workers=1, progress=False, batch_rows=ONE_CELL)
    try:
        run_sweep(spec, remote, executor="ray", workers=2, progress=False, batch_rows=ONE_CELL)
    finally:
        ray.shutdown()
    assert _key(local.rows()) == _key(remote.rows()) and len(local.rows()) == 8


def load_spec_text(tmp_path, text):
    p = tmp_path / "spec.toml"
    p.write_text(text)
    return load_spec(p)


def test_jobs_hold_whole_cells_of_one_task_and_feed_every_worker(tmp_path):
    from cmba_opt.experiments.sweep import plan_jobs, with_model_ids

    text = SPEC.replace('tasks = ["HalfCheetah-2x3"]', 'tasks = ["HalfCheetah-2x3", "Walker2d-2x3"]')
    spec = load_spec_text(tmp_path, text)
    todo = [with_model_ids(c) for c in cells(spec)]
    for workers, batch_rows in ((1, 1024), (2, 1024), (1, 4), (3, 2)):
        jobs = plan_jobs(todo, workers, batch_rows)
        flat = [c for j in jobs for c in j]
        assert sorted(map(str, flat)) == sorted(map(str, todo))  # every cell exactly once
        for job in jobs:
            assert len({(c["task"], c["episodes"], c["max_steps"]) for c in job}) == 1
            assert len(job) * 2 <= max(batch_rows, 2)
        per_task = {t: sum(1 for j in jobs if j[0]["task"] == t) for t in ("HalfCheetah-2x3", "Walker2d-2x3")}
        assert min(per_task.values()) >= min(workers, 9)
    assert cells(spec) == cells(load_spec_text(tmp_path, text.replace("[sweep]\n", "[sweep]\nbatch_rows = 8\n")))
    # the report's cells on two workers: the two jobs' planned costs differ by at most one cell's
    from cmba_opt.experiments.sweep import step_cost
    from cmba_opt.report.robustness import report_spec
    from cmba_opt.tasks import get_task

    report = [with_model_ids(c) for c in cells(report_spec(get_task("HalfCheetah-2x3"), "zoo", "zoo", [0.1], 4, 500,
                                                           "default"))]  # fmt: skip
    jobs = plan_jobs(report, 2, 1024)
    assert sum(map(len, jobs)) == len(report) == 15  # with Lin et al. on the zoo adversary's seat
    model = [j for j in jobs if j[0]["dynamics"]]  # cMBA and the strongest attack (those that load f_d)
    assert len(model) == 2 and all(any(c["attack"] == "cmba" for c in j) for j in model)
    a, b = (sum(map(step_cost, j)) for j in model)
    assert abs(a - b) <= max(step_cost(c) for j in model for c in j)
    with pytest.raises(CmbaError, match="batch_rows must be >= 1"):
        plan_jobs(todo, 1, 0)


def test_a_sweep_target_is_its_own_cell_and_the_paper_target_keeps_old_hashes(tmp_path):
    from cmba_opt.experiments.store import config_hash
    from cmba_opt.report.tables import label

    p = tmp_path / "s.toml"
    p.write_text(SPEC.replace('attacks = ["none", "uniform", "gaussian"]', 'attacks = ["cmba"]')
                 .replace("seeds = [0]", 'seeds = [0]\ntargets = ["paper", "torso_angle=3.14", "1=3.14"]'))  # fmt: skip
    cs = cells(load_spec(p))
    assert len(cs) == 2 * 2 * 2  # the two spellings of one target are one cell
    paper = [c for c in cs if "target" not in c]
    assert len(paper) == 4 and all(c["target"] == "1=3.14" for c in cs if c not in paper)
    # a paper-target cell hashes as it did before targets were a grid key
    p.write_text(SPEC.replace('attacks = ["none", "uniform", "gaussian"]', 'attacks = ["cmba"]'))
    assert {config_hash(c) for c in cells(load_spec(p))} == {config_hash(c) for c in paper}
    assert label(next(c for c in cs if "target" in c), 2) == "cMBA [1=3.14] (agent 0)"
    p.write_text(SPEC.replace("seeds = [0]", "seeds = [0]\ntargets = [3.14]"))
    with pytest.raises(CmbaError, match="targets are strings"):
        cells(load_spec(p))
    p.write_text(SPEC.replace("seeds = [0]", 'seeds = [0]\ntargets = ["tilt=1"]'))
    assert len(cells(load_spec(p))) == 1 + 2 * 2 * 2  # no cmba in the grid: its options are not read
    p.write_text(SPEC.replace('"gaussian"]', '"cmba"]').replace("seeds = [0]", 'seeds = [0]\ntargets = ["tilt=1"]'))
    with pytest.raises(CmbaError, match="neither a state index"):
        cells(load_spec(p))


def test_a_sweep_horizon_is_its_own_cell_and_needs_pgd_or_casadi(tmp_path):
    from cmba_opt.experiments.store import config_hash
    from cmba_opt.report.tables import label

    p = tmp_path / "s.toml"
    cmba = SPEC.replace('attacks = ["none", "uniform", "gaussian"]', 'attacks = ["cmba"]')
    p.write_text(cmba)
    one = {config_hash(c) for c in cells(load_spec(p))}
    p.write_text(cmba.replace("seeds = [0]", "seeds = [0]\nhorizons = [1, 3]"))
    cs = cells(load_spec(p))
    assert len(cs) == 2 * len(one) and {config_hash(c) for c in cs if "horizon" not in c} == one
    assert label(next(c for c in cs if c.get("horizon") == 3), 2) == "cMBA [T=3] (agent 0)"
    p.write_text(cmba.replace("seeds = [0]", 'seeds = [0]\nhorizons = [3]\nsolver = ["casadi"]'))
    assert [c["solver"] for c in cells(load_spec(p))] == ["casadi"] * len(one)
    p.write_text(cmba.replace("seeds = [0]", 'seeds = [0]\nhorizons = [3]\nsolver = ["miqp"]'))
    with pytest.raises(CmbaError, match="need solver.*MIQP checker"):
        cells(load_spec(p))
    p.write_text(cmba.replace("seeds = [0]", "seeds = [0]\nhorizons = [0]"))
    with pytest.raises(CmbaError, match="integers >= 1"):
        cells(load_spec(p))
    p.write_text(cmba.replace("seeds = [0]", 'seeds = [0]\nhorizons = [3]\nselection = ["exact"]'))
    with pytest.raises(CmbaError, match="exact"):
        cells(load_spec(p))
    # a task without a paper target sweeps its noise cells; cMBA on it needs a target
    p.write_text(SPEC.replace("HalfCheetah-2x3", "Hopper-3x1"))
    assert len(cells(load_spec(p))) == 1 + 2 * 2 * 2
    p.write_text(cmba.replace("HalfCheetah-2x3", "Hopper-3x1"))
    with pytest.raises(CmbaError, match="no paper target.*KEY=VALUE"):
        cells(load_spec(p))


def test_csv_export_names_each_cells_target_and_horizon(tmp_path):
    import csv

    p = tmp_path / "s.toml"
    p.write_text(SPEC.replace('attacks = ["none", "uniform", "gaussian"]', 'attacks = ["uniform", "cmba"]')
                 .replace("seeds = [0]", 'seeds = [0]\ntargets = ["paper", "1=3.14"]\nhorizons = [1, 3]'))  # fmt: skip
    every = cells(load_spec(p))
    cs = [c for c in every if c["eps"] == every[0]["eps"] and c["victims"] == [0]]
    store = ResultStore(tmp_path / "r.sqlite")
    for c in cs:  # a row per cell is enough: export reads the config, not the numbers
        store.add_cell(c, [{"episode": 0, "task": c["task"], "attack": c["attack"], "return": 1.0, "length": 1}])
    with store.export_csv(tmp_path / "r.csv").open() as f:
        got = sorted((r["attack"], r["target"], r["horizon"], r["cell_episodes"]) for r in csv.DictReader(f))
    assert got == [("cmba", "1=3.14", "1", "2"), ("cmba", "1=3.14", "3", "2"), ("cmba", "paper", "1", "2"),
                   ("cmba", "paper", "3", "2"), ("uniform", "", "", "2")]  # fmt: skip


def test_a_version_1_store_gains_the_new_columns_and_keeps_its_rows(tmp_path):
    """Schema 2 added attacked_fraction, schema 3 the code marker: a store written before them opens,
    its rows read back as they were (the new columns NULL), and new rows store them."""
    path = tmp_path / "v1.sqlite"
    con = sqlite3.connect(path)
    con.execute("""CREATE TABLE episodes (config_hash TEXT NOT NULL, episode INTEGER NOT NULL, config TEXT NOT NULL,
        task TEXT, attack TEXT, solver TEXT, selection TEXT, eps REAL, norm TEXT, victims TEXT, n_victims INTEGER,
        seed INTEGER, agents TEXT, dynamics TEXT, return REAL NOT NULL, length INTEGER NOT NULL, max_l1 REAL,
        max_l2 REAL, max_linf REAL, max_budget_violation REAL, steps_over_budget INTEGER, mean_objective REAL,
        mean_solver_ms REAL, mean_iterations REAL, created REAL, PRIMARY KEY (config_hash, episode))""")
    con.execute("INSERT INTO episodes (config_hash, episode, config, attack, return, length) "
                "VALUES ('old', 0, '{}', 'cmba', 12.5, 3)")  # fmt: skip
    con.execute("PRAGMA user_version = 1")
    con.commit()
    con.close()
    store = ResultStore(path)
    (old,) = store.rows("WHERE config_hash = 'old'")
    assert old["return"] == 12.5 and old["length"] == 3 and old["attacked_fraction"] is None and old["code"] is None
    cell = {"task": "Walker2d-2x3", "attack": "cmba", "fraction": 0.25}
    store.add_cell(cell, [{"episode": 0, "attack": "cmba", "return": 1.0, "length": 1, "attacked_fraction": 0.2,
                           "code": "cmba:1"}])  # fmt: skip
    (new,) = store.rows("WHERE config_hash = ?", (config_hash(cell),))
    assert new["attacked_fraction"] == 0.2 and new["code"] == "cmba:1"
    store.close()
    assert sqlite3.connect(path).execute("PRAGMA user_version").fetchone()[0] == 3


def test_presets_in_a_spec_keep_the_paper_cells_and_learned_selection_single_start():
    from cmba_opt.report.specs import spec
    from cmba_opt.solvers.presets import DEFAULT_ACTION, PAPER

    paper = {config_hash(c) for c in cells(spec("table1"))}
    for c in cells(spec("table1", preset="default")):
        if c["attack"] != "cmba":
            assert c["solver_options"] == {} and config_hash(c) in paper  # baselines: the same cells
        elif c["selection"] == "learned":  # Algorithm 3 keeps the paper's single start: the same cells
            assert c["solver_defaults"] == PAPER and config_hash(c) in paper
        else:
            # Table 1 is Ant-4x2's, whose stored default cells ran default-action (the spec names it,
            # report/specs.py:LEGACY_DEFAULT; default there is default-target since 2026-12-21)
            assert c["solver_defaults"] == DEFAULT_ACTION and config_hash(c) not in paper


def test_attack_options_reach_the_model_free_families_from_a_spec():
    """``[sweep] attack_options`` is a cell key of the families that read it (MAD, the critic attack,
    Lin et al.) and of no other; without it a MAD cell keeps the config it always had (so stored
    cells keep their hashes); the run builds the attack with the options, and a family asked for a
    setting it does not read is refused."""
    from cmba_opt.agents import load_agents
    from cmba_opt.attacks import make_attack
    from cmba_opt.experiments.sweep import settings_of
    from cmba_opt.tasks import get_task

    grid = [{"tasks": ["HalfCheetah-2x3"], "attacks": ["uniform", "mad", "cmba"], "eps": [0.1]}]
    plain = {c["attack"]: c for c in cells({"grid": grid})}
    tuned = {c["attack"]: c for c in cells({"sweep": {"attack_options": {"restarts": 4, "steps": 5}}, "grid": grid})}
    assert "attack_options" not in plain["mad"] and tuned["mad"]["attack_options"] == {"restarts": 4, "steps": 5}
    assert config_hash(tuned["uniform"]) == config_hash(plain["uniform"])  # noise reads no search options
    assert config_hash(tuned["cmba"]) == config_hash(plain["cmba"])
    assert config_hash(tuned["mad"]) != config_hash(plain["mad"])
    task = get_task("HalfCheetah-2x3")
    attack = make_attack("mad", task, team=load_agents("zoo", task), **settings_of(tuned["mad"]))
    assert attack.options["restarts"] == 4 and attack.options["steps"] == 5 and attack.preset == "search-32x30"
    # a preset is recorded by its options (as cMBA's solver_defaults): the default (mad-default, which is
    # search-32x30 under linf) and search-32x30 by name are one cell; changing a preset is another cell
    from cmba_opt.solvers.presets import SEARCH_32X30

    strong = {c["attack"]: c for c in cells({"sweep": {"attack_options": "search-32x30"}, "grid": grid})}["mad"]
    assert strong["attack_defaults"] == SEARCH_32X30 and "attack_options" not in strong
    assert config_hash(strong) == config_hash(plain["mad"])
    attack = make_attack("mad", task, team=load_agents("zoo", task), **settings_of(strong))
    assert attack.preset == "search-32x30" and attack.options["restarts"] == 32
    # the settings the stored cells ran record nothing, so those cells keep their hashes
    legacy = {c["attack"]: c for c in cells({"sweep": {"attack_options": "mad-8x30"}, "grid": grid})}["mad"]
    assert "attack_defaults" not in legacy and "attack_options" not in legacy
    assert make_attack("mad", task, team=load_agents("zoo", task), **settings_of(legacy)).preset == "mad-8x30"
    with pytest.raises(CmbaError, match="mad has no option 'restart'"):
        cells({"sweep": {"attack_options": {"restart": 4}}, "grid": grid})  # refused when the sweep is planned
    with pytest.raises(CmbaError, match="mad option update='bogus'"):
        cells({"sweep": {"attack_options": {"update": "bogus"}}, "grid": grid})
    assert make_attack("mad", task, team=load_agents("zoo", task), eps=0.1, target="paper").preset == "search-32x30"
    with pytest.raises(CmbaError, match="attack_options is one of the options of the adversarial-policy, mad, critic"):
        make_attack("uniform", task, eps=0.1, attack_options={"restarts": 4})
    with pytest.raises(CmbaError, match="mad has no option 'restart'"):
        make_attack("mad", task, team=load_agents("zoo", task), eps=0.1, attack_options={"restart": 4})


def test_a_sweep_names_the_critic_of_the_cells_that_read_one(tmp_path):
    """``[sweep] critic = PATH``: the cells of families that read a critic record it (and its file's
    hash once planned); the other cells keep the configs, and so the hashes, they had without it; a
    path to the family's own zoo critic is recorded as ``zoo`` (one file, one name)."""
    import shutil

    from cmba_opt.agents.zoo import ZOO_DIR
    from cmba_opt.attacks.lookahead import StrongestAttack
    from cmba_opt.experiments.store import config_hash
    from cmba_opt.experiments.sweep import with_model_ids

    zoo = ZOO_DIR / "HalfCheetah-6x1" / "critic"
    for suffix in (".safetensors", ".json"):
        shutil.copy(zoo.with_suffix(suffix), tmp_path / f"critic{suffix}")
    path = str(tmp_path / "critic")
    grid = [{"tasks": ["HalfCheetah-6x1"], "attacks": ["critic", "cmba", "mad", "strongest"], "eps": [0.1], "victims": [[2]]}]
    plain = cells({"sweep": {"episodes": 2, "max_steps": 5}, "grid": grid})
    named = cells({"sweep": {"episodes": 2, "max_steps": 5, "critic": path}, "grid": grid})
    for p, n in zip(plain, named):
        if p["attack"] in ("critic", "strongest"):
            assert "critic" not in p and n["critic"] == path
            assert with_model_ids(n)["critic"].startswith(path + "@")
        else:
            assert config_hash(p) == config_hash(n)
    # each family's own zoo critic: the critic attack's is the clean team's, the strongest attack's the
    # task's critic-mad where the zoo ships one
    own = {"critic": zoo, "strongest": ZOO_DIR / "HalfCheetah-6x1" / StrongestAttack.zoo_critic("HalfCheetah-6x1")}
    for family, file in own.items():
        as_path = cells({"sweep": {"episodes": 2, "max_steps": 5, "critic": str(file) + ".safetensors"}, "grid": grid})
        for a, p in zip(as_path, plain):
            if a["attack"] in (family, "cmba", "mad"):
                assert config_hash(with_model_ids(a)) == config_hash(with_model_ids(p)), (family, a["attack"])


def test_the_strongest_attack_is_the_step_only_up_to_the_tasks_step_range():
    """HalfCheetah-6x1 ships a ``Q^MAD`` whose step is the strongest attack up to linf eps 0.1
    (:data:`~cmba_opt.solvers.presets.STEP_EPS_MAX`): a sweep cell at 0.1 records the zoo's
    ``critic-mad`` and the step's options, one at 0.2 the clean critic and the clean-critic preset
    (the cell the previous preset stored, by its hash); the attack that ``load_models`` and
    ``make_attack`` build at each eps reads the same critic and runs the same options."""
    from cmba_opt.agents import load_agents
    from cmba_opt.attacks import make_attack
    from cmba_opt.attacks.registry import load_models
    from cmba_opt.experiments.sweep import with_model_ids
    from cmba_opt.solvers.presets import STEP_EPS_MAX, STRONGEST, STRONGEST_STEP, step_covers
    from cmba_opt.tasks import get_task

    name = "HalfCheetah-6x1"
    assert step_covers(name, STEP_EPS_MAX[name]) and not step_covers(name, 0.2)
    assert step_covers(name, 0.2, norm=1) and step_covers("HalfCheetah-2x3", 0.2)
    # and only at a budget the zoo's Q^MAD was fitted at: at another eps or norm the clean critic's preset
    from cmba_opt.attacks.lookahead import StrongestAttack

    assert [StrongestAttack.zoo_critic("HalfCheetah-2x3", e) for e in (0.05, 0.15)] == ["critic-mad", "critic"]
    assert StrongestAttack.zoo_critic("HalfCheetah-2x3", 0.1, norm=1) == "critic"
    grid = [{"tasks": [name], "attacks": ["strongest"], "eps": [0.1, 0.2], "victims": [[3]]}]
    planned = {c["eps"]: c for c in cells({"sweep": {"episodes": 2, "max_steps": 5}, "grid": grid})}
    task = get_task(name)
    team = load_agents("zoo", task)
    for eps, stem, table in ((0.1, "critic-mad", STRONGEST_STEP), (0.2, "critic", STRONGEST)):
        ids = with_model_ids(planned[eps])
        assert ids["critic"].startswith("zoo@"), ids["critic"]
        models = load_models("strongest", task, team=team, victims=(3,), eps=eps)
        assert models["critic"].path == ("zoo" if stem == "critic" else f"zoo {stem}")
        assert models["critic"].conditioned == (stem == "critic-mad")
        attack = make_attack("strongest", task, **models, eps=eps, victims=(3,))
        want = table.get(name, table["*"])
        assert {k: attack.opts[k] for k in want} == want
    # the two cells read different critics: their recorded model ids differ
    assert with_model_ids(planned[0.1])["critic"] != with_model_ids(planned[0.2])["critic"]


def test_a_step_cell_above_the_range_reads_the_conditioned_critic_for_its_victim_only():
    """:data:`~cmba_opt.solvers.presets.STEP_AT`: above Ant-4x2's range (0.05), its victim 1 at linf 0.075
    runs the step without ``dx = 0`` on the zoo's ``critic-mad``, its victim 0 at the same eps the
    clean-critic preset on the clean critic: the planned cells record those critics and options, and
    the attacks ``load_models`` and ``make_attack`` build read the same."""
    from cmba_opt.agents import load_agents
    from cmba_opt.attacks import make_attack
    from cmba_opt.attacks.registry import load_models
    from cmba_opt.experiments.sweep import with_model_ids
    from cmba_opt.solvers.presets import STEP_AT, STRONGEST, step_covers
    from cmba_opt.tasks import get_task

    name = "Ant-4x2"
    assert step_covers(name, 0.075, victims=(1,)) and not step_covers(name, 0.075, victims=(0,))
    assert not step_covers(name, 0.075, victims=(1, 2)) and not step_covers(name, 0.075)  # another group, or none
    assert step_covers(name, 0.075, norm=1, victims=(0,))  # under another norm the step at every eps, as before
    grid = [{"tasks": [name], "attacks": ["strongest"], "eps": [0.075], "victims": [[0], [1]]}]
    planned = {c["victims"][0]: c for c in cells({"sweep": {"episodes": 2, "max_steps": 5}, "grid": grid})}
    want = {1: STEP_AT[name][(0.075, (1,))], 0: STRONGEST[name]}
    assert {k: planned[1]["attack_options"][k] for k in want[1]} == want[1]
    assert {k: planned[0]["attack_options"][k] for k in want[0]} == want[0]
    assert with_model_ids(planned[0])["critic"] != with_model_ids(planned[1])["critic"]
    task = get_task(name)
    team = load_agents("zoo", task)
    for v, conditioned in ((1, True), (0, False)):
        models = load_models("strongest", task, team=team, victims=(v,), eps=0.075)
        assert models["critic"].conditioned == conditioned
        attack = make_attack("strongest", task, **models, eps=0.075, victims=(v,))
        assert {k: attack.opts[k] for k in want[v]} == want[v]


def test_the_experiments_name_the_preset_their_stored_ant_cells_ran():
    """``default`` on Ant-4x2 under linf is ``default-target`` since 2026-12-21; the experiments' specs
    pin their Ant-4x2 cMBA cells to ``default-action`` (what the stored cells ran), learned selection
    keeps the paper's single start, and a user's sweep with ``default`` plans ``default-target``."""
    from cmba_opt.report.specs import spec
    from cmba_opt.solvers.presets import DEFAULT_ACTION, DEFAULT_TARGET, PAPER

    for name in ("linf-grid", "timed", "cmba-d", "table1"):
        for c in cells(spec(name, preset="default")):
            if c["attack"] == "cmba" and c["task"] == "Ant-4x2":
                want = PAPER if c["selection"] == "learned" else DEFAULT_ACTION
                assert c["solver_defaults"] == want, (name, c["selection"])
    user = {"sweep": {"solver_options": "default"},
            "grid": [{"tasks": ["Ant-4x2"], "attacks": ["cmba"], "eps": [0.1], "norms": ["inf"]}]}
    assert [c["solver_defaults"] for c in cells(user)] == [DEFAULT_TARGET]


_POOL_SCRIPT = """
import multiprocessing as mp, os, signal, sys, time
from concurrent.futures import ProcessPoolExecutor
from cmba_opt.experiments.sweep import init_worker
if __name__ == "__main__":
    pool = ProcessPoolExecutor(2, mp_context=mp.get_context("spawn"), initializer=init_worker)
    pids = {pool.submit(os.getpid).result() for _ in range(8)}
    [pool.submit(time.sleep, 300) for _ in range(2)]
    print(" ".join(map(str, pids)), flush=True)
    time.sleep(1)
    os.kill(os.getpid(), signal.SIGKILL)  # the sweep's own process only: its workers are not signalled
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has exited
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_killed_sweep_leaves_no_worker_running(tmp_path):
    """A sweep's process killed alone (``kill PID``, not its process group) takes its spawn workers with it."""
    script = tmp_path / "pool.py"
    script.write_text(_POOL_SCRIPT)
    out = tmp_path / "pids.txt"
    with open(out, "w") as fh:  # a file, not a pipe: a surviving worker would hold a pipe open
        proc = subprocess.run([sys.executable, str(script)], stdout=fh, stderr=subprocess.STDOUT, timeout=300)
    assert proc.returncode == -signal.SIGKILL, out.read_text()[-2000:]
    pids = [int(p) for p in out.read_text().split()]
    assert len(pids) >= 1
    deadline = time.time() + 30
    while time.time() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.2)
    survivors = [p for p in pids if _alive(p)]
    for p in survivors:
        os.kill(p, signal.SIGKILL)
    assert not survivors, f"workers {survivors} outlived the sweep"
