"""``evoslam run``: estimate a path for a log, render its map, write the results folder.

The results folder (DESIGN §3): ``map.pgm`` + ``map.yaml``, ``map.png``,
``trajectory.tum`` (a pose for every scan), ``corrected.clf``,
``metrics.json``, ``config.toml``. When the simulator's truth files
(``truth.tum``, ``truth_map.yaml``) sit beside the log, or are given, the
metrics include ATE, RPE and map quality against them.
"""

from __future__ import annotations

import resource
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evoslam import geometry, metrics
from evoslam.config import RunConfig, to_toml_dict
from evoslam.grid.occupancy import OccupancyGrid
from evoslam.io.carmen import write_carmen
from evoslam.io.mapfile import MapImage, read_map, write_map
from evoslam.io.trajectory import Trajectory, read_tum, write_tum
from evoslam.log import Log
from evoslam.results import write_json, write_toml

Array = NDArray[np.float64]


@dataclass
class Truth:
    """Ground truth of a simulated log, when known."""

    trajectory: Trajectory | None = None
    map: MapImage | None = None
    files: dict[str, str] = field(default_factory=dict)

    def __bool__(self) -> bool:
        return self.trajectory is not None or self.map is not None


def find_truth(log_path: str | Path, truth: str | Path | None = None,
               truth_map: str | Path | None = None) -> Truth:
    """Truth files given by flag, else the simulator's ``truth.tum``/``truth_map.yaml`` beside
    the log."""
    here = Path(log_path).parent
    out = Truth()
    tum = Path(truth) if truth else here / "truth.tum"
    if truth or tum.exists():
        out.trajectory = read_tum(tum)
        out.files["truth"] = str(tum)
    yml = Path(truth_map) if truth_map else here / "truth_map.yaml"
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


def estimate(log: Log, cfg: RunConfig) -> tuple[Array, dict[str, Any]]:
    """The path of the chosen method (raw odometry is the baseline every optimiser must beat)."""
    if cfg.method == "odometry":
        return log.odom.copy(), {}
    raise NotImplementedError(cfg.method)  # config validation admits only known methods


def truth_metrics(times: Array, poses: Array, image: MapImage, truth: Truth) -> dict[str, Any]:
    """ATE/RPE against the true trajectory and map quality against the true map."""
    out: dict[str, Any] = {}
    align = None
    if truth.trajectory is not None:
        m, align = metrics.trajectory_error(times, poses, truth.trajectory.times,
                                            truth.trajectory.poses)
        out.update(m)
    if truth.map is not None:
        out.update(metrics.map_quality(image, truth.map, align))
    return out


def peak_memory_mb() -> float:
    """Peak resident memory of this process [MB] (Linux reports ru_maxrss in kB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run(log: Log, cfg: RunConfig, truth: Truth | None = None) -> RunOutput:
    t0 = time.perf_counter()
    poses, info = estimate(log, cfg)
    t_est = time.perf_counter() - t0
    grid = OccupancyGrid.from_log(log, poses, cfg.grid)
    image = grid.to_image(cfg.grid)
    m: dict[str, Any] = {
        "method": cfg.method,
        "pipeline": cfg.pipeline,
        "log": log.source,
        "scans": len(log),
        "beams": log.n_beams,
        "poses": len(poses),
        "log_duration_s": log.duration,
        "estimate_s": t_est,
        "wall_s": time.perf_counter() - t0,
        "map_cells": list(image.data.shape),
        "map_occupied_cells": int(np.count_nonzero(image.occupied)),
        **info,
    }
    if truth:
        m["truth"] = truth_metrics(log.times, poses, image, truth)
        m["truth"]["files"] = truth.files
    m["peak_memory_mb"] = peak_memory_mb()
    return RunOutput(poses, image, m)


def write_results(folder: Path, log: Log, out: RunOutput, cfg: RunConfig,
                  truth: Truth | None = None) -> None:
    """Write every file of the results folder into ``folder``."""
    from evoslam.plots import plot_map  # drawing stays out of the import path of the maths

    write_map(folder / "map.yaml", out.image)
    write_tum(folder / "trajectory.tum", log.times, out.poses)
    write_carmen(folder / "corrected.clf", log, out.poses,
                 header=f"corrected by evoslam --method {cfg.method} from {log.source}")
    paths = [(f"estimate ({cfg.method})", out.poses, "tab:red")]
    if truth is not None and truth.trajectory is not None:
        align = truth_alignment(log.times, out.poses, truth.trajectory)
        true_in_est = geometry.compose(geometry.inverse(align), truth.trajectory.poses)
        paths.insert(0, ("ground truth", true_in_est, "tab:green"))
    plot_map(folder / "map.png", out.image, paths,
             title=f"{Path(log.source).name} — {cfg.method}")
    write_json(folder / "metrics.json", out.metrics)
    write_toml(folder / "config.toml", to_toml_dict(cfg))


def truth_alignment(times: Array, poses: Array, truth: Trajectory) -> Array:
    _, align = metrics.trajectory_error(times, poses, truth.times, truth.poses)
    return align
