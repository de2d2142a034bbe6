"""CARMEN log files: a streaming reader (the writer: :mod:`evoslam.io.carmen_writer`).

Read: ``FLASER``/``RLASER`` (old front/rear laser), ``ROBOTLASER1/2`` (angles,
field of view, maximum range, laser and robot pose given), ``RAWLASER1..4``
(no pose: odometry interpolated from the ``ODOM`` stream) and ``ODOM``. Known
message types that carry nothing we use (``PARAM``, ``SYNC``, ``TRUEPOS``,
``NMEAGGA``, ...) and ``#`` comments are skipped; anything else is an error
naming the file and line. Plain text or ``.gz``.

FLASER lines carry no beam angles. :class:`BeamConvention` fixes them:
``carmen`` (CARMEN's default) starts at -90° with 1° spacing for 180/181
beams, 0.5° for 360/361 (in general 180°/(2·⌊n/2⌋)); ``centered`` uses the
same spacing centred on 0°. FLASER lines carry no maximum range either: it is
inferred as the largest reading when readings pile up at it (those are
no-returns), unless given.

ROBOTLASER and RAWLASER lines state their own start angle, resolution and
count. When all lines of the stream agree the log shares one angle array;
when they differ (a SICK laser in interlaced mode cycles through start angles
with 181 or 180 readings) the log gets per-scan geometry, one NaN-padded row
of angles per scan (see :mod:`evoslam.log`).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from evoslam import geometry
from evoslam.errors import InputError, InputWarning
from evoslam.io.files import all_numbers, is_number, number, text_lines
from evoslam.limits import MAX_ANGLE, MAX_COORD, MAX_READING, MAX_TIME
from evoslam.log import Log, OdometryStream, geometry_note, pad_rows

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

# Message types of CARMEN's logger (and common extensions) that hold nothing we use.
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
# Readings that pile up at the largest value mark a no-return maximum range
# when they are at least this share of all readings.
_MAX_RANGE_PILE = 5e-4


class BeamConvention(StrEnum):
    """How beam angles are laid out for FLASER lines (which carry none)."""

    CARMEN = "carmen"
    CENTERED = "centered"


def flaser_angles(n: int, convention: BeamConvention = BeamConvention.CARMEN) -> Array:
    """Beam angles [rad] of an n-beam FLASER scan under ``convention``."""
    step = math.pi / max(2 * (n // 2), 1)
    idx = np.arange(n, dtype=np.float64)
    if BeamConvention(convention) is BeamConvention.CARMEN:
        return -math.pi / 2 + idx * step
    return (idx - (n - 1) / 2.0) * step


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


def infer_max_range(ranges: Array) -> float:
    """The no-return value of a log: its largest reading if readings pile up there, else inf.

    NaN readings (invalid, or the padding of short scans) are not counted."""
    finite = int(np.count_nonzero(~np.isnan(ranges)))
    if finite == 0:
        return math.inf
    top = float(np.nanmax(ranges))
    piled = int(np.count_nonzero(ranges >= top - 1e-9))
    return top if top > 0 and piled >= max(3, _MAX_RANGE_PILE * finite) else math.inf


def read_carmen(
    path: str | Path,
    laser: str | None = None,
    beams: BeamConvention | str = BeamConvention.CARMEN,
    max_range: float | None = None,
    pose_field: str = "odom",
) -> Log:
    """Read one laser stream of a CARMEN log into a :class:`Log`.

    ``laser`` picks the message type (default: the first present of
    :data:`LASER_TYPES`); ``beams`` the FLASER angle convention; ``max_range``
    overrides the log's or the inferred maximum range. ``pose_field="estimate"``
    takes FLASER's first pose triple (x y θ, where corrected logs keep their
    estimate) as the scans' poses instead of the odometry triple.
    """
    spath = str(path)
    lasers: dict[str, list[LaserRecord]] = {}
    odoms: list[OdomRecord] = []
    for rec in iter_records(path):
        if isinstance(rec, OdomRecord):
            odoms.append(rec)
        else:
            lasers.setdefault(rec.kind, []).append(rec)
    if laser is not None and laser not in LASER_TYPES:
        raise InputError(
            f"--laser {laser} is not a laser message type; expected one of "
            f"{', '.join(LASER_TYPES)} (found in this log: "
            f"{', '.join(sorted(lasers)) or 'none'})",
            spath,
        )
    if laser is not None and laser not in lasers:
        found = ", ".join(sorted(lasers)) or "none"
        raise InputError(f"no {laser} lines (laser messages found: {found})", spath)
    if not lasers:
        raise InputError(
            "no laser scans found; expected FLASER, ROBOTLASER1 or RAWLASER1..4 lines", spath
        )
    kind = laser or next(k for k in LASER_TYPES if k in lasers)
    recs = lasers[kind]
    first = recs[0]
    n = len(first.ranges)
    # lines that state their own angles may differ (a SICK in interlaced mode cycles through
    # start angles and counts); FLASER lines carry none, so theirs must share one layout
    per_scan = first.start_angle is not None and any(
        len(r.ranges) != n or r.start_angle != first.start_angle or r.resolution != first.resolution
        for r in recs
    )
    if first.start_angle is None:
        for r in recs:
            if len(r.ranges) != n:
                raise InputError(
                    f"{kind} has {len(r.ranges)} readings, expected {n} like the "
                    f"first {kind} line (line {first.line}): {kind} lines carry "
                    "no beam angles, so every line needs the same count",
                    spath,
                    r.line,
                )
    times = np.array([r.time for r in recs])
    if per_scan:
        ranges = pad_rows([r.ranges for r in recs])
    else:
        ranges = np.stack([r.ranges for r in recs]) if n else np.zeros((len(recs), 0))
    notes: list[str] = []
    odometry = None
    if odoms:
        odometry = OdometryStream(
            np.array([o.time for o in odoms]), np.stack([o.pose for o in odoms])
        )
    if pose_field == "estimate" and first.estimate is not None:
        odom = np.stack([r.estimate for r in recs])
    elif first.odom is not None:
        odom = np.stack([r.odom for r in recs])
    elif odometry is not None:
        odom = odometry.interpolate(times)
        notes.append(f"{kind} poses interpolated from {len(odoms)} ODOM lines")
    else:
        raise InputError(f"{kind} lines carry no pose and the log has no ODOM lines", spath)
    if first.start_angle is None:
        angles = flaser_angles(n, BeamConvention(beams))
        fov = math.pi
        stated_max = None
    elif per_scan:
        angles = pad_rows([r.start_angle + np.arange(len(r.ranges)) * r.resolution for r in recs])
        fov = max(r.fov for r in recs)
        stated_max = first.max_range
    else:
        angles = first.start_angle + np.arange(n) * first.resolution
        fov = first.fov
        stated_max = first.max_range
    if max_range is None:
        max_range = stated_max if stated_max else infer_max_range(ranges)
        if stated_max is None:
            notes.append(f"maximum range inferred: {max_range:g} m")
    laser_pose = first.laser_pose if first.laser_pose is not None else np.zeros(3)
    log = Log(
        times=times,
        ranges=ranges,
        angles=angles,
        odom=odom,
        max_range=float(max_range),
        laser_pose=laser_pose,
        odometry=odometry,
        source=spath,
        fov=fov,
        notes=notes,
    )
    if per_scan:
        log.notes.append(geometry_note(log))
    return log
