"""The online pipeline: filter, match, build submaps, close loops, optimise.

For each scan the motion filter lets through: predict its pose with odometry,
match it against the oldest active submap with the chosen evolutionary
optimiser (motion prior in the score) and Gauss–Newton, judge the match
(:mod:`evoslam.online.frontend`), insert it into the active submaps, add a node
with its front-end edge (the match's covariance) to the GTSAM pose graph, and
every few scans search older nearby submaps for a loop closure, verified
against the graph and other closures (:mod:`evoslam.online.verify`). At the end
the graph is optimised in batch, every processed scan is re-matched against one
global map, every scan gets a pose (the others interpolated with odometry
between processed scans, then matched against the final map), and every pose is
smoothed with ICP against its neighbours (:mod:`evoslam.online.smooth`).

Front-end poses live in their own frame (never moved by loop closures), so
submaps stay rigid; the graph moves whole submaps with their anchor nodes.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from evoslam.config import RunConfig
from evoslam.log import Log
from evoslam.online.mapper import Laser, OnlineMapper, Progress
from evoslam.outcome import OnlineRun

Array = NDArray[np.float64]


def run_online(
    log: Log, cfg: RunConfig, progress: Progress | None = None
) -> tuple[Array, OnlineRun]:
    """Poses for every scan of ``log`` and what the run did (counts, timings): the log's
    scans fed to an :class:`~evoslam.online.mapper.OnlineMapper` one by one, then its
    final passes."""
    mapper = OnlineMapper(cfg, Laser.of(log), progress, total=len(log))
    mapper.warm_up()
    for i in range(len(log)):
        mapper.add(log, i)
    return mapper.finish(log)


def estimate(
    log: Log, cfg: RunConfig, progress: Progress | None = None, truth: Any = None
) -> tuple[Array, OnlineRun, list[dict[str, Any]]]:
    """The online pipeline as the registry runs it (evoslam/config/methods.py): the poses,
    what the run did, and no per-generation history (the truth is not used while mapping)."""
    poses, info = run_online(log, cfg, progress)
    return poses, info, []
