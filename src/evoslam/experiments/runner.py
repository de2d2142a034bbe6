"""Run an experiment's pending runs on a local process pool or a Dask cluster.

The runner (this process) is the only writer of the store: each result is
saved the moment it arrives. Runs already stored are skipped, so re-running
an experiment resumes it. Every run is a pure function of its task
(:func:`evoslam.experiments.task.execute`), so both backends give identical
results for the same seeds.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
from collections.abc import Callable, Iterator
from typing import Any

from evoslam import parallel
from evoslam.config import RunConfig
from evoslam.errors import ConfigError
from evoslam.experiments.spec import Experiment
from evoslam.experiments.store import Store
from evoslam.experiments.task import RunTask, execute

Progress = Callable[[dict[str, Any]], None]


def _first_difference(a: Any, b: Any, prefix: str = "") -> str | None:
    """The first key (dotted) whose value differs between two settings trees, as
    ``key: old → new``."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = _first_difference(a.get(k), b.get(k), f"{prefix}{k}.")
            if d:
                return d
        return None
    return None if a == b else f"{prefix[:-1]}: {a!r} → {b!r}"


def _filled(stored: dict[str, Any], defaults: dict[str, Any] | None = None) -> dict[str, Any]:
    """A stored run's settings with the keys added to evoslam since filled in with their
    ``defaults`` (``RunConfig()``'s; pass them when filling many runs): a new option whose
    default keeps the old behaviour is no difference, while a stored key that no longer
    exists still shows (``key: value → None``). The store has brought settings that moved
    since to their new place when it was opened (:mod:`evoslam.experiments.store`)."""

    def merge(default: Any, old: Any) -> Any:
        if isinstance(default, dict) and isinstance(old, dict):
            return {**default, **{k: merge(default.get(k), v) for k, v in old.items()}}
        return old

    return merge(defaults or RunConfig().model_dump(mode="json"), stored)


def pending_tasks(
    exp: Experiment, store: Store
) -> tuple[list[RunTask], dict[str, dict], list[str]]:
    """Tasks of the runs not yet stored, each test's parameters by test key, and how the
    stored runs' settings differ from the current ones (one entry per stale run)."""
    done = store.finished(exp.name)
    kept = store.identities(exp.name)
    defaults = RunConfig().model_dump(mode="json")
    tasks, params, stale = [], {}, []
    for test in exp.tests():
        params[test.key] = test.params
        for run in range(exp.runs):
            seed = exp.run_seed(test, run, kept.get(test.key))
            cfg = exp.config(test, seed).model_dump(mode="json")
            if (test.key, run) in done:
                diff = _first_difference(_filled(done[(test.key, run)], defaults), cfg)
                if diff:
                    stale.append(diff)
                continue
            tasks.append(
                RunTask(exp.name, test.key, test.index, run, seed, cfg, exp.data_source(test))
            )
    return tasks, params, stale


def _local(tasks: list[RunTask], workers: int) -> Iterator[dict[str, Any]]:
    if workers <= 1:
        for t in tasks:
            yield execute(t)
        return
    # fork is cheap and the parent has started no threads; each worker gets an
    # equal share of the cores for numba's parallel fitness
    ctx = mp.get_context("fork")
    threads = max(1, (os.cpu_count() or 1) // workers)
    # the workers end with this process, even when it is killed (kill -9)
    with cf.ProcessPoolExecutor(
        max_workers=workers,
        mp_context=ctx,
        initializer=parallel.die_with_parent,
        initargs=(os.getpid(),),
    ) as pool:
        futures = [pool.submit(execute, t, threads) for t in tasks]
        try:
            for f in cf.as_completed(futures):
                yield f.result()
        except BaseException:
            for f in futures:
                f.cancel()
            raise


def _distributed() -> Any:
    """The ``distributed`` package, an optional extra (``evoslam[dask]``)."""
    try:
        import distributed
    except ImportError:
        raise ConfigError(
            "--scheduler needs the 'distributed' package, which a plain install leaves out: "
            "pip install 'evoslam[dask]'"
        ) from None
    return distributed


def _dask(tasks: list[RunTask], scheduler: str) -> Iterator[dict[str, Any]]:
    dist = _distributed()
    try:
        client = dist.Client(scheduler, timeout="10s")
    except (OSError, TimeoutError) as exc:
        raise ConfigError(f"cannot reach the Dask scheduler at {scheduler} ({exc})") from None
    try:
        futures = [client.submit(execute, t, 1, pure=False) for t in tasks]
        for f in dist.as_completed(futures):
            yield f.result()
    finally:
        client.close()


def run_experiment(
    exp: Experiment,
    store: Store,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Execute the pending runs of ``exp``, storing each as it finishes.

    Stored runs are kept even when their settings differ from the current ones (a default
    changed since): ``counts["stale"]`` says how many, ``stale_example`` how."""
    if scheduler:
        _distributed()  # before anything is stored
    store.register(exp.name, exp.source, exp.to_dict(), exp.varied)
    store.keep_identities(exp.name, {t.key: t.identity for t in exp.tests()})  # new ones
    tasks, params, stale = pending_tasks(exp, store)
    total = len(exp.tests()) * exp.runs
    counts: dict[str, Any] = {
        "total": total,
        "skipped": total - len(tasks),
        "ok": 0,
        "error": 0,
        "stale": len(stale),
        "stale_example": stale[0] if stale else None,
    }
    if not tasks:
        return counts
    stream = _dask(tasks, scheduler) if scheduler else _local(tasks, workers or os.cpu_count() or 1)
    for result in stream:
        store.save(exp.name, params[result["task"].test_key], result)
        counts[result["status"]] += 1
        if progress:
            progress(result)
    return counts
