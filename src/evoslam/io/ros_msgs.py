"""Robot messages to :class:`evoslam.Mapper` arguments, as a ROS node would pass them.

``sensor_msgs/LaserScan`` and ``nav_msgs/Odometry`` — the rosbags types the bag reader
uses, rclpy's, or any object with the same fields — become the Mapper's laser, a scan's
stamp and ranges, and an odometry pose, with the conventions of the bag reader
(:mod:`evoslam.io.rosbag`): NaN, inf and readings outside [range_min, range_max] are
no-returns; a heading from a quaternion; stamps as seconds. Bad messages raise the bag
reader's errors (which message, which field, what was expected).

    laser = laser_of(first_scan, pose=(0.1, 0.0, 0.0))   # the laser on the robot
    with evoslam.Mapper(settings, laser=laser) as mapper:
        ...
        stamp, ranges = scan_of(scan)
        _, odom = odometry_of(latest_odometry)
        pose = mapper.add(stamp, ranges, odom)
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from evoslam.errors import InputError
from evoslam.io.rosbag import NS, _check_pose, _check_scan, _pose2d
from evoslam.online.mapper import Laser

Array = NDArray[np.float64]


def stamp_of(header: Any) -> float:
    """A std_msgs/Header's stamp in seconds (``sec`` and ``nanosec``, or ROS 1's ``nsec``)."""
    st = header.stamp
    ns = getattr(st, "nanosec", None)
    if ns is None:
        ns = getattr(st, "nsec", 0)
    return float(st.sec) + int(ns) / NS


def laser_of(scan: Any, pose: Any = (0.0, 0.0, 0.0), varying_beams: bool = False) -> Laser:
    """The laser a LaserScan comes from: its beams' angles, ``range_max`` and ``pose`` on the
    robot (x, y, θ: the base → laser transform, which a LaserScan does not carry)."""
    _check_scan(scan, 1, "the scan topic", "a LaserScan")
    n = len(scan.ranges)
    angles = float(scan.angle_min) + np.arange(n) * float(scan.angle_increment)
    return Laser(angles, float(scan.range_max), np.asarray(pose, dtype=np.float64), varying_beams)


def scan_of(scan: Any, laser: Laser | None = None) -> tuple[float, Array]:
    """A LaserScan's stamp [s] and ranges [m], no-returns at ``range_max``; with ``laser``,
    checked to have its beams."""
    _check_scan(scan, 1, "the scan topic", "a LaserScan")
    r = np.asarray(scan.ranges, dtype=np.float64).copy()
    if laser is not None and len(r) != len(laser.angles):
        raise InputError(
            f"a LaserScan of {len(r)} ranges, expected the laser's {len(laser.angles)} (a scan "
            "with its own beams goes to Mapper.add with angles=)"
        )
    bad = ~np.isfinite(r) | (r < scan.range_min) | (r > scan.range_max)
    r[bad] = float(scan.range_max)
    return stamp_of(scan.header), r


def odometry_of(msg: Any) -> tuple[float, Array]:
    """An Odometry message's stamp [s] and pose (x, y, θ)."""
    pose = _pose2d(msg.pose.pose.position, msg.pose.pose.orientation)
    _check_pose(pose, "an Odometry message's pose", "nav_msgs/Odometry")
    return stamp_of(msg.header), np.asarray(pose, dtype=np.float64)
