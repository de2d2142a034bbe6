"""Scan preprocessing, odometry sanity checks and the motion filter of the online pipeline.

- Preprocessing keeps the returns in [min_range, max_range) that are also below
  the sensor's maximum range (no-returns are free space only, never hits),
  as endpoints in the robot frame.
- Bad input is counted, not fatal: time stamps going backwards (the scan is
  not processed and gets the pose carried from its neighbours), odometry jumps
  (the step is replaced by no motion), scans without a valid reading.
- The motion filter processes a scan after enough travel, turn or time.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import overload

import numpy as np
from numpy.typing import NDArray

from evoslam import beams, geometry
from evoslam.config import OnlineConfig
from evoslam.log import Log

Array = NDArray[np.float64]


def scan_points(log: Log, i: int, cfg: OnlineConfig) -> Array:
    """Valid endpoints (K, 2) of scan ``i`` in the robot frame."""
    r = single(log.ranges[i])
    ok = np.isfinite(r) & (r >= cfg.scan.min_range) & (r < min(cfg.scan.max_range, log.max_range))
    lp = log.laser_pose
    a = np.round(log.scan_angles(i), 6)[ok] + lp[2]  # bags store angles as float32 sums
    pts = beams.ends(lp[0], lp[1], a, r[ok])
    return np.ascontiguousarray(pts)


class ScanPoints(Sequence[Array]):
    """The points of scans ``index`` (:func:`scan_points`), each made when it is asked for:
    a check that reads a few regions' scans need not hold every scan's points."""

    def __init__(self, log: Log, index: NDArray[np.intp], cfg: OnlineConfig):
        self.log, self.index, self.cfg = log, index, cfg

    def __len__(self) -> int:
        return len(self.index)

    @overload
    def __getitem__(self, j: int) -> Array: ...
    @overload
    def __getitem__(self, j: slice) -> list[Array]: ...
    def __getitem__(self, j: int | slice) -> Array | list[Array]:
        if isinstance(j, slice):
            return [self[k] for k in range(*j.indices(len(self)))]
        return scan_points(self.log, int(self.index[j]), self.cfg)


def single(ranges: Array) -> Array:
    """Ranges or angles at single precision, as ROS LaserScan stores them: a log and the bag
    converted from it then give the same result."""
    return np.asarray(ranges).astype(np.float32).astype(np.float64)


def thin(points: Array, k: int) -> Array:
    """At most ``k`` points, evenly spaced along the scan."""
    if len(points) <= k:
        return points
    return np.ascontiguousarray(points[np.linspace(0, len(points) - 1, k).astype(np.intp)])


@dataclass
class InputCheck:
    """Bad-input counts and the cleaned odometry of a log."""

    odom: Array  # (N, 3) odometry with jumps removed (cumulative, same start)
    usable: NDArray[np.bool_]  # scans that may be processed
    counts: dict[str, int] = field(default_factory=dict)

    def warnings(self) -> list[str]:
        text = {
            "time_backwards": "scans with a time stamp going backwards (not processed)",
            "odometry_jumps": "odometry jumps (replaced by no motion)",
            "empty_scans": "scans without a valid reading (not processed)",
            "bad_odometry": "scans with non-finite odometry (not processed)",
        }
        return [f"{n} {text[k]}" for k, n in self.counts.items() if n]


def check_input(log: Log, cfg: OnlineConfig) -> InputCheck:
    """Count and neutralise bad input: backwards time, odometry jumps, empty scans."""
    n = len(log)
    finite = np.all(np.isfinite(log.odom), axis=1)
    # rounded to 1e-9: a bag stores the heading as a quaternion (last-bit differences)
    raw = np.round(np.where(finite[:, None], log.odom, 0.0), 9)
    steps = np.zeros((n, 3))
    if n > 1:
        steps[1:] = geometry.relative(raw[:-1], raw[1:])
    bad_step = np.zeros(n, dtype=bool)
    bad_step[1:] = ~finite[1:] | ~finite[:-1]
    # a turn in a gap is plausible; so is a long step over a long time
    dist = np.hypot(steps[:, 0], steps[:, 1])
    dt = np.zeros(n)
    if n > 1:
        dt[1:] = np.diff(log.times)
    dt = np.where(np.isfinite(dt), np.maximum(dt, 0.0), 0.0)  # no time: no travel either
    jump = (dist > cfg.motion.max_jump) & (dist > cfg.motion.max_speed * dt)
    jump &= ~bad_step
    steps[jump | bad_step] = 0.0
    steps[0] = 0.0
    start = raw[int(np.argmax(finite))] if finite.any() else np.zeros(3)
    odom = geometry.integrate(start, steps[1:])  # wrapped, as a scan by scan mapper has it
    back = np.zeros(n, dtype=bool)
    if n > 1:
        back[1:] = log.times[1:] < np.maximum.accumulate(log.times)[:-1]
    valid = (
        np.isfinite(log.ranges)
        & (log.ranges >= cfg.scan.min_range)
        & (log.ranges < min(cfg.scan.max_range, log.max_range))
    ).sum(axis=1)
    empty = valid < 3
    counts = {
        "time_backwards": int(back.sum()),
        "odometry_jumps": int(jump.sum()),
        "empty_scans": int(empty.sum()),
        "bad_odometry": int((~finite).sum()),
    }
    return InputCheck(odom, ~back & ~empty & finite, counts)


def motion_filter(
    odom: Array, times: Array, usable: NDArray[np.bool_], cfg: OnlineConfig
) -> NDArray[np.intp]:
    """Indices of the scans to process: the first usable one, then each after enough motion."""
    keep: list[int] = []
    last = -1
    for i in np.flatnonzero(usable):
        if last < 0:
            keep.append(int(i))
            last = int(i)
            continue
        d = geometry.relative(odom[last], odom[i])
        if (
            np.hypot(d[0], d[1]) >= cfg.motion.min_travel
            or abs(d[2]) >= cfg.motion.min_turn
            or times[i] - times[last] >= cfg.motion.max_interval
        ):
            keep.append(int(i))
            last = int(i)
    return np.asarray(keep, dtype=np.intp)


def interpolate_poses(odom: Array, times: Array, index: NDArray[np.intp], poses: Array) -> Array:
    """A pose for every scan from the poses of the processed scans ``index``.

    Between two processed scans k < k', a scan's pose is the odometry motion
    carried from each of them, blended linearly in time; before the first and
    after the last, odometry carried from the nearest processed scan.
    """
    n = len(odom)
    out = np.empty((n, 3))
    if len(index) == 0:
        return odom.copy()
    pos = np.clip(np.searchsorted(index, np.arange(n), side="right") - 1, 0, len(index) - 1)
    nxt = np.minimum(pos + 1, len(index) - 1)
    a, b = index[pos], index[nxt]
    from_a = geometry.compose(poses[pos], geometry.relative(odom[a], odom))
    from_b = geometry.compose(poses[nxt], geometry.relative(odom[b], odom))
    span = times[b] - times[a]
    w = np.where((b > a) & (span > 0), (times - times[a]) / np.where(span > 0, span, 1.0), 0.0)
    w = np.clip(np.where(np.arange(n) < index[0], 0.0, w), 0.0, 1.0)
    out[:, :2] = (1 - w)[:, None] * from_a[:, :2] + w[:, None] * from_b[:, :2]
    dth = geometry.wrap(from_b[:, 2] - from_a[:, 2])
    out[:, 2] = geometry.wrap(from_a[:, 2] + w * dth)
    out[index] = poses
    return out
