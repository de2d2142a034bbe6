"""``evoslam experiment`` and ``evoslam report``: parameter sweeps and their tables."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from evoslam.cli.common import (
    err_console,
    out_console,
)
from evoslam.errors import ConfigError, EvoslamError, InputError


def experiment(
    file: Annotated[Path, typer.Argument(help="Experiment file (TOML)", show_default=False)],
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="Override a key of the file, KEY=VALUE (repeatable)"),
    ] = None,
    db: Annotated[
        Path | None, typer.Option(help="SQLite store [default: results/experiments/<name>.db]")
    ] = None,
    workers: Annotated[
        int | None, typer.Option(help="Local worker processes [default: all cores]")
    ] = None,
    scheduler: Annotated[
        str | None, typer.Option(help="Dask scheduler, e.g. tcp://127.0.0.1:8786")
    ] = None,
) -> None:
    """Run an experiment sweep; every run is stored as it finishes, re-running resumes."""
    from evoslam.experiments.runner import run_experiment
    from evoslam.experiments.spec import load_experiment
    from evoslam.experiments.store import Store

    exp = load_experiment(file, set_ or [])
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be ≥ 1, not {workers}")
    path = db or Path("results") / "experiments" / f"{exp.name}.db"
    store = Store(path)
    n_tests = len(exp.tests())
    err_console.print(f"{exp.name}: {n_tests} tests × {exp.runs} runs → {path}")
    try:
        with Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[failed]} failed"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=err_console,
            disable=not err_console.is_terminal,
        ) as prog:
            bar = prog.add_task("runs", total=n_tests * exp.runs, failed=0)
            done = len(store.finished(exp.name))
            prog.update(bar, completed=done)
            failed = 0

            def tick(result: dict[str, Any]) -> None:
                nonlocal failed
                failed += result["status"] != "ok"
                prog.update(bar, advance=1, failed=failed)

            counts = run_experiment(exp, store, workers, scheduler, tick)
    finally:
        store.close()
    out_console.print(
        f"{exp.name}: {counts['ok']} runs done, {counts['error']} failed, "
        f"{counts['skipped']} already stored (of {counts['total']}); store: {path}"
    )
    if counts["stale"]:
        sys.stderr.write(
            f"warning: {counts['stale']} stored runs were made with other settings "
            f"than these (e.g. {counts['stale_example']}); they are kept — delete "
            "them or use a new --db to re-run them\n"
        )
    if counts["error"] and not counts["ok"] and not counts["skipped"]:
        raise EvoslamError(
            f"{exp.source}: every run failed ({counts['error']}); see "
            f"`evoslam report {path}` for their errors"
        )


def report(
    db: Annotated[Path, typer.Argument(help="SQLite store of experiments", show_default=False)],
    out: Annotated[Path, typer.Option(help="Output folder")] = Path("report"),
) -> None:
    """Write thesis-style tables and figures for every experiment in a store."""
    from evoslam.experiments.report import write_report

    if not db.exists():
        raise InputError("file not found", db)
    summaries = write_report(db, out)
    t = Table(title=f"{db} → {out}")
    for c in ("experiment", "tests", "runs", "failed", "best test (avg best fitness)"):
        t.add_column(c)
    for s in summaries:
        b = s["best"]
        t.add_row(
            s["name"],
            str(s["tests"]),
            str(s["runs"]),
            str(s["failed"]),
            escape(f"{b['label']} ({b['mean']:.4f})") if b else "—",
        )
    out_console.print(t)
    out_console.print(f"report: {out}/summary.md")
