"""One run of a log, step by step: check the log and the settings before any work
(:func:`check_ready`), inject the faults asked for, estimate a pose for every scan with the
online pipeline (:mod:`evoslam.online.pipeline`) or the path pipeline
(:mod:`evoslam.evolve.pipeline`), cast the map, and measure (against the truth, when there
is one: :mod:`evoslam.run.truth`). The results folder is written by :mod:`evoslam.run.write`.
"""

from __future__ import annotations

import resource
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evoslam import faults, parallel
from evoslam.config import GridConfig, RunConfig, to_toml_dict
from evoslam.config.methods import PIPELINES, method, runner
from evoslam.errors import InputError
from evoslam.grid.occupancy import OccupancyGrid
from evoslam.io.mapfile import MapImage
from evoslam.io.trajectory import Trajectory
from evoslam.limits import (
    COUNTS,
    RETURN_BYTES,
    check_along,
    check_extent,
    check_grid,
    give_back,
)
from evoslam.log import Log
from evoslam.outcome import OnlineRun, PathSearch, RunMetrics
from evoslam.run.truth import Truth, truth_metrics

Array = NDArray[np.float64]
PICTURE_CELLS = 16_000_000  # raw odometry's map, drawn beside the estimate's


@dataclass
class RunOutput:
    """A run's result: every scan's pose, the map, the metrics, raw odometry's map (a
    picture, or scored against a true map) and the path search's history per generation."""

    poses: Array
    image: MapImage
    metrics: RunMetrics
    raw_image: MapImage | None = None
    history: list[dict[str, Any]] = field(default_factory=list)


Progress = Callable[[int, dict[str, Any]], None]


def _time_ordered(log: Log, cfg: RunConfig, reach: float) -> None:
    """The path optimisers' chromosome: odometry in time order, segments that fit."""
    from evoslam.evolve.chromosome import PathChromosome

    log.check_time_order("the path pipeline's optimisers")
    PathChromosome.from_odometry(log.odom, cfg.chromosome, log.source)


def _grid_fitness(log: Log, cfg: RunConfig, reach: float) -> None:
    """Layer 1 / 2's fitness: returns to score, and one grid per individual scored at once
    (one per thread) that fits in memory."""
    f = cfg.fitness
    rs = log.ranges[:, :: f.beam_stride]  # the beams the fitness uses, as it tells a return
    hit = (rs > 0) & (rs < log.max_range) & (rs <= (f.hit_range or np.inf))
    if not np.any(hit):  # raw odometry's map would score 0/0
        raise InputError(
            "no laser returns among the beams the fitness uses (every reading a "
            "no-return, invalid, or beyond fitness.hit_range): the path fitness has no "
            "map to score",
            log.source,
        )
    check_extent(
        log.odom[:, :2],
        reach,
        1.0,
        f.resolution,
        f"{log.source}: the fitness grids at fitness.resolution {f.resolution:g} m",
        COUNTS * parallel.threads(),
    )


def _online_memory(log: Log, cfg: RunConfig, reach: float) -> None:
    """The online pipeline's grids: its submaps (up to 3 active, field and counts), and
    its final field (tiles within the laser's reach of the odometry's path)."""
    from evoslam.online.final import CROP_CELLS, PAD
    from evoslam.online.tiles import tile_bytes, tile_cells

    oc = cfg.online
    n = oc.submap.size / oc.submap.resolution
    check_grid(
        (n, n),
        f"a submap of {oc.submap.size:g} m at online.submap.resolution {oc.submap.resolution:g} m",
        3 * 12,
    )
    res, seen = oc.submap.resolution, min(reach, oc.scan.max_range + 1.0)
    crop = max(CROP_CELLS, (2 * (seen + PAD) / res) ** 2) * 4 * parallel.threads()
    check_along(
        log.odom[:, :2],
        seen,
        tile_cells(res) * res,
        tile_bytes(res),
        log.ranges.size * RETURN_BYTES + crop,
        f"{log.source}: the final field at online.submap.resolution {res:g} m",
    )


CHECKS: dict[str, Callable[[Log, RunConfig, float], None]] = {
    "chromosome": _time_ordered,
    "grid fitness": _grid_fitness,
    "online memory": _online_memory,
}
"""The checks before any work a method's entry names (evoslam/config/methods.py): each
takes the log, the settings and how far the laser reaches [m]."""


def check_ready(log: Log, cfg: RunConfig) -> None:
    """Fail before any work when the log cannot be optimised with these settings, or its
    grids would not fit in memory: the map (the odometry's extent plus the farthest
    reading), then the checks its method's entry names (:data:`CHECKS`: the path
    optimisers' chromosome and fitness grids, the online pipeline's submaps and its final
    field)."""
    reach = log.farthest_reading() + 1.0
    g = cfg.grid
    check_extent(
        log.odom[:, :2],
        reach,
        g.margin,
        g.resolution,
        f"{log.source}: the map at --resolution {g.resolution:g} m with margin {g.margin:g} m",
    )
    for name in method(cfg).checks:
        CHECKS[name](log, cfg, reach)


def picture_grid(log: Log, g: GridConfig) -> GridConfig:
    """The grid of raw odometry's map when it is only a picture: every other beam, and cells
    coarse enough that a log whose odometry drifted over kilometres still draws in at most
    :data:`PICTURE_CELLS` cells."""
    xy = log.odom[:, :2][np.all(np.isfinite(log.odom[:, :2]), axis=1)]
    # the farthest beam end (a log that states no maximum range has max_range inf)
    reach = max(g.free_range, min(log.farthest_reading(), g.hit_range or np.inf))
    span = (xy.max(0) - xy.min(0) if len(xy) else np.zeros(2)) + 2 * (reach + g.margin)
    res = max(g.resolution, float(np.sqrt(np.prod(span) / PICTURE_CELLS)))
    return g.model_copy(update={"beam_stride": max(2, g.beam_stride), "resolution": res})


def estimate(
    log: Log, cfg: RunConfig, progress: Progress | None = None, truth: Trajectory | None = None
) -> tuple[Array, OnlineRun | PathSearch | None, list[dict[str, Any]]]:
    """The path of the chosen method (raw odometry is the baseline every optimiser must beat).

    Returns the path, what the pipeline did (None: raw odometry on the path pipeline) and the
    per-generation history (with the best path's ATE and the wall time when
    ``cfg.ga.track_truth`` and ``truth`` are given).
    """
    return runner(PIPELINES[cfg.pipeline].run)(log, cfg, progress, truth)


def peak_memory_mb(worker_mb: float = 0.0) -> float:
    """Peak resident memory of the run [MB]: this process's, plus ``worker_mb`` (the pages
    of its own a worker process added; the chunks forked for the final passes share their
    parent's pages and are left out). Linux reports ru_maxrss in kB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0 + worker_mb


def run(
    log: Log, cfg: RunConfig, truth: Truth | None = None, progress: Progress | None = None
) -> RunOutput:
    """Estimate, map and measure one log (with the ``[faults]`` it is given, if any: the
    faulty log is what the run sees, maps and writes)."""
    t0 = time.perf_counter()
    used = parallel.set_threads(cfg.threads)
    injected: dict[str, Any] = {}
    if faults.active(cfg.faults):
        log, injected = faults.inject(log, cfg.faults, cfg.seed)
    poses, info, history = estimate(log, cfg, progress, truth.trajectory if truth else None)
    return measure(
        log, cfg, poses, info, t0=t0, used=used, truth=truth, history=history, injected=injected
    )


def measure(
    log: Log,
    cfg: RunConfig,
    poses: Array,
    info: OnlineRun | PathSearch | None,
    *,
    t0: float,
    used: int,
    truth: Truth | None = None,
    history: list[dict[str, Any]] | None = None,
    injected: dict[str, Any] | None = None,
) -> RunOutput:
    """The run's map and metrics from its poses (``t0``: when the run started, by
    ``time.perf_counter``; ``used``: the cores it ran on; ``injected``: the faults'
    report)."""
    history = history or []
    injected = injected or {}
    met = info.faults if isinstance(info, OnlineRun) else None  # what false loops met
    fault_report = (
        {**to_toml_dict(cfg.faults), **injected, **(met or {})}
        if injected or met is not None
        else None
    )
    t_est = time.perf_counter() - t0
    give_back()  # the maps drawn on a heap without the last pass's holes
    image = OccupancyGrid.from_log(log, poses, cfg.grid).to_image(cfg.grid)
    raw_image = None
    if cfg.method != "odometry":
        # the raw-odometry map is a picture only, unless a true map is there to score it
        raw_grid = cfg.grid if truth else picture_grid(log, cfg.grid)
        raw_image = OccupancyGrid.from_log(log, log.odom, raw_grid).to_image(raw_grid)
    m = RunMetrics(
        method=cfg.method,
        pipeline=cfg.pipeline,
        log=log.source,
        scans=len(log),
        beams=log.n_beams,
        poses=len(poses),
        log_duration_s=log.duration,
        estimate_s=t_est,
        threads=used,
        wall_s=time.perf_counter() - t0,
        map_cells=list(image.data.shape),
        map_occupied_cells=int(np.count_nonzero(image.occupied)),
        peak_memory_mb=0.0,
        search=info,
        faults=fault_report,
    )
    if truth:
        m.truth = truth_metrics(log.times, poses, image, truth, files=True)
        if raw_image is not None:
            m.truth_odometry = truth_metrics(log.times, log.odom, raw_image, truth)
    worker = info.worker_memory_mb if isinstance(info, OnlineRun) else 0.0
    m.peak_memory_mb = peak_memory_mb(worker)
    return RunOutput(poses, image, m, raw_image, history)
