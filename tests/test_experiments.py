"""Experiments: specs, the SQLite store, local and Dask runners, kill-and-resume, reports."""

from __future__ import annotations

import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from evoslam.config import RunConfig
from evoslam.errors import ConfigError, InputError
from evoslam.experiments.report import write_report
from evoslam.experiments.runner import run_experiment
from evoslam.experiments.spec import load_experiment
from evoslam.experiments.store import Store

SMALL = """
name = "small"
runs = 2
seed = 3
[base]
world = "room"
pipeline = "path"
method = "ga"
generations = 4
population = 8
[grid]
p_mutation = [0.05, 0.2]
"""


def write(tmp_path: Path, text: str, name: str = "exp.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def stored(db: Path) -> dict[tuple[str, int], tuple]:
    con = sqlite3.connect(db)
    try:
        rows = con.execute(
            "SELECT test, run, seed, status, best_fitness, evaluations, ate, map_iou FROM runs"
        ).fetchall()
        hist = con.execute(
            "SELECT test, run, generation, evaluations, best, mean, worst "
            "FROM history ORDER BY test, run, generation"
        ).fetchall()
    finally:
        con.close()
    gens: dict[tuple[str, int], list[tuple]] = {}
    for h in hist:
        gens.setdefault((h[0], h[1]), []).append(h[2:])
    # (seed, status, best_fitness, evaluations, ate, map_iou, history rows)
    return {(r[0], r[1]): (*r[2:], tuple(gens.get((r[0], r[1]), []))) for r in rows}


def test_spec_keys_overrides_and_seeds(tmp_path):
    p = write(tmp_path, SMALL + '[zip]\n"fitness.w1" = [1.0, 0.0]\n"fitness.w2" = [0.0, 1.0]\n')
    exp = load_experiment(p, ["runs=3", "base.generations=2"])
    assert exp.runs == 3 and exp.base["ga.generations"] == 2
    tests = exp.tests()
    assert len(tests) == 4  # 2 grid values × 2 zipped pairs
    assert {(t.params["fitness.w1"], t.params["fitness.w2"]) for t in tests} == {
        (1.0, 0.0),
        (0.0, 1.0),
    }
    seeds = {exp.run_seed(t, r) for t in tests for r in range(3)}
    assert len(seeds) == 12
    assert exp.run_seed(tests[0], 1) == load_experiment(p).run_seed(tests[0], 1)
    cfg = exp.config(tests[0], 7)
    assert cfg.ga.generations == 2 and cfg.ga.p_mutation == 0.05 and cfg.seed == 7


@pytest.mark.parametrize(
    "text, match",
    [
        (SMALL.replace("population = 8", "populaton = 8"), "base: unknown setting 'populaton'"),
        (SMALL.replace("[grid]", "[grid]\nresolution = [0.1]"), "'resolution' is ambiguous"),
        (SMALL.replace('world = "room"', ""), "exactly one of world"),
        (SMALL.replace("runs = 2", "runs = 0"), "runs must be"),
        (SMALL.replace("[0.05, 0.2]", "[0.05, 2.0]"), "p_mutation"),
        (SMALL + "[zip]\nw1 = [1.0]\nw2 = [0.0, 1.0]\n", "equal lengths"),
        ("extra = 1\n" + SMALL, "unknown key"),
    ],
)
def test_spec_errors_name_the_key(tmp_path, text, match):
    with pytest.raises(ConfigError, match=match):
        load_experiment(write(tmp_path, text))


def test_store_resumes_without_duplicates_and_records_failures(tmp_path):
    p = write(tmp_path, SMALL.replace("p_mutation = [0.05, 0.2]", "segment_length = [1.0, 1000.0]"))
    exp = load_experiment(p)
    store = Store(tmp_path / "x.db")
    counts = run_experiment(exp, store, workers=1)
    assert counts == {
        "total": 4,
        "skipped": 0,
        "ok": 2,
        "error": 2,
        "stale": 0,
        "stale_example": None,
    }
    again = run_experiment(exp, store, workers=1)  # failed runs are retried, ok ones skipped
    assert again["skipped"] == 2 and again["error"] == 2 and again["stale"] == 0
    store.close()
    rows = stored(tmp_path / "x.db")
    assert len(rows) == 4
    assert sorted(r[1] for r in rows.values()) == ["error", "error", "ok", "ok"]
    write_report(tmp_path / "x.db", tmp_path / "R")
    md = (tmp_path / "R" / "small" / "tests.md").read_text()
    assert "Failed runs (2)" in md and "too short for two segments" in md
    csv = (tmp_path / "R" / "small" / "runs.csv").read_text().splitlines()
    assert csv[0] == (
        "test,run,seed,chromosome.segment_length,best_fitness,evaluations,ate,map_iou,wall_s,status"
    )
    assert sum(line.endswith(",error") for line in csv) == 2


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def dask_cluster(tmp_path):
    """A real Dask scheduler and two workers on loopback, as separate processes."""
    dask = Path(sys.executable).with_name("dask")
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    procs = [
        subprocess.Popen(
            [str(dask), "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
            cwd=tmp_path,
        )
    ]
    try:
        from distributed import Client

        deadline = time.monotonic() + 60
        while True:  # the scheduler takes a moment to listen
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1):
                    break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        for i in range(2):
            procs.append(
                subprocess.Popen(
                    [
                        str(dask),
                        "worker",
                        addr,
                        "--nthreads",
                        "1",
                        "--nworkers",
                        "1",
                        "--no-dashboard",
                        "--name",
                        f"w{i}",
                    ],
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                    env=env,
                    cwd=tmp_path,
                )
            )
        with Client(addr, timeout="30s") as c:
            c.wait_for_workers(2, timeout=60)
        yield addr
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


def test_dask_results_equal_local(tmp_path, dask_cluster, cli):
    p = write(tmp_path, SMALL)
    r = cli("experiment", p, "--db", tmp_path / "dask.db", "--scheduler", dask_cluster)
    assert r.returncode == 0, r.stderr
    r = cli("experiment", p, "--db", tmp_path / "local.db", "--workers", "2")
    assert r.returncode == 0, r.stderr
    a, b = stored(tmp_path / "dask.db"), stored(tmp_path / "local.db")
    assert len(a) == 4 and a == b
    assert all(v[1] == "ok" for v in a.values())


KILL = """
name = "kill"
runs = 3
seed = 5
[base]
world = "thesis"
pipeline = "path"
method = "ga"
generations = 30
population = 24
[grid]
q = [2, 3, 4]
"""
# Each run must last long enough (about 0.5 s here) that the poll below sees the
# sweep part-way: with tiny runs all nine could finish between two polls.


def test_sigkill_then_resume_gives_one_complete_row_per_run(tmp_path):
    p = write(tmp_path, KILL)
    db = tmp_path / "kill.db"
    cmd = [
        sys.executable,
        "-m",
        "evoslam.cli",
        "experiment",
        str(p),
        "--db",
        str(db),
        "--workers",
        "2",
    ]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    deadline = time.monotonic() + 120
    n = 0
    while n < 2 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.02)
        if db.exists():
            try:
                con = sqlite3.connect(db, timeout=1)
                n = con.execute("SELECT COUNT(*) FROM runs").fetchone()[0]
                con.close()
            except sqlite3.OperationalError:
                pass
    assert proc.poll() is None, "the experiment ended before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)  # the runner and its workers, mid-sweep
    proc.wait()
    partial = stored(db)
    assert 2 <= len(partial) < 9
    r = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stderr
    assert f"{len(partial)} already stored" in r.stdout
    final = stored(db)
    assert len(final) == 9  # exactly one row per (test, run): the primary key holds it
    for key, v in final.items():
        assert v[1] == "ok"
        assert len(v) == 7 and len(v[6]) == 31  # generations 0..30 stored with the run
        if key in partial:
            assert partial[key] == v  # finished runs were not redone


TRACK = """
name = "track"
runs = 2
seed = 3
[base]
world = "room"
pipeline = "path"
population = 12
generations = 100000
segment_length = 1.0
track_truth = true
[zip]
method = ["lbgaom", "ga"]
max_evaluations = [480, 240]
"""


def test_tracked_runs_record_ate_and_time_per_generation_and_report_time_to_accuracy(tmp_path):
    from evoslam.experiments.task import _load
    from evoslam.metrics import trajectory_error
    from evoslam.run.steps import estimate

    exp = load_experiment(write(tmp_path, TRACK))
    store = Store(tmp_path / "t.db")
    assert run_experiment(exp, store, workers=1)["error"] == 0
    hist = store.history("track")
    assert len(hist) == 4
    for h in hist.values():
        walls = [g["terms"]["wall_s"] for g in h]
        assert np.all(np.diff(walls) >= 0)  # a clock
        assert all(g["terms"]["ate"] >= 0 for g in h)
    # the last generation's ATE is the returned path's
    task_cfg = exp.config(exp.tests()[1], 7)
    log, truth = _load(exp.data_source(exp.tests()[1]))
    poses, _, history = estimate(log, task_cfg, truth=truth.trajectory)
    err = trajectory_error(log.times, poses, truth.trajectory.times, truth.trajectory.poses)[0]
    assert history[-1]["ate"] == pytest.approx(err["ate_rmse"])
    write_report(store.path, tmp_path / "r")
    md = (tmp_path / "r" / "track" / "tests.md").read_text()
    assert "Accuracy against wall time" in md
    assert "| lbgaom |" in md and "| ga |" in md
    assert md.count("### ") == 1  # the per-method budget does not split the comparison


def test_resume_warns_when_stored_runs_have_other_settings(cli, tmp_path):
    p = write(tmp_path, TRACK.replace("track_truth = true", "track_truth = false"))
    db = tmp_path / "s.db"
    first = cli("experiment", p, "--db", db, "--workers", "1")
    assert first.returncode == 0 and "warning" not in first.stderr
    again = cli("experiment", p, "--db", db, "--workers", "1")
    assert again.returncode == 0 and "warning" not in again.stderr  # same settings: silent
    changed = cli("experiment", p, "--db", db, "--workers", "1", "--set", "base.q=5")
    assert changed.returncode == 0
    assert "4 already stored" in changed.stdout
    assert "warning: 4 stored runs were made with other settings" in changed.stderr
    assert "ga.q: 3 → 5" in changed.stderr


def test_stored_settings_without_a_newer_key_are_not_other_settings():
    """A run stored before a key existed (here: ``es`` and ``hom.search``) matches the current
    settings when the key's default is what it ran with; a changed value still differs."""
    from evoslam.experiments.runner import _filled, _first_difference

    cfg = RunConfig(pipeline="path", method="hom").model_dump(mode="json")
    old = {k: v for k, v in cfg.items() if k != "es"}
    old["hom"] = {k: v for k, v in cfg["hom"].items() if k != "search"}
    assert _first_difference(old, cfg) is not None  # raw: the missing keys differ
    assert _first_difference(_filled(old), cfg) is None
    old["ga"] = {**cfg["ga"], "q": 5}
    assert _first_difference(_filled(old), cfg) == "ga.q: 5 → 3"
    old["lbgaom"] = {**cfg["lbgaom"], "min_length": 0.3}  # a key evoslam no longer has
    assert _first_difference(_filled(old), cfg) == "ga.q: 5 → 3"
    old["ga"] = cfg["ga"]
    assert _first_difference(_filled(old), cfg) == "lbgaom.min_length: 0.3 → None"


DATA = Path(__file__).parent / "data"


def test_a_store_made_before_loads_resumes_and_reruns_its_runs_with_the_same_seeds(tmp_path):
    """tests/data/store_before.sqlite was made by an earlier version (the flat settings
    layout; a test varying a setting that has moved since, ``ga.max_evaluations``). Opened
    now it is migrated once: its tests are named by today's settings, their seed numbers
    kept; its runs are not re-run nor taken for runs of other settings; and a run deleted
    from it runs again with the seed, and so the result, it had."""
    import shutil

    db = tmp_path / "before.sqlite"
    shutil.copy(DATA / "store_before.sqlite", db)
    was = (
        sqlite3.connect(db)
        .execute("SELECT test, run, seed, best_fitness FROM runs ORDER BY seed")
        .fetchall()
    )
    assert len(was) == 4 and all('"ga.max_evaluations"' in t for t, *_ in was)
    store = Store(db)
    assert store.db.execute("PRAGMA user_version").fetchone()[0] == 2
    exp = load_experiment(DATA / "store_before.toml")
    kept = store.identities("before")
    assert sorted(kept) == sorted(t.key for t in exp.tests())  # today's names
    runs = store.runs("before")
    assert {k for r in runs for k in r["params"]} == {"budget.max_evaluations", "ga.p_mutation"}
    for stored_config in store.finished("before").values():  # at today's layout
        assert stored_config["schema_version"] == 2 and "max_evaluations" not in stored_config["ga"]
        assert RunConfig.model_validate(stored_config).budget.max_evaluations in (24, 30)
    counts = run_experiment(exp, store, workers=1)
    assert (counts["skipped"], counts["ok"], counts["stale"]) == (4, 0, 0)
    with store.db:
        store.db.execute("DELETE FROM history WHERE run=1")
        store.db.execute("DELETE FROM runs WHERE run=1")
    assert run_experiment(exp, store, workers=1)["ok"] == 2
    now = store.db.execute("SELECT seed, best_fitness FROM runs ORDER BY seed").fetchall()
    assert now == [(s, f) for _, _, s, f in was]
    store.close()
    again = Store(db)  # migrated once: opened again, nothing moves
    assert again.identities("before") == kept
    again.close()


def test_a_store_of_a_newer_layout_is_refused_naming_it(tmp_path):
    db = tmp_path / "newer.sqlite"
    Store(db).close()
    con = sqlite3.connect(db)
    con.execute("PRAGMA user_version = 9")
    con.close()
    with pytest.raises(InputError, match=r"newer\.sqlite: an experiment store of layout 9"):
        Store(db)


def test_a_store_of_this_layout_is_opened_without_a_write(tmp_path):
    """Opening a store migrates only what is behind: one of this layout is not written
    (so reading a store, as ``evoslam report`` does, needs no right to write it)."""
    db = tmp_path / "s.sqlite"
    Store(db).close()
    before = db.read_bytes()
    store = Store(db)
    wal = Path(f"{db}-wal")
    assert not wal.exists() or wal.stat().st_size == 0
    store.close()
    assert db.read_bytes() == before


def test_every_settings_migration_has_its_store_migration():
    """A stored run's settings and its test's names are migrated with the store: a
    settings layout without a store step to the same layout would leave stored runs in
    the old names, every one of them stale."""
    from evoslam.config.schema import MIGRATIONS as SETTINGS
    from evoslam.experiments.store import MIGRATIONS as STORE

    assert [to for to, _ in STORE] == [to for to, _ in SETTINGS]
