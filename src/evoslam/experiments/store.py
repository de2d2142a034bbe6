"""The SQLite store of experiment runs.

Each finished run is written in one transaction (its row and its
per-generation history), so a killed process leaves only whole runs behind,
and a re-run skips the runs already stored. The database is in WAL mode; one
process (the runner) writes, workers only compute.

Each test keeps the number its runs' seeds derive from (table ``tests``), so its seeds do
not hang on how its settings are named. A store says its layout (SQLite's
``user_version``); one written by an earlier version is brought to this one once, when it
is opened (:data:`MIGRATIONS`): its tests, parameters and settings at today's names.
"""

from __future__ import annotations

import json
import sqlite3
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from evoslam.config.schema import current_name, upgrade
from evoslam.errors import InputError
from evoslam.results import jsonable

SCHEMA = """
CREATE TABLE IF NOT EXISTS experiments (
    name TEXT PRIMARY KEY,
    source TEXT,
    spec TEXT NOT NULL,
    varied TEXT NOT NULL,
    created REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS runs (
    experiment TEXT NOT NULL REFERENCES experiments(name),
    test TEXT NOT NULL,
    test_index INTEGER NOT NULL,
    run INTEGER NOT NULL,
    seed INTEGER NOT NULL,
    params TEXT NOT NULL,
    config TEXT NOT NULL,
    status TEXT NOT NULL,
    error TEXT,
    best_fitness REAL,
    evaluations INTEGER,
    ate REAL,
    map_iou REAL,
    metrics TEXT NOT NULL,
    wall_s REAL,
    host TEXT,
    finished REAL NOT NULL,
    PRIMARY KEY (experiment, test, run)
);
CREATE TABLE IF NOT EXISTS tests (
    experiment TEXT NOT NULL,
    test TEXT NOT NULL,
    identity INTEGER NOT NULL,
    PRIMARY KEY (experiment, test)
);
CREATE TABLE IF NOT EXISTS history (
    experiment TEXT NOT NULL,
    test TEXT NOT NULL,
    run INTEGER NOT NULL,
    generation INTEGER NOT NULL,
    evaluations INTEGER NOT NULL,
    best REAL NOT NULL,
    mean REAL NOT NULL,
    worst REAL NOT NULL,
    terms TEXT NOT NULL,
    PRIMARY KEY (experiment, test, run, generation)
);
"""


_ROW = {"generation", "evaluations", "best", "mean", "worst"}


def _renamed(d: dict[str, Any]) -> dict[str, Any]:
    """Flat settings (``section.name``: value) at today's names."""
    return {current_name(k): v for k, v in d.items()}


def _tests_kept(db: sqlite3.Connection) -> None:
    """Layout 1 → 2: each test's seed number kept in ``tests`` (before, the number was a
    hash of the test's name, whose moved settings kept their old names), the test named
    by today's setting names, and every stored setting at its place today."""
    tests = db.execute("SELECT DISTINCT experiment, test FROM runs").fetchall()
    for exp, old in tests:
        new = json.dumps(_renamed(json.loads(old)), sort_keys=True)
        db.execute(
            "INSERT OR IGNORE INTO tests VALUES (?,?,?)", (exp, new, zlib.crc32(old.encode()))
        )
        for table in ("runs", "history"):
            db.execute(f"UPDATE {table} SET test=? WHERE experiment=? AND test=?", (new, exp, old))
    rows = db.execute("SELECT rowid, params, config FROM runs").fetchall()
    for rowid, params, config in rows:
        db.execute(
            "UPDATE runs SET params=?, config=? WHERE rowid=?",
            (
                json.dumps(_renamed(json.loads(params)), sort_keys=True),
                json.dumps(upgrade(json.loads(config))[0], sort_keys=True),
                rowid,
            ),
        )
    for name, spec, varied in db.execute("SELECT name, spec, varied FROM experiments").fetchall():
        s = json.loads(spec)
        s.update({k: _renamed(s.get(k, {})) for k in ("base", "grid", "zip")})
        names = [current_name(k) for k in json.loads(varied)]
        db.execute(
            "UPDATE experiments SET spec=?, varied=? WHERE name=?",
            (json.dumps(s, sort_keys=True), json.dumps(names), name),
        )


MIGRATIONS: tuple[tuple[int, Callable[[sqlite3.Connection], None]], ...] = ((2, _tests_kept),)
"""The store's migrations in order: the layout each brings a store to, and the step."""
VERSION = MIGRATIONS[-1][0]
"""The store layout this version writes."""


def _terms(h: dict[str, Any]) -> dict[str, Any]:
    """A history row's extra columns: the best's fitness terms (``best_f1`` → ``f1``) and
    tracked values (``ate``, ``wall_s``)."""
    return {k[5:] if k.startswith("best_") else k: v for k, v in h.items() if k not in _ROW}


class Store:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.db = sqlite3.connect(self.path, timeout=30.0)
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=FULL")
            made = self.db.execute("SELECT 1 FROM sqlite_master WHERE name='runs'").fetchone()
            self.db.executescript(SCHEMA)
            self._migrate(bool(made))
        except (OSError, sqlite3.OperationalError) as exc:  # a folder below a file, no rights
            msg = getattr(exc, "strerror", None) or str(exc)
            raise InputError(f"cannot open the experiment database ({msg})", self.path) from None
        except sqlite3.DatabaseError as exc:
            raise InputError(f"not an evoslam experiment database ({exc})", self.path) from None

    def _migrate(self, made: bool) -> None:
        """Bring a store an earlier version made to this layout, in one transaction (a
        new store starts at it)."""
        (v,) = self.db.execute("PRAGMA user_version").fetchone()
        v = v or (1 if made else VERSION)
        if v > VERSION:
            raise InputError(
                f"an experiment store of layout {v}, made by a newer evoslam (this one "
                f"reads layouts up to {VERSION}); upgrade evoslam to read it",
                self.path,
            )
        if v == VERSION and made:
            return  # nothing to write: a store of this layout opens read-only too
        with self.db:
            for to, step in MIGRATIONS:
                if to > v:
                    step(self.db)
            self.db.execute(f"PRAGMA user_version = {VERSION}")

    def close(self) -> None:
        self.db.close()

    def identities(self, experiment: str) -> dict[str, int]:
        """test → the number its runs' seeds derive from, for the tests stored."""
        rows = self.db.execute("SELECT test, identity FROM tests WHERE experiment=?", (experiment,))
        return dict(rows.fetchall())

    def keep_identities(self, experiment: str, identities: dict[str, int]) -> None:
        """Store each test's seed number the first time (a stored one stays)."""
        with self.db:
            self.db.executemany(
                "INSERT OR IGNORE INTO tests VALUES (?,?,?)",
                [(experiment, t, i) for t, i in identities.items()],
            )

    def register(self, name: str, source: str, spec: dict[str, Any], varied: list[str]) -> None:
        with self.db:
            self.db.execute(
                "INSERT INTO experiments(name, source, spec, varied, created) VALUES (?,?,?,?,?)"
                " ON CONFLICT(name) DO UPDATE SET source=excluded.source, spec=excluded.spec,"
                " varied=excluded.varied",
                (name, source, json.dumps(spec, sort_keys=True), json.dumps(varied), time.time()),
            )

    def finished(self, experiment: str) -> dict[tuple[str, int], dict[str, Any]]:
        """(test, run) → stored configuration of the runs with status ok (failed runs are
        retried on resume)."""
        rows = self.db.execute(
            "SELECT test, run, config FROM runs WHERE experiment=? AND status='ok'", (experiment,)
        )
        return {(t, r): json.loads(c) for t, r, c in rows}

    def save(self, experiment: str, params: dict[str, Any], result: dict[str, Any]) -> None:
        """Store one finished run and its history in one transaction."""
        task = result["task"]
        m = result["metrics"]
        truth = m.get("truth", {})
        fit = m.get("fitness", {})
        with self.db:
            self.db.execute(
                "DELETE FROM history WHERE experiment=? AND test=? AND run=?",
                (experiment, task.test_key, task.run),
            )
            self.db.execute(
                "INSERT OR REPLACE INTO runs VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                (
                    experiment,
                    task.test_key,
                    task.test_index,
                    task.run,
                    task.seed,
                    json.dumps(params, sort_keys=True),
                    json.dumps(task.config, sort_keys=True),
                    result["status"],
                    result["error"],
                    fit.get("fitness"),
                    m.get("evaluations"),
                    truth.get("ate_rmse"),
                    truth.get("map_iou"),
                    json.dumps(jsonable(m)),
                    result["wall_s"],
                    result["host"],
                    time.time(),
                ),
            )
            self.db.executemany(
                "INSERT INTO history VALUES (?,?,?,?,?,?,?,?,?)",
                [
                    (
                        experiment,
                        task.test_key,
                        task.run,
                        h["generation"],
                        h["evaluations"],
                        h["best"],
                        h["mean"],
                        h["worst"],
                        json.dumps(_terms(h)),
                    )
                    for h in result["history"]
                ],
            )

    def experiments(self) -> list[dict[str, Any]]:
        rows = self.db.execute(
            "SELECT name, source, spec, varied FROM experiments ORDER BY created, name"
        ).fetchall()
        return [
            {
                "name": n,
                "source": s,
                "spec": json.loads(sp),
                "varied": json.loads(v),
            }
            for n, s, sp, v in rows
        ]

    def runs(self, experiment: str) -> list[dict[str, Any]]:
        cur = self.db.execute(
            "SELECT * FROM runs WHERE experiment=? ORDER BY test_index, run", (experiment,)
        )
        cols = [c[0] for c in cur.description]
        out = []
        for row in cur.fetchall():
            d = dict(zip(cols, row, strict=True))
            d["params"] = json.loads(d["params"])
            d["metrics"] = json.loads(d["metrics"])
            out.append(d)
        return out

    def history(self, experiment: str) -> dict[tuple[str, int], list[dict[str, Any]]]:
        """(test, run) → per generation {generation, evaluations, best, mean, worst, terms}."""
        out: dict[tuple[str, int], list[dict[str, Any]]] = {}
        for t, r, g, e, b, m, w, terms in self.db.execute(
            "SELECT test, run, generation, evaluations, best, mean, worst, terms FROM "
            "history WHERE experiment=? ORDER BY test, run, generation",
            (experiment,),
        ):
            out.setdefault((t, r), []).append(
                {
                    "generation": g,
                    "evaluations": e,
                    "best": b,
                    "mean": m,
                    "worst": w,
                    "terms": json.loads(terms),
                }
            )
        return out
