"""CARMEN log files written: FLASER lines when the angles are shared and follow the
``carmen`` convention (so existing logs are written as before), ROBOTLASER1 lines
otherwise, which keep every scan's own angles (the reader: :mod:`evoslam.io.carmen`).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from evoslam import geometry
from evoslam.errors import InputError
from evoslam.io.carmen import flaser_angles
from evoslam.io.files import atomic_write_lines
from evoslam.log import Log

Array = NDArray[np.float64]


def _fmt(values: Array, spec: str) -> str:
    """Space-separated numbers; ``%``-formatting a whole row at once (the same digits as
    ``format(v, spec)``) is several times faster than formatting each number."""
    vals = values.tolist()
    return " ".join([f"%{spec}"] * len(vals)) % tuple(vals)


def write_carmen(
    path: str | Path,
    log: Log,
    poses: Array | None = None,
    odometry: bool = False,
    hostname: str = "evoslam",
    header: str = "",
) -> None:
    """Write ``log`` with every scan's robot pose set to ``poses`` (default the odometry).

    Shared angles in CARMEN's FLASER convention (what the reader assumes for
    FLASER lines) are written as FLASER lines, both pose triples set to the
    pose. Any other geometry (a per-scan log, or angles FLASER cannot express)
    is written as ROBOTLASER1 lines, each with its scan's own start angle,
    resolution and count, so the reader recovers the angles. With ``odometry``
    the log's odometry stream is written as ODOM lines, interleaved by time.
    Ranges keep millimetres (NaN, an invalid reading, is written as 0); the
    file appears only when complete (written to a temporary name, then renamed).
    """
    path = Path(path)
    poses = log.odom if poses is None else np.asarray(poses, dtype=np.float64)
    if poses.shape != (len(log), 3):
        raise ValueError(f"need one pose per scan: {poses.shape} for {len(log)} scans")
    as_flaser = not log.per_scan_geometry and np.allclose(
        log.angles, flaser_angles(log.n_beams), rtol=0.0, atol=1e-6
    )
    scan = (
        _flaser_line(log, poses, hostname)
        if as_flaser
        else _robotlaser_line(path, log, poses, hostname)
    )
    # the lines in time order, each made as it is written (the whole text of a long log
    # held at once was the run's peak memory)
    order = [(float(t), 1, i) for i, t in enumerate(log.times)]
    odom = log.odometry if odometry else None
    if odom is not None:
        if len(odom.poses) != len(odom.times):
            raise ValueError(f"odometry: {len(odom.poses)} poses for {len(odom.times)} times")
        order += [(float(t), 0, j) for j, t in enumerate(odom.times)]
    order.sort(key=lambda x: (x[0], x[1]))

    def odom_line(j: int) -> str:
        assert odom is not None
        t = float(odom.times[j])
        return f"ODOM {_fmt(odom.poses[j], '.6f')} 0 0 0 {t:.6f} {hostname} {t:.6f}"

    if as_flaser:
        head = [
            "# written by evoslam",
            "# FLASER num_readings [range_readings] x y theta "
            "odom_x odom_y odom_theta ipc_timestamp ipc_hostname logger_timestamp",
        ]
    else:
        head = [
            "# written by evoslam",
            "# ROBOTLASER1 laser_type start_angle field_of_view "
            "angular_resolution maximum_range accuracy remission_mode num_readings "
            "[range_readings] num_remissions [remissions] laser_pose_x laser_pose_y "
            "laser_pose_theta robot_pose_x robot_pose_y robot_pose_theta laser_tv laser_rv "
            "forward_safety_dist side_safty_dist turn_axis ipc_timestamp ipc_hostname "
            "logger_timestamp",
        ]
    if odometry:
        head.append("# ODOM x y theta tv rv accel ipc_timestamp ipc_hostname logger_timestamp")
    head += [f"# {h}" for h in header.splitlines() if h]
    lines = (scan(i) if kind else odom_line(i) for _, kind, i in order)
    atomic_write_lines(path, itertools.chain(head, lines))


def _ranges(log: Log, i: int, n: int | None = None) -> Array:
    """Scan ``i``'s ranges as written: at most the maximum range, an invalid one 0."""
    r = log.ranges[i] if n is None else log.ranges[i, :n]
    if math.isfinite(log.max_range):
        r = np.minimum(r, log.max_range)
    return np.where(np.isnan(r), 0.0, r)


def _flaser_line(log: Log, poses: Array, hostname: str) -> Callable[[int], str]:
    """Scan i's FLASER line: both pose triples set to its pose."""

    def line(i: int) -> str:
        t = float(log.times[i])
        p = _fmt(poses[i], ".6f")
        return (
            f"FLASER {log.n_beams} {_fmt(_ranges(log, i), '.3f')} {p} {p} "
            f"{t:.6f} {hostname} {t:.6f}"
        )

    return line


def _robotlaser_line(path: Path, log: Log, poses: Array, hostname: str) -> Callable[[int], str]:
    """Scan i's ROBOTLASER1 line: its own start angle, resolution and count (the angles
    exactly, as ``repr`` digits), the laser's world pose = robot pose ∘ laser pose."""
    counts = log.beam_counts()
    fov = log.field_of_view
    # an infinite maximum range cannot be written: 0 makes the reader infer it again
    max_range = log.max_range if math.isfinite(log.max_range) else 0.0
    lp = np.asarray(log.laser_pose, dtype=np.float64)
    mounted = bool(np.any(lp != 0.0))
    laser_world = geometry.compose(poses, lp) if mounted else poses

    def line(i: int) -> str:
        n = int(counts[i])
        a = log.scan_angles(i)[:n]
        start = float(a[0]) if n else 0.0
        res = float(a[-1] - a[0]) / (n - 1) if n > 1 else 0.0
        if n > 2 and np.max(np.abs(a - (start + res * np.arange(n)))) > 1e-6:
            raise InputError(
                f"the beam angles of scan {i} are not evenly spaced: a ROBOTLASER1 "
                "line cannot hold them",
                path,
            )
        t = float(log.times[i])
        rng = _fmt(_ranges(log, i, n), ".3f")
        return (
            f"ROBOTLASER1 0 {start!r} {fov!r} {res!r} {max_range!r} 0.01 0 {n}"
            f"{' ' if n else ''}{rng} 0 {_fmt(laser_world[i], '.6f')} "
            f"{_fmt(poses[i], '.6f')} 0 0 0 0 0 {t:.6f} {hostname} {t:.6f}"
        )

    return line
