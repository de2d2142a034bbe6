"""Ground truth of a log: the simulator's true trajectory and map, found beside the log or
given, and the metrics of an estimate against them (ATE, RPE, map quality)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from evoslam import metrics
from evoslam.io.mapfile import MapImage, read_map
from evoslam.io.trajectory import Trajectory, read_tum
from evoslam.outcome import MapQuality, TrajectoryError, TruthMetrics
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


def truth_metrics(
    times: Array, poses: Array, image: MapImage, truth: Truth, files: bool = False
) -> TruthMetrics:
    """ATE/RPE against the true trajectory and map quality against the true map (and the
    truth's files, with ``files``)."""
    out = TruthMetrics(files=dict(truth.files) if files else None)
    align = None
    if truth.trajectory is not None:
        m, align = metrics.trajectory_error(
            times, poses, truth.trajectory.times, truth.trajectory.poses
        )
        out.trajectory = TrajectoryError(**m)
    if truth.map is not None:
        out.map = MapQuality(**metrics.map_quality(image, truth.map, align))
    return out


def truth_alignment(times: Array, poses: Array, truth: Trajectory) -> Array:
    _, align = metrics.trajectory_error(times, poses, truth.times, truth.poses)
    return align
