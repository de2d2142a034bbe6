"""The path pipeline (the thesis): a chromosome of the odometry, a fitness (Layer 1 / 2 or
LBGAOM's lines), and the configured optimiser over whole paths."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evoslam import metrics
from evoslam.config import RunConfig
from evoslam.evolve.chromosome import PathChromosome
from evoslam.evolve.ga import GAResult, Initial, Track
from evoslam.evolve.lbgaom import LineFitness
from evoslam.fitness import PathFitness
from evoslam.io.trajectory import Trajectory
from evoslam.lines import extract_lines
from evoslam.log import Log
from evoslam.methods import PIPELINES, Search, method
from evoslam.outcome import PathSearch
from evoslam.streams import Streams

Array = NDArray[np.float64]
Progress = Callable[[int, dict[str, Any]], None]


def optimise(
    cfg: RunConfig,
    chrom: PathChromosome,
    fitness: PathFitness,
    rng: np.random.Generator,
    progress: Progress | None = None,
    track: Track | None = None,
    initial: Initial | None = None,
) -> GAResult:
    """Run the configured path optimiser (its entry in :mod:`evoslam.methods`) on one
    fitness (``track`` and ``initial``: GA, HOM and LBGAOM). Every optimiser stops at the
    budget (``cfg.evaluations()``); the GA's family also after ``ga.generations``."""
    entry = PIPELINES["path"].methods.get(cfg.method)  # the method's, on any pipeline's cfg
    optimiser = entry.optimise if entry else None
    if optimiser is None:
        raise ValueError(f"no path optimiser {cfg.method!r}")
    return optimiser(cfg, Search(chrom, fitness, rng, progress, track, initial))


def line_fitness(log: Log, cfg: RunConfig) -> tuple[LineFitness, dict[str, int]]:
    """LBGAOM's fitness on the log's lines, and what the extraction found."""
    lb = cfg.lbgaom
    lines = extract_lines(log, lb.lines)
    fit = LineFitness(
        lines,
        log.laser_pose,
        log.odom,
        lb.angle_res,
        lb.offset_res,
        lb.penalty,
        lb.merge_scans,
        lb.directed,
    )
    found = {"line_segments": len(lines), "scans_without_lines": lines.scans_without_lines}
    return fit, found


def run_path(
    log: Log, cfg: RunConfig, progress: Progress | None = None, truth: Trajectory | None = None
) -> tuple[Array, PathSearch | None, list[dict[str, Any]]]:
    """The path pipeline's estimate of ``log``: the path, what the search did (None for raw
    odometry), the history of the search (see :func:`evoslam.run.estimate`)."""
    scores = method(cfg).fitness
    if scores is None:  # raw odometry
        return log.odom.copy(), None, []
    chrom = PathChromosome.from_odometry(log.odom, cfg.chromosome, log.source)
    found: dict[str, int] = {}
    if scores == "lines":
        fitness, found = line_fitness(log, cfg)
        primitives = fitness.primitives
    else:
        fitness = PathFitness(log, cfg.fitness)
        primitives = fitness.cells_per_path
    raw = fitness(log.odom).row(0)
    fitness.evaluations = 0  # count only the optimiser's own evaluations
    track = None
    spent = [0.0]  # time taken by tracked ATEs so far: not the search's, so not in its time
    t0 = time.perf_counter()
    if cfg.ga.track_truth and truth is not None:

        def track(path: Array) -> dict[str, float]:
            t = time.perf_counter()
            wall = t - t0 - spent[0]  # the search's time so far
            err = metrics.trajectory_error(log.times, path, truth.times, truth.poses)[0]
            spent[0] += time.perf_counter() - t
            return {"ate": err["ate_rmse"], "wall_s": wall}

    res = optimise(cfg, chrom, fitness, Streams(cfg.seed).main(), progress, track)
    dt = time.perf_counter() - t0 - spent[0]
    info = PathSearch(
        res.best,
        raw,
        cfg.fitness.layer if isinstance(fitness, PathFitness) else None,
        fitness.evaluations,
        chrom.n_segments,
        chrom.n_genes,
        dt,
        1e3 * dt / max(fitness.evaluations, 1),
        primitives,
        **found,
    )
    return res.path, info, res.history
