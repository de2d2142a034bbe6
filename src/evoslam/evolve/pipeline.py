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
from evoslam.evolve.baselines import run_de, run_es, run_pf, run_rmhc
from evoslam.evolve.chromosome import PathChromosome
from evoslam.evolve.core import GaussianMutation
from evoslam.evolve.ga import GAResult, Initial, Track, run_ga
from evoslam.evolve.hom import hom_mutation, run_hom_mean
from evoslam.evolve.lbgaom import LineFitness
from evoslam.fitness import PathFitness
from evoslam.io.trajectory import Trajectory
from evoslam.lines import extract_lines
from evoslam.log import Log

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
    """Run the configured path optimiser on one fitness (``track`` and ``initial``: GA, HOM
    and LBGAOM)."""
    if cfg.method == "ga":
        return run_ga(chrom, fitness, cfg.ga, rng, progress, track=track, initial=initial)
    if cfg.method == "hom" and cfg.hom.search == "mean":
        if initial is not None:
            raise ValueError("hom.search = 'mean' starts from raw odometry: no initial hook")
        return run_hom_mean(chrom, fitness, cfg.ga, cfg.hom, cfg.es, rng, progress, track)
    if cfg.method == "hom":
        mutation = hom_mutation(cfg.hom, cfg.ga.p_mutation, chrom.bounds)
        return run_ga(chrom, fitness, cfg.ga, rng, progress, mutation, track, initial)
    if cfg.method == "rmhc":
        return run_rmhc(chrom, fitness, cfg.ga, cfg.rmhc, rng, progress)
    if cfg.method == "pf":
        return run_pf(chrom, fitness, cfg.ga, cfg.pf, rng, progress)
    if cfg.method == "de":
        return run_de(chrom, fitness, cfg.ga, cfg.de, rng, progress)
    if cfg.method == "es":
        return run_es(chrom, fitness, cfg.ga, cfg.es, rng, progress)
    if cfg.method == "lbgaom":
        lb = cfg.lbgaom
        mutation = (
            hom_mutation(cfg.hom, cfg.ga.p_mutation, chrom.bounds)
            if lb.mutation == "hom"
            else GaussianMutation(cfg.ga.p_mutation, lb.sigma, chrom.bounds)
        )
        return run_ga(chrom, fitness, cfg.ga, rng, progress, mutation, track, initial)
    raise ValueError(f"no path optimiser {cfg.method!r}")


def line_fitness(log: Log, cfg: RunConfig) -> tuple[LineFitness, dict[str, Any]]:
    """LBGAOM's fitness on the log's lines, and what the extraction found."""
    lb = cfg.lbgaom
    lines = extract_lines(log, lb.lines)
    fit = LineFitness(
        lines, log.laser_pose, log.odom, lb.angle_res, lb.offset_res, lb.penalty, lb.merge_scans
    )
    info = {
        "line_segments": len(lines),
        "scans_without_lines": lines.scans_without_lines,
        "primitives_per_evaluation": fit.primitives,
    }
    return fit, info


def run_path(
    log: Log, cfg: RunConfig, progress: Progress | None = None, truth: Trajectory | None = None
) -> tuple[Array, dict[str, Any], list[dict[str, Any]]]:
    """The path pipeline's estimate of ``log``: the path, its metrics, the history of the
    search (see :func:`evoslam.run.estimate`)."""
    if cfg.method == "odometry":
        return log.odom.copy(), {}, []
    chrom = PathChromosome.from_odometry(log.odom, cfg.ga, log.source)
    extra: dict[str, Any] = {}
    if cfg.method == "lbgaom":
        fitness, extra = line_fitness(log, cfg)
    else:
        fitness = PathFitness(log, cfg.fitness)
    raw = fitness(log.odom).row(0)
    fitness.evaluations = 0  # count only the optimiser's own evaluations
    if isinstance(fitness, PathFitness):
        extra["primitives_per_evaluation"] = fitness.cells_per_path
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

    res = optimise(cfg, chrom, fitness, np.random.default_rng(cfg.seed), progress, track)
    dt = time.perf_counter() - t0 - spent[0]
    info = {
        "fitness": res.best,
        "fitness_odometry": raw,
        **({"layer": cfg.fitness.layer} if isinstance(fitness, PathFitness) else {}),
        "evaluations": fitness.evaluations,
        "segments": chrom.n_segments,
        "genes": chrom.n_genes,
        "optimise_s": dt,
        "ms_per_evaluation": 1e3 * dt / max(fitness.evaluations, 1),
        **extra,
    }
    return res.path, info, res.history
