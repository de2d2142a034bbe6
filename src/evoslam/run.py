"""``evoslam run``: estimate a path for a log, render its map, write the results folder.

The results folder: ``map.pgm`` + ``map.yaml``, ``map.png``,
``trajectory.tum`` (a pose for every scan), ``corrected.clf``,
``metrics.json``, ``config.toml``. When the simulator's truth files
(``truth.tum``, ``truth_map.yaml``) sit beside the log, or are given, the
metrics include ATE, RPE and map quality against them.
"""

from __future__ import annotations

import resource
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evoslam import faults, geometry, metrics, parallel
from evoslam.config import RunConfig, to_toml_dict
from evoslam.errors import InputError
from evoslam.evolve.baselines import run_de, run_es, run_pf, run_rmhc
from evoslam.evolve.chromosome import PathChromosome
from evoslam.evolve.core import GaussianMutation
from evoslam.evolve.ga import GAResult, Initial, Track, run_ga
from evoslam.evolve.hom import hom_mutation, run_hom_mean
from evoslam.evolve.lbgaom import LineFitness
from evoslam.fitness import PathFitness
from evoslam.grid.occupancy import OccupancyGrid
from evoslam.io.carmen_writer import write_carmen
from evoslam.io.mapfile import MapImage, read_map, write_map
from evoslam.io.trajectory import Trajectory, read_tum, write_tum
from evoslam.limits import COUNTS, FIELD, FIELD_PLAIN, check_extent, check_grid
from evoslam.lines import extract_lines
from evoslam.log import Log
from evoslam.results import write_json, write_toml
from evoslam.simulate import TRUTH_MAP, TRUTH_TRAJECTORY

Array = NDArray[np.float64]


@dataclass
class Truth:
    """Ground truth of a simulated log, when known."""

    trajectory: Trajectory | None = None
    map: MapImage | None = None
    files: dict[str, str] = field(default_factory=dict)

    def __bool__(self) -> bool:
        return self.trajectory is not None or self.map is not None


def find_truth(
    log_path: str | Path, truth: str | Path | None = None, truth_map: str | Path | None = None
) -> Truth:
    """Truth files given by flag, else the simulator's ``truth.tum``/``truth_map.yaml`` beside
    the log."""
    here = Path(log_path).parent
    out = Truth()
    tum = Path(truth) if truth else here / TRUTH_TRAJECTORY
    if truth or tum.exists():
        out.trajectory = read_tum(tum)
        out.files["truth"] = str(tum)
    yml = Path(truth_map) if truth_map else here / TRUTH_MAP
    if truth_map or yml.exists():
        out.map = read_map(yml)
        out.files["truth_map"] = str(yml)
    return out


@dataclass
class RunOutput:
    poses: Array
    image: MapImage
    metrics: dict[str, Any]
    raw_image: MapImage | None = None
    history: list[dict[str, Any]] = field(default_factory=list)


Progress = Callable[[int, dict[str, Any]], None]


def check_ready(log: Log, cfg: RunConfig) -> None:
    """Fail before any work when the log cannot be optimised with these settings, or its
    grids would not fit in memory (the map, and the online pipeline's submaps and final
    field: their extent is the odometry's plus the farthest reading)."""
    r = log.ranges
    finite = r[np.isfinite(r)]
    reach = min(float(finite.max()) if finite.size else 0.0, log.max_range) + 1.0
    xy = log.odom[:, :2]
    g = cfg.grid
    check_extent(
        xy,
        reach,
        g.margin,
        g.resolution,
        f"{log.source}: the map at --resolution {g.resolution:g} m with margin {g.margin:g} m",
    )
    if cfg.pipeline == "path" and cfg.method != "odometry":
        log.check_time_order("the path pipeline's optimisers")
        PathChromosome.from_odometry(log.odom, cfg.ga, log.source)
    if cfg.pipeline == "path" and cfg.method not in ("odometry", "lbgaom"):  # grid fitness
        f = cfg.fitness  # one grid per individual scored at once: one per thread
        if not np.any((r > 0) & (r < log.max_range)):  # raw odometry's map would score 0/0
            raise InputError(
                "no laser returns (every reading is a no-return or invalid): the path "
                "fitness has no map to score",
                log.source,
            )
        check_extent(
            xy,
            reach,
            1.0,
            f.resolution,
            f"{log.source}: the fitness grids at fitness.resolution {f.resolution:g} m",
            COUNTS * parallel.threads(),
        )
    if cfg.pipeline == "online" and cfg.method != "odometry":
        oc = cfg.online
        n = oc.submap_size / oc.field_resolution
        check_grid(
            (n, n),
            f"a submap of {oc.submap_size:g} m at online.field_resolution "
            f"{oc.field_resolution:g} m",
            3 * 12,
        )  # up to 3 active: field, counts
        check_extent(
            xy,
            min(reach, oc.scan_max_range + 1.0),
            1.0,
            oc.field_resolution,
            f"{log.source}: the final field at online.field_resolution {oc.field_resolution:g} m",
            FIELD if oc.final_centroids else FIELD_PLAIN,
        )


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


def estimate(
    log: Log, cfg: RunConfig, progress: Progress | None = None, truth: Trajectory | None = None
) -> tuple[Array, dict[str, Any], list[dict[str, Any]]]:
    """The path of the chosen method (raw odometry is the baseline every optimiser must beat).

    Returns the path, method-specific metrics and the per-generation history (with the
    best path's ATE and the wall time when ``cfg.ga.track_truth`` and ``truth`` are given).
    """
    if cfg.pipeline == "online":
        from evoslam.online.pipeline import run_online

        poses, info = run_online(log, cfg, progress)
        return poses, info, []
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


def truth_metrics(times: Array, poses: Array, image: MapImage, truth: Truth) -> dict[str, Any]:
    """ATE/RPE against the true trajectory and map quality against the true map."""
    out: dict[str, Any] = {}
    align = None
    if truth.trajectory is not None:
        m, align = metrics.trajectory_error(
            times, poses, truth.trajectory.times, truth.trajectory.poses
        )
        out.update(m)
    if truth.map is not None:
        out.update(metrics.map_quality(image, truth.map, align))
    return out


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
    if injected or "faults" in info:
        info["faults"] = {**to_toml_dict(cfg.faults), **injected, **info.get("faults", {})}
    t_est = time.perf_counter() - t0
    image = OccupancyGrid.from_log(log, poses, cfg.grid).to_image(cfg.grid)
    raw_image = None
    if cfg.method != "odometry":
        # the raw-odometry map is a picture only, unless a true map is there to score it
        raw_grid = (
            cfg.grid
            if truth
            else cfg.grid.model_copy(update={"beam_stride": max(2, cfg.grid.beam_stride)})
        )
        raw_image = OccupancyGrid.from_log(log, log.odom, raw_grid).to_image(raw_grid)
    m: dict[str, Any] = {
        "method": cfg.method,
        "pipeline": cfg.pipeline,
        "log": log.source,
        "scans": len(log),
        "beams": log.n_beams,
        "poses": len(poses),
        "log_duration_s": log.duration,
        "estimate_s": t_est,
        "threads": used,
        "wall_s": time.perf_counter() - t0,
        "map_cells": list(image.data.shape),
        "map_occupied_cells": int(np.count_nonzero(image.occupied)),
        **info,
    }
    if truth:
        m["truth"] = truth_metrics(log.times, poses, image, truth)
        if raw_image is not None:
            m["truth_odometry"] = truth_metrics(log.times, log.odom, raw_image, truth)
        m["truth"]["files"] = truth.files
    m["peak_memory_mb"] = peak_memory_mb(float(info.get("worker_memory_mb", 0.0)))
    return RunOutput(poses, image, m, raw_image, history)


def write_results(
    folder: Path, log: Log, out: RunOutput, cfg: RunConfig, truth: Truth | None = None
) -> None:
    """Write every file of the results folder into ``folder``."""
    from evoslam.plots import plot_convergence, plot_maps  # drawing stays out of the maths

    write_map(folder / "map.yaml", out.image)
    write_tum(folder / "trajectory.tum", log.times, out.poses)
    write_carmen(
        folder / "corrected.clf",
        log,
        out.poses,
        header=f"corrected by evoslam --method {cfg.method} from {log.source}",
    )
    name = Path(log.source).name
    panels = [(f"{name}: {cfg.method}", out.image, _paths(log, out.poses, cfg.method, truth))]
    if out.raw_image is not None:
        panels.insert(
            0, (f"{name}: raw odometry", out.raw_image, _paths(log, log.odom, "odometry", truth))
        )
    plot_maps(folder / "map.png", panels)
    if out.history:
        write_history(folder / "history.csv", out.history)
        plot_convergence(
            folder / "convergence.png",
            out.history,
            title=f"{name} — {cfg.method}, "
            + ("lines" if cfg.method == "lbgaom" else f"Layer {cfg.fitness.layer}"),
        )
    write_json(folder / "metrics.json", out.metrics)
    write_toml(folder / "config.toml", to_toml_dict(cfg))


def _paths(log: Log, poses: Array, label: str, truth: Truth | None) -> list[tuple[str, Array, str]]:
    """The estimate and, when known, the truth carried into the estimate's frame."""
    paths = [(f"estimate ({label})", poses, "tab:red")]
    if truth is not None and truth.trajectory is not None:
        align = truth_alignment(log.times, poses, truth.trajectory)
        paths.insert(
            0,
            (
                "ground truth",
                geometry.compose(geometry.inverse(align), truth.trajectory.poses),
                "tab:green",
            ),
        )
    return paths


def write_history(path: Path, history: list[dict[str, Any]]) -> None:
    """Per-generation history as CSV (columns from the first row)."""
    cols = list(history[0])
    lines = [",".join(cols)] + [
        ",".join(f"{h[c]:.10g}" if isinstance(h[c], float) else str(h[c]) for c in cols)
        for h in history
    ]
    path.write_text("\n".join(lines) + "\n")


def truth_alignment(times: Array, poses: Array, truth: Trajectory) -> Array:
    _, align = metrics.trajectory_error(times, poses, truth.times, truth.poses)
    return align
