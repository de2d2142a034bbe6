"""One run of an experiment, as a pure function of its task: what a worker executes.

The task carries everything (plain data, picklable), so local processes and
Dask workers compute identical results for the same seed.
"""

from __future__ import annotations

import functools
import socket
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from evoslam.config import RunConfig


@dataclass(frozen=True)
class RunTask:
    experiment: str
    test_key: str
    test_index: int
    run: int
    seed: int
    config: dict[str, Any]  # RunConfig as JSON-able data
    source: dict[str, Any]  # world + sim_seed, or log (+ truth files)


@functools.lru_cache(maxsize=4)
def _simulated(world: str, sim_seed: int):
    from evoslam.sim import load_world, simulate

    res = simulate(load_world(world), None, sim_seed)
    return res.log, res.truth, res.world


def _load(source: dict[str, Any]):
    """The log of a task and its ground truth (simulated worlds are cached per process)."""
    from evoslam.io.trajectory import Trajectory
    from evoslam.run.truth import Truth, find_truth
    from evoslam.simulate import truth_map

    if "world" in source:
        log, truth, world = _simulated(source["world"], int(source.get("sim_seed", 1)))
        return log, Truth(Trajectory(log.times, truth), truth_map(world))
    from evoslam.datasets import resolve_log
    from evoslam.io import read_log

    path = resolve_log(Path(source["log"]))  # a path, or a standard log's name in this cache
    return read_log(path), find_truth(path, source.get("truth"), source.get("truth_map"))


def execute(task: RunTask, threads: int | None = None) -> dict[str, Any]:
    """Run one task; never raises: an error is returned as ``status = "error"``."""
    t0 = time.perf_counter()
    out: dict[str, Any] = {"task": task, "host": socket.gethostname()}
    try:
        if threads is not None:
            import numba

            numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
        from evoslam.grid.occupancy import OccupancyGrid
        from evoslam.run.steps import estimate
        from evoslam.run.truth import truth_metrics

        cfg = RunConfig.model_validate(task.config)
        log, truth = _load(task.source)
        poses, info, history = estimate(log, cfg, truth=truth.trajectory if truth else None)
        metrics: dict[str, Any] = info.to_dict() if info is not None else {}
        if getattr(info, "faults", None) is not None:  # what injected false loops met
            metrics["faults"] = info.faults  # type: ignore[union-attr]
        if truth:
            image = OccupancyGrid.from_log(log, poses, cfg.grid).to_image(cfg.grid)
            metrics["truth"] = truth_metrics(log.times, poses, image, truth).to_dict()
        out.update(status="ok", metrics=metrics, history=history, error=None)
    except Exception as exc:  # recorded for this run; the sweep goes on
        out.update(
            status="error",
            metrics={},
            history=[],
            error=f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=8)}",
        )
    out["wall_s"] = time.perf_counter() - t0
    return out
