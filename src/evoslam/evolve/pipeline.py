"""The path pipeline (the thesis): a chromosome of the odometry, a fitness (Layer 1 / 2 or
LBGAOM's lines), and the configured optimiser over whole paths."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evoslam import metrics
from evoslam.config import RunConfig
from evoslam.config.methods import PIPELINES, method, runner
from evoslam.evolve.baselines import run_de, run_es, run_pf, run_rmhc
from evoslam.evolve.chromosome import PathChromosome
from evoslam.evolve.core import GaussianMutation
from evoslam.evolve.ga import GAResult, Initial, Track, run_ga
from evoslam.evolve.hom import hom_mutation, run_hom_mean
from evoslam.fitness.grid import PathFitness
from evoslam.fitness.lines import LineFitness
from evoslam.io.trajectory import Trajectory
from evoslam.lines import extract_lines
from evoslam.log import Log
from evoslam.outcome import PathSearch
from evoslam.streams import Streams

Array = NDArray[np.float64]
Progress = Callable[[int, dict[str, Any]], None]


@dataclass(frozen=True)
class Search:
    """What a path optimiser searches with: the chromosome, the fitness, the run's random
    generator, and the GA family's hooks (``track``: values per generation; ``initial``:
    the first population)."""

    chrom: PathChromosome
    fitness: Any
    rng: np.random.Generator
    progress: Progress | None = None
    track: Track | None = None
    initial: Initial | None = None


# ---- the path optimisers the registry names (evoslam/config/methods.py)


def ga(cfg: RunConfig, s: Search, mutation: Any = None) -> GAResult:
    """The GA (its fixed mutation, unless another is given)."""
    budget = cfg.budget.max_evaluations
    return run_ga(
        s.chrom, s.fitness, cfg.ga, s.rng, s.progress, mutation, s.track, s.initial, budget
    )


def hom(cfg: RunConfig, s: Search) -> GAResult:
    """HOM: the GA with the particle-filter mutation, or around a mean path."""
    if cfg.hom.search == "mean":
        if s.initial is not None:
            raise ValueError("hom.search = 'mean' starts from raw odometry: no initial hook")
        n = cfg.evaluations()
        return run_hom_mean(s.chrom, s.fitness, n, cfg.hom, cfg.es, s.rng, s.progress, s.track)
    return ga(cfg, s, hom_mutation(cfg.hom, cfg.ga.p_mutation, s.chrom.bounds))


def lbgaom(cfg: RunConfig, s: Search) -> GAResult:
    """LBGAOM: the GA on the lines' fitness, with a Gaussian or HOM's mutation."""
    lb, bounds = cfg.lbgaom, s.chrom.bounds
    mutation = (
        hom_mutation(cfg.hom, cfg.ga.p_mutation, bounds)
        if lb.mutation == "hom"
        else GaussianMutation(cfg.ga.p_mutation, lb.sigma, bounds)
    )
    return ga(cfg, s, mutation)


def rmhc(cfg: RunConfig, s: Search) -> GAResult:
    return run_rmhc(s.chrom, s.fitness, cfg.evaluations(), cfg.rmhc, s.rng, s.progress)


def pf(cfg: RunConfig, s: Search) -> GAResult:
    return run_pf(s.chrom, s.fitness, cfg.evaluations(), cfg.pf, s.rng, s.progress)


def de(cfg: RunConfig, s: Search) -> GAResult:
    """DE (its first population spread as the GA's)."""
    return run_de(s.chrom, s.fitness, cfg.evaluations(), cfg.ga, cfg.de, s.rng, s.progress)


def es(cfg: RunConfig, s: Search) -> GAResult:
    return run_es(s.chrom, s.fitness, cfg.evaluations(), cfg.es, s.rng, s.progress)


def optimise(
    cfg: RunConfig,
    chrom: PathChromosome,
    fitness: PathFitness,
    rng: np.random.Generator,
    progress: Progress | None = None,
    track: Track | None = None,
    initial: Initial | None = None,
) -> GAResult:
    """Run the configured path optimiser (its entry in :mod:`evoslam.config.methods`) on one
    fitness (``track`` and ``initial``: GA, HOM and LBGAOM). Every optimiser stops at the
    budget (``cfg.evaluations()``); the GA's family also after ``ga.generations``."""
    entry = PIPELINES["path"].methods.get(cfg.method)  # the method's, on any pipeline's cfg
    if entry is None or entry.optimise is None:
        raise ValueError(f"no path optimiser {cfg.method!r}")
    return runner(entry.optimise)(cfg, Search(chrom, fitness, rng, progress, track, initial))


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
    odometry), the history of the search (see :func:`evoslam.run.steps.estimate`)."""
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
