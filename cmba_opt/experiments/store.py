"""The results store: one SQLite row per evaluated episode.

A cell of a sweep (one task, attack, solver, selection, eps, norm, victim set, seed, models) is
identified by ``config_hash``, the SHA-256 of its canonical JSON. Rows are keyed by
``(config_hash, episode)`` and a cell's episodes are written in one transaction after the cell
finishes, so a killed sweep never leaves half a cell, and a rerun computes only the cells that are
missing: nothing is lost and nothing is doubled. Two sweeps may write one store at once: SQLite
serialises their transactions (a busy timeout of :data:`BUSY_TIMEOUT_S`), and a cell both computed
is kept once (``INSERT OR IGNORE`` on the key). The file records its schema version
(``PRAGMA user_version``); a store written by a newer version is refused, not misread.
"""

from __future__ import annotations

import csv
import hashlib
import json
import sqlite3
import time
from pathlib import Path
from typing import Any

from cmba_opt.errors import CmbaError

SCHEMA_VERSION = 3  # PRAGMA user_version of the file; a store of a newer version is refused
# version 2 added attacked_fraction (the timed attack's realised share of attacked steps per episode);
# version 3 added code (which code computed the row: the attack family's marker, ``mad:1``,
# :data:`cmba_opt.attacks.CODE_VERSIONS`); an older file gets the missing columns (NULL in its rows) when opened
BUSY_TIMEOUT_S = 300.0

SCHEMA = """
CREATE TABLE IF NOT EXISTS episodes (
    config_hash TEXT NOT NULL,
    episode INTEGER NOT NULL,
    config TEXT NOT NULL,
    task TEXT, attack TEXT, solver TEXT, selection TEXT, eps REAL, norm TEXT, victims TEXT, n_victims INTEGER,
    seed INTEGER, agents TEXT, dynamics TEXT,
    return REAL NOT NULL, length INTEGER NOT NULL,
    max_l1 REAL, max_l2 REAL, max_linf REAL, max_budget_violation REAL, steps_over_budget INTEGER,
    mean_objective REAL, mean_solver_ms REAL, mean_iterations REAL,
    created REAL, attacked_fraction REAL, code TEXT,
    PRIMARY KEY (config_hash, episode)
)
"""

COLUMNS = (
    "config_hash", "episode", "config", "task", "attack", "solver", "selection", "eps", "norm", "victims",
    "n_victims", "seed", "agents", "dynamics", "return", "length", "max_l1", "max_l2", "max_linf",
    "max_budget_violation", "steps_over_budget", "mean_objective", "mean_solver_ms", "mean_iterations", "created",
    "attacked_fraction", "code",
)  # fmt: skip

# the columns a migration adds, with their SQL types, in the order the versions added them
ADDED = (("attacked_fraction", "REAL"), ("code", "TEXT"))


def config_hash(config: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:20]


class ResultStore:
    """A SQLite file of episode rows (see module docstring)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            # a busy timeout: two sweeps writing one store wait for each other's transactions
            self.conn = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_S)
            (version,) = self.conn.execute("PRAGMA user_version").fetchone()
        except sqlite3.DatabaseError as exc:
            raise CmbaError(f"results store {self.path} is not an SQLite database ({exc}): give another --db") from None
        if version > SCHEMA_VERSION:
            self.conn.close()
            raise CmbaError(f"results store {self.path} was written by a newer cmba-opt (schema {version}, this one "
                            f"reads {SCHEMA_VERSION}): upgrade cmba-opt, or give another --db")  # fmt: skip
        try:
            self.conn.execute(SCHEMA)
            self._migrate()
        except sqlite3.OperationalError as exc:
            self.conn.close()
            if "readonly" in str(exc):
                raise CmbaError(f"results store {self.path} is read-only and of an older schema ({version}): open it "
                                "writable once (or work on a copy) so it gains the new columns") from None  # fmt: skip
            raise

    def _migrate(self) -> None:
        """Bring an older file to this version (the columns of :data:`ADDED` it lacks, NULL in its
        rows), in one write transaction that re-reads the columns, so two processes opening it at once
        both succeed; a current file is only read."""
        def state() -> tuple[list[tuple[str, str]], int]:
            have = {row[1] for row in self.conn.execute("PRAGMA table_info(episodes)")}
            return [c for c in ADDED if c[0] not in have], int(self.conn.execute("PRAGMA user_version").fetchone()[0])

        if state() == ([], SCHEMA_VERSION):
            return
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            missing, version = state()
            for name, kind in missing:
                self.conn.execute(f"ALTER TABLE episodes ADD COLUMN {name} {kind}")
            if version < SCHEMA_VERSION:
                self.conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            self.conn.execute("COMMIT")
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise

    def close(self) -> None:
        self.conn.close()

    def done(self, chash: str, episodes: int) -> bool:
        (n,) = self.conn.execute("SELECT COUNT(*) FROM episodes WHERE config_hash = ?", (chash,)).fetchone()
        return n >= episodes

    def add_cell(self, config: dict[str, Any], rows: list[dict[str, Any]]) -> int:
        """Insert a finished cell's episode rows atomically; rows already present are left as they are."""
        chash = config_hash(config)
        now = time.time()
        with self.conn:
            for r in rows:
                rec = {**r, "config_hash": chash, "config": json.dumps(config, sort_keys=True), "created": now}
                rec["victims"] = json.dumps(rec.get("victims"))
                self.conn.execute(
                    f"INSERT OR IGNORE INTO episodes ({', '.join(COLUMNS)}) VALUES ({', '.join('?' * len(COLUMNS))})",
                    [rec.get(c) for c in COLUMNS],
                )
        return len(rows)

    def rows(self, where: str = "", params: tuple = ()) -> list[dict[str, Any]]:
        cur = self.conn.execute(f"SELECT {', '.join(COLUMNS)} FROM episodes {where} ORDER BY config_hash, episode", params)
        return [dict(zip(COLUMNS, r)) for r in cur.fetchall()]

    def count(self) -> int:
        return int(self.conn.execute("SELECT COUNT(*) FROM episodes").fetchone()[0])

    def export_csv(self, out: str | Path) -> Path:
        """Every row as CSV: the columns of the table but ``config``, then :data:`CONFIG_COLUMNS` read
        from each row's config (so two cells that differ only in target or horizon are told apart)."""
        out = Path(out)
        rows = self.rows()
        with out.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=[c for c in COLUMNS if c != "config"] + list(CONFIG_COLUMNS))
            w.writeheader()
            for r in rows:
                w.writerow({**{k: v for k, v in r.items() if k != "config"}, **config_columns(json.loads(r["config"]))})
        return out


CONFIG_COLUMNS = ("cell_episodes", "max_steps", "budget", "target", "horizon", "fraction", "timing")


def config_columns(config: dict[str, Any]) -> dict[str, Any]:
    """The export columns a cell's config holds beyond the table's own: its episode count, step
    limit, budget sharing, and for cMBA its target (``paper`` = Appendix A, else
    :meth:`~cmba_opt.formulations.problems.Target.describe`), horizon (1 unless given) and the timed
    attack's fraction of attacked steps (1: every step) and timing."""
    cmba = config.get("attack") == "cmba"
    return {"cell_episodes": config.get("episodes"), "max_steps": config.get("max_steps"), "budget": config.get("budget"),
            "target": config.get("target", "paper") if cmba else None,
            "horizon": config.get("horizon", 1) if cmba else None,
            "fraction": config.get("fraction", 1.0) if cmba else None,
            "timing": config.get("timing") if cmba else None}  # fmt: skip
