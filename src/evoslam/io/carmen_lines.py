"""CARMEN log lines parsed one at a time into laser and odometry records, every field
checked (a bad one is an error naming the file, line and field); the log is assembled
from them by :func:`evoslam.io.carmen.read_carmen`."""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from evoslam import geometry
from evoslam.errors import InputError, InputWarning
from evoslam.io.files import all_numbers, is_number, number, text_lines
from evoslam.limits import MAX_ANGLE, MAX_COORD, MAX_READING, MAX_TIME

Array = NDArray[np.float64]


FLASER_TYPES = ("FLASER", "RLASER", "LASER3", "LASER4")


ROBOTLASER_TYPES = ("ROBOTLASER1", "ROBOTLASER2")


RAWLASER_TYPES = ("RAWLASER1", "RAWLASER2", "RAWLASER3", "RAWLASER4")


LASER_TYPES = (
    ROBOTLASER_TYPES[:1]
    + FLASER_TYPES[:1]
    + RAWLASER_TYPES[:1]
    + (FLASER_TYPES[1:] + ROBOTLASER_TYPES[1:] + RAWLASER_TYPES[1:])
)
"""All laser message types, in the order of preference when several are present."""


SKIPPED_TYPES = frozenset(
    {
        "PARAM",
        "SYNC",
        "TRUEPOS",
        "NMEAGGA",
        "NMEARMC",
        "NMEAGSV",
        "GPSNMEA",
        "SONAR",
        "BUMPER",
        "SCANMARK",
        "POSITIONLASER",
        "IMU",
        "VECTORMOVE",
        "ROBOTVELOCITY",
        "BASEVELOCITY",
        "FOLLOWTRAJECTORY",
        "ARM",
        "PANTILT",
        "GLOBALPOS",
        "SIMPOS",
        "VERSION",
        "LOGFILE",
        "ODOMETRY_VELOCITY",
        "VELOCITY",
        "KINECT",
        "UKINECT",
        "XSENS",
        "FUSEDODOM",
        "MARKER",
        "COMMENT",
        "RFID",
        "IMAGE",
        "CAMERA",
    }
)


@dataclass
class LaserRecord:
    """One laser line as read: ``odom`` is the robot's raw pose when the line has one."""

    kind: str
    line: int
    time: float
    ranges: Array
    odom: Array | None
    start_angle: float | None = None
    fov: float | None = None
    resolution: float | None = None
    max_range: float | None = None
    laser_pose: Array | None = None
    estimate: Array | None = None  # FLASER's first pose triple (a corrected pose, if any)


@dataclass
class OdomRecord:
    line: int
    time: float
    pose: Array


class _Line:
    """Field access for one line, raising errors that name file, line and field."""

    def __init__(self, path: str, lineno: int, fields: list[str]):
        self.path, self.lineno, self.fields = path, lineno, fields

    def fail(self, msg: str) -> InputError:
        return InputError(msg, self.path, self.lineno)

    def number(self, i: int, what: str) -> float:
        try:
            v = number(self.fields[i])
        except (ValueError, IndexError):
            raise self.fail(
                f"{self.fields[0]} field {i} ({what}) is {self._show(i)}, expected a number"
            ) from None
        if not math.isfinite(v):
            raise self.fail(
                f"{self.fields[0]} field {i} ({what}) is {self.fields[i]}, expected a finite number"
            )
        return v

    def count(self, i: int, what: str) -> int:
        try:
            if not self.fields[i].isascii() or "_" in self.fields[i]:
                raise ValueError(self.fields[i])
            v = int(self.fields[i])
        except (ValueError, IndexError):
            raise self.fail(
                f"{self.fields[0]} field {i} ({what}) is {self._show(i)}, expected a whole number"
            ) from None
        if v < 0:
            raise self.fail(f"{self.fields[0]} field {i} ({what}) is {v}, expected >= 0")
        return v

    def beams(self, i: int) -> int:
        """The number of range readings (field ``i``): at least one."""
        n = self.count(i, "num_readings")
        if n == 0:
            raise self.fail(f"{self.fields[0]} has 0 range readings, expected at least one beam")
        return n

    def ranges(self, start: int, n: int) -> Array:
        try:
            if not all_numbers(self.fields[start : start + n]):
                raise ValueError
            r = np.array(self.fields[start : start + n], dtype=np.float64)
        except ValueError:
            bad = next(j for j in range(n) if not is_number(self.fields[start + j]))
            raise self.fail(
                f"range reading {bad + 1} is {self._show(start + bad)}, expected a number"
            ) from None
        bad = np.flatnonzero(~np.isfinite(r) | (r < 0) | (r > MAX_READING))
        if bad.size:
            j = int(bad[0])
            raise self.fail(
                f"range reading {j + 1} is {self.fields[start + j]}, expected a "
                f"finite non-negative number of at most {MAX_READING:g} m (no "
                "laser sees farther)"
            )
        return r

    def pose(self, i: int, what: str) -> Array:
        f = self.fields[i : i + 3]
        if len(f) == 3 and all_numbers(f):  # the common case at once; else field by field
            try:
                v = np.array([float(f[0]), float(f[1]), float(f[2])])
            except ValueError:
                pass
            else:
                if abs(v[0]) <= MAX_COORD and abs(v[1]) <= MAX_COORD and abs(v[2]) <= MAX_ANGLE:
                    return v  # (NaN fails the comparisons)
        return np.array(
            [
                self.bounded(i + k, f"{what} {c}", MAX_COORD if c != "θ" else MAX_ANGLE)
                for k, c in enumerate("xyθ")
            ]
        )

    def bounded(self, i: int, what: str, limit: float) -> float:
        """A number of magnitude at most ``limit`` (a coordinate, an angle, a time)."""
        v = self.number(i, what)
        if abs(v) > limit:
            raise self.fail(
                f"{self.fields[0]} field {i} ({what}) is {self.fields[i]}, "
                f"expected at most {limit:g} in magnitude"
            )
        return v

    def stamp(self, i: int) -> float:
        return self.bounded(i, "timestamp", MAX_TIME)

    def need(self, n: int, layout: str) -> None:
        if len(self.fields) != n:
            raise self.fail(
                f"{self.fields[0]} has {len(self.fields)} fields, expected {n} ({layout})"
            )

    def _show(self, i: int) -> str:
        return repr(self.fields[i]) if i < len(self.fields) else "missing"


def _parse_flaser(ln: _Line) -> LaserRecord:
    n = ln.beams(1)
    ln.need(
        n + 11,
        f"{ln.fields[0]} {n} then {n} ranges, x y θ, odom x y θ, timestamp, "
        "hostname, logger timestamp",
    )
    ranges = ln.ranges(2, n)
    est = ln.pose(2 + n, "pose")
    odom = ln.pose(5 + n, "odom")
    return LaserRecord(ln.fields[0], ln.lineno, ln.stamp(8 + n), ranges, odom, estimate=est)


def _laser_header(ln: _Line) -> tuple[float, float, float, float]:
    return (
        ln.number(2, "start_angle"),
        ln.number(3, "field_of_view"),
        ln.number(4, "angular_resolution"),
        ln.number(5, "maximum_range"),
    )


def _parse_robotlaser(ln: _Line) -> LaserRecord:
    start, fov, res, max_range = _laser_header(ln)
    n = ln.beams(8)
    nr = ln.count(9 + n, "num_remissions") if len(ln.fields) > 9 + n else 0
    ln.need(
        n + nr + 24,
        f"{ln.fields[0]} header, {n} ranges, {nr} remissions, laser pose, "
        "robot pose, 5 velocity fields, timestamp, hostname, logger timestamp",
    )
    ranges = ln.ranges(9, n)
    at = 10 + n + nr
    laser_world = ln.pose(at, "laser pose")
    robot = ln.pose(at + 3, "robot pose")
    return LaserRecord(
        ln.fields[0],
        ln.lineno,
        ln.stamp(at + 11),
        ranges,
        robot,
        start,
        fov,
        res,
        max_range,
        geometry.relative(robot, laser_world),
    )


def _parse_rawlaser(ln: _Line) -> LaserRecord:
    start, fov, res, max_range = _laser_header(ln)
    n = ln.beams(8)
    nr = ln.count(9 + n, "num_remissions") if len(ln.fields) > 9 + n else 0
    ln.need(
        n + nr + 13,
        f"{ln.fields[0]} header, {n} ranges, {nr} remissions, timestamp, "
        "hostname, logger timestamp",
    )
    ranges = ln.ranges(9, n)
    return LaserRecord(
        ln.fields[0], ln.lineno, ln.stamp(10 + n + nr), ranges, None, start, fov, res, max_range
    )


def _parse_odom(ln: _Line) -> OdomRecord:
    ln.need(10, "ODOM x y θ tv rv accel timestamp hostname logger_timestamp")
    return OdomRecord(ln.lineno, ln.stamp(7), ln.pose(1, "pose"))


_PARSERS = {
    **{k: _parse_flaser for k in FLASER_TYPES},
    **{k: _parse_robotlaser for k in ROBOTLASER_TYPES},
    **{k: _parse_rawlaser for k in RAWLASER_TYPES},
}


def _record(ln: _Line) -> LaserRecord | OdomRecord | None:
    """The record of one line (None: a message type evoslam skips)."""
    kind = ln.fields[0]
    if kind == "ODOM":
        return _parse_odom(ln)
    if kind in _PARSERS:
        return _PARSERS[kind](ln)
    if kind not in SKIPPED_TYPES:
        raise ln.fail(
            f"unknown message type {kind[:40]!r}; expected a CARMEN message "
            "(FLASER, ROBOTLASER1, RAWLASER1..4, ODOM, PARAM, SYNC, ...) or a # "
            "comment"
        )
    return None


def iter_records(path: str | Path) -> Iterator[LaserRecord | OdomRecord]:
    """Stream the laser and odometry records of a CARMEN log, line by line.

    A log cut off mid-line (a partial last line without its newline, or a .gz stream that
    ends early) keeps every complete line before the cut, with an :class:`InputWarning`.
    """
    spath = str(path)
    for lineno, text in text_lines(path, "CARMEN log"):
        fields = text.split()
        if not fields or fields[0].startswith("#"):
            continue
        try:
            rec = _record(_Line(spath, lineno, fields))
        except InputError:
            if text.endswith("\n"):
                raise
            warnings.warn(
                InputWarning(
                    f"{spath}:{lineno}: the log ends mid-line; its partial last line is ignored"
                ),
                stacklevel=2,
            )
            return
        if rec is not None:
            yield rec
