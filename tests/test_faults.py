"""Faults: a sweep killed with SIGKILL at random points and resumed, again and again, loses and
doubles no episode; two sweeps writing one store at once lose no rows; a Ray worker killed
mid-cell leaves no partial cell and the cell is rerun.

Every run uses ``batch_rows = 2`` (one cell of 2 episodes per job), so each cell runs alone in its
batch however often the sweep was killed: the same computation path, so the resumed numbers must
equal an uninterrupted run's exactly (tests/tolerances.py).
"""

from __future__ import annotations

import os
import random
import signal
import sqlite3
import subprocess
import sys
import time

import pytest

from cmba_opt.experiments.store import ResultStore
from cmba_opt.experiments.sweep import cells, load_spec, run_cells, run_sweep

SPEC = """
[sweep]
episodes = 2
max_steps = 150
agents = "random"

[[grid]]
tasks = ["HalfCheetah-2x3"]
attacks = ["uniform", "gaussian"]
eps = [0.025, 0.05, 0.075, 0.1, 0.125, 0.15, 0.175, 0.2]
victims = [[0], [1]]
seeds = [0, 1, 2]
"""
SMALL = SPEC.replace("eps = [0.025, 0.05, 0.075, 0.1, 0.125, 0.15, 0.175, 0.2]", "eps = [0.1, 0.2]")
ONE_CELL = 2
KILLS = 20


def _key(rows):
    return sorted((r["config_hash"], r["episode"], r["return"], r["length"]) for r in rows)


def _cmd(spec, db):
    return [sys.executable, "-m", "cmba_opt.cli", "sweep", str(spec), "--db", str(db), "--workers", "1",
            "--batch-rows", str(ONE_CELL), "--no-progress"]  # fmt: skip


def _whole_cells(db) -> tuple[int, int]:
    """(rows, cells) of the store; every cell present holds exactly its 2 episodes."""
    if not db.exists():
        return 0, 0
    con = sqlite3.connect(db, timeout=60)
    try:
        counts = [n for (n,) in con.execute("SELECT COUNT(*) FROM episodes GROUP BY config_hash")]
    except sqlite3.OperationalError:  # killed before the table was made
        counts = []
    con.close()
    assert all(n == ONE_CELL for n in counts), counts
    return sum(counts), len(counts)


def test_sweep_killed_at_random_many_times_loses_and_doubles_nothing(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC)
    total = len(cells(load_spec(spec)))
    fresh = ResultStore(tmp_path / "fresh.sqlite")
    run_sweep(load_spec(spec), fresh, workers=1, progress=False, batch_rows=ONE_CELL)
    want = _key(fresh.rows())
    assert len(want) == ONE_CELL * total

    def resume_and_check(db) -> None:
        counts = run_sweep(load_spec(spec), ResultStore(db), workers=1, progress=False, batch_rows=ONE_CELL)
        assert counts["failed"] == 0 and counts["run"] + counts["skipped"] == total
        rows = ResultStore(db).rows()
        assert len(rows) == ONE_CELL * total == len({(r["config_hash"], r["episode"]) for r in rows})
        assert _key(rows) == want  # the numbers of an uninterrupted run

    rng = random.Random(0)
    kills, stores = 0, [tmp_path / "r0.sqlite"]
    while kills < KILLS:
        db = stores[-1]
        proc = subprocess.Popen(_cmd(spec, db), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)  # fmt: skip
        time.sleep(rng.uniform(0.5, 3.0))  # start-up (imports), a solve, or a store write
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            kills += 1
        proc.wait()
        if _whole_cells(db)[1] == total:  # a fast machine finished this store between kills: start another
            resume_and_check(db)
            stores.append(tmp_path / f"r{len(stores)}.sqlite")
    resume_and_check(stores[-1])


def test_two_sweeps_writing_one_store_at_once_lose_no_rows(tmp_path):
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text(SMALL.replace("seeds = [0, 1, 2]", "seeds = [0, 1]"))
    b.write_text(SMALL.replace("seeds = [0, 1, 2]", "seeds = [1, 2]"))  # half the cells shared, half its own
    want = {str(sorted(c.items())) for s in (a, b) for c in cells(load_spec(s))}
    db = tmp_path / "r.sqlite"
    procs = [subprocess.Popen(_cmd(s, db), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for s in (a, b)]
    for p in procs:
        _, err = p.communicate(timeout=900)
        assert p.returncode == 0, err[-2000:]
    rows = ResultStore(db).rows()
    assert len(rows) == ONE_CELL * len(want) == len({(r["config_hash"], r["episode"]) for r in rows})


def die_once_then_run(group):
    """A Ray task body that kills its own worker process (SIGKILL) the first time it meets a marker."""
    marker = os.environ.get("CMBA_TEST_DIE_ONCE")
    if marker and not os.path.exists(marker):
        open(marker, "w").close()
        run_cells(group[:1])  # a cell is half way: its rows exist only in this process
        os.kill(os.getpid(), signal.SIGKILL)
    return run_cells(group)


def test_a_ray_worker_killed_mid_cell_leaves_no_partial_cell_and_the_cell_reruns(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")
    p = tmp_path / "s.toml"
    p.write_text(SMALL.replace("seeds = [0, 1, 2]", "seeds = [0]"))
    marker = tmp_path / "died"
    monkeypatch.setenv("CMBA_TEST_DIE_ONCE", str(marker))
    store = ResultStore(tmp_path / "r.sqlite")
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": {"CMBA_TEST_DIE_ONCE": str(marker)}})  # fmt: skip
        counts = run_sweep(load_spec(p), store, executor="ray", workers=2, progress=False, batch_rows=ONE_CELL,
                           runner=die_once_then_run)  # fmt: skip
    finally:
        ray.shutdown()
    assert marker.exists()  # a worker did die mid-cell
    total = len(cells(load_spec(p)))
    assert counts == {"run": total, "skipped": 0, "failed": 0}
    rows = store.rows()
    assert len(rows) == ONE_CELL * total == len({(r["config_hash"], r["episode"]) for r in rows})
    local = ResultStore(tmp_path / "l.sqlite")
    run_sweep(load_spec(p), local, workers=1, progress=False, batch_rows=ONE_CELL)
    assert _key(local.rows()) == _key(rows)
