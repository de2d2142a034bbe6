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
from enum import StrEnum
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from evoslam.errors import InputError
from evoslam.io.carmen_lines import LASER_TYPES, LaserRecord, OdomRecord, iter_records
from evoslam.log import Log, OdometryStream, geometry_note, pad_rows

Array = NDArray[np.float64]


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
