"""The laser log data model: scans with time, ranges, beam angles, odometry.

A :class:`Log` holds one laser stream as arrays (fast, vectorised); iterating
it yields :class:`Scan` records. Readers stream records line by line
(:func:`evoslam.io.carmen_lines.iter_records`), so a consumer can also process a
log without holding it.

Beam geometry is either shared, ``angles`` (B,) for every scan, or per scan,
``angles`` (N, B) with one row per scan (a laser whose scans differ in start
angle, resolution or count, e.g. a SICK in interlaced mode). B is then the
largest count; a shorter scan's trailing entries are NaN in both ``ranges``
and ``angles``. A NaN range is an invalid reading (neither a hit nor free
space) everywhere.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from evoslam import geometry
from evoslam.errors import InputError

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Scan:
    """One laser scan.

    ``ranges`` in metres (a reading >= ``max_range`` is a no-return, NaN an
    invalid reading), ``angles`` in the laser frame (NaN where ``ranges`` pads
    a short scan of a per-scan log), ``odom`` the robot's odometry pose (x, y, theta) at
    ``time``, ``laser_pose`` the laser's pose in the robot frame.
    """

    time: float
    ranges: Array
    angles: Array
    odom: Array
    max_range: float
    laser_pose: Array = field(default_factory=lambda: np.zeros(3))


@dataclass
class OdometryStream:
    """Odometry samples (ODOM lines or equivalent), sorted by time."""

    times: Array
    poses: Array

    def __len__(self) -> int:
        return len(self.times)

    def nearest(self, t: Array) -> Array:
        """Pose of the nearest sample in time for each of ``t`` (no interpolation)."""
        return self.poses[nearest_index(self.times, t)]

    def interpolate(self, t: Array) -> Array:
        """Poses at times ``t``, linear in x, y and in the unwrapped heading."""
        t = np.asarray(t, dtype=np.float64)
        th = np.unwrap(self.poses[:, 2])
        out = np.stack(
            [
                np.interp(t, self.times, self.poses[:, 0]),
                np.interp(t, self.times, self.poses[:, 1]),
                np.interp(t, self.times, th),
            ],
            axis=-1,
        )
        out[..., 2] = geometry.wrap(out[..., 2])
        return out


def nearest_index(times: Array, t: Array) -> NDArray[np.intp]:
    """Index of the nearest entry of sorted ``times`` for each of ``t``."""
    t = np.asarray(t, dtype=np.float64)
    idx = np.clip(np.searchsorted(times, t), 1, max(len(times) - 1, 1))
    if len(times) == 1:
        return np.zeros(t.shape, dtype=np.intp)
    left = times[idx - 1]
    right = times[idx]
    return np.where(np.abs(t - left) <= np.abs(right - t), idx - 1, idx)


@dataclass
class Log:
    """One laser stream: N scans of B beams.

    Attributes
    ----------
    times : (N,) scan time stamps [s]
    ranges : (N, B) ranges [m]; NaN is an invalid reading (and pads short scans)
    angles : (B,) beam angles in the laser frame [rad], shared by every scan, or (N, B)
        one row per scan, NaN-padded like ``ranges`` (see the module docstring)
    odom : (N, 3) odometry pose of the robot at each scan
    max_range : readings >= this are no-returns (free space only)
    laser_pose : (3,) laser pose in the robot frame
    odometry : the full odometry stream when the log has one (else built from ``odom``)
    source : file the log was read from
    fov : field of view [rad] when the log states it (else derived from ``angles``)
    """

    times: Array
    ranges: Array
    angles: Array
    odom: Array
    max_range: float
    laser_pose: Array = field(default_factory=lambda: np.zeros(3))
    odometry: OdometryStream | None = None
    source: str = ""
    fov: float | None = None
    notes: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        n = len(self.times)
        if self.ranges.shape[0] != n or self.odom.shape != (n, 3):
            raise ValueError("times, ranges and odom disagree in length")
        self.angles = np.asarray(self.angles)
        if self.ranges.ndim != 2:
            raise ValueError("ranges must be (N, B)")
        if self.angles.ndim == 1:
            if self.ranges.shape[1] != len(self.angles):
                raise ValueError("ranges and angles disagree in beam count")
        elif self.angles.ndim == 2:
            if self.angles.shape != self.ranges.shape:
                raise ValueError(
                    f"a per-scan angle table must match ranges {self.ranges.shape}, "
                    f"not {self.angles.shape}"
                )
            pad = np.isnan(self.angles)
            if np.any(pad & ~np.isnan(self.ranges)):
                raise ValueError("a beam without an angle (NaN) must have a NaN range")
            if np.any(pad[:, :-1] & ~pad[:, 1:]):
                raise ValueError("NaN angles may only pad the end of a scan")
        else:
            raise ValueError(f"angles must be (B,) or (N, B), not {self.angles.shape}")
        if self.odometry is None:
            self.odometry = OdometryStream(self.times.copy(), self.odom.copy())

    def __len__(self) -> int:
        return len(self.times)

    @property
    def n_beams(self) -> int:
        """B: the beam count, the largest one when scans differ."""
        return int(self.ranges.shape[1])

    @property
    def per_scan_geometry(self) -> bool:
        """Whether each scan has its own row of beam angles."""
        return self.angles.ndim == 2

    @property
    def varying_beams(self) -> bool:
        """Whether the beams' angles change from scan to scan (a laser in interlaced mode),
        not only their count: a beam of some scan off the same beam of the first scan with
        readings (NaN padding ignored)."""
        if self.angles.ndim == 1:
            return False
        some = np.isfinite(self.angles).any(axis=1)
        if some.sum() < 2:
            return False
        rows = self.angles[some]
        with np.errstate(invalid="ignore"):
            off = np.abs(rows[1:] - rows[0])
        return bool(np.any(off[np.isfinite(off)] > 1e-9))

    def scan_angles(self, i: int) -> Array:
        """Beam angles (B,) of scan ``i`` (NaN-padded when it has fewer readings)."""
        return self.angles[i] if self.angles.ndim == 2 else self.angles

    def angle_table(self) -> Array:
        """Beam angles (N, B) of every scan: the per-scan table, or a read-only broadcast
        view of the shared angles."""
        if self.angles.ndim == 2:
            return self.angles
        return np.broadcast_to(self.angles, self.ranges.shape)

    def beam_counts(self) -> NDArray[np.intp]:
        """Readings (N,) of each scan without the NaN padding."""
        if self.angles.ndim == 1:
            return np.full(len(self), self.n_beams, dtype=np.intp)
        return np.count_nonzero(~np.isnan(self.angles), axis=1).astype(np.intp)

    def scan(self, i: int) -> Scan:
        return Scan(
            float(self.times[i]),
            self.ranges[i],
            self.scan_angles(i),
            self.odom[i],
            self.max_range,
            self.laser_pose,
        )

    def __iter__(self) -> Iterator[Scan]:
        for i in range(len(self)):
            yield self.scan(i)

    @classmethod
    def from_scans(
        cls, scans: Iterable[Scan], source: str = "", odometry: OdometryStream | None = None
    ) -> Log:
        """Collect scans of one laser into a Log: shared angles when every scan has the same,
        else a per-scan table with shorter scans NaN-padded."""
        scans = list(scans)
        if not scans:
            raise ValueError("no scans")
        first = np.asarray(scans[0].angles, dtype=np.float64)
        if all(np.array_equal(s.angles, first, equal_nan=True) for s in scans):
            ranges, angles = np.stack([s.ranges for s in scans]), first
        else:
            ranges = pad_rows([s.ranges for s in scans])
            angles = pad_rows([s.angles for s in scans])
        return cls(
            times=np.array([s.time for s in scans]),
            ranges=ranges,
            angles=angles,
            odom=np.stack([s.odom for s in scans]),
            max_range=float(scans[0].max_range),
            laser_pose=np.asarray(scans[0].laser_pose, dtype=np.float64),
            odometry=odometry,
            source=source,
        )

    def subset(self, index: NDArray[np.intp]) -> Log:
        """The scans at ``index`` (same sensor, same odometry stream)."""
        angles = self.angles[index] if self.per_scan_geometry else self.angles
        return Log(
            self.times[index],
            self.ranges[index],
            angles,
            self.odom[index],
            self.max_range,
            self.laser_pose,
            self.odometry,
            self.source,
            self.fov,
            list(self.notes),
        )

    def farthest_reading(self) -> float:
        """The farthest finite reading [m], at most the maximum range (0 without any)."""
        finite = self.ranges[np.isfinite(self.ranges)]
        return min(float(finite.max()) if finite.size else 0.0, self.max_range)

    def valid_mask(self) -> NDArray[np.bool_]:
        """Beams with a real return: finite, positive, below the maximum range."""
        r = self.ranges
        return np.isfinite(r) & (r > 0.0) & (r < self.max_range)

    @property
    def duration(self) -> float:
        """Time from the earliest to the latest stamp [s] (in any order)."""
        return float(self.times.max() - self.times.min()) if len(self) > 1 else 0.0

    @property
    def backwards(self) -> NDArray[np.intp]:
        """The scans stamped before some earlier scan (their indices)."""
        if len(self) < 2:
            return np.zeros(0, dtype=np.intp)
        return np.flatnonzero(self.times[1:] < np.maximum.accumulate(self.times)[:-1]) + 1

    def check_time_order(self, needs: str) -> None:
        """An InputError unless the scans are in time order (``needs``: what requires it)."""
        back = self.backwards
        if back.size:
            k = int(back[0])
            raise InputError(
                f"scan {k + 1} (t = {self.times[k]:.6f}) is stamped before scan "
                f"{k} (t = {self.times[k - 1]:.6f}); {back.size} scans go back in "
                f"time, and {needs} needs the scans in time order",
                self.source,
            )

    @property
    def odometry_length(self) -> float:
        """Path length of the odometry [m]."""
        d = np.diff(self.odometry.poses[:, :2], axis=0)
        return float(np.hypot(d[:, 0], d[:, 1]).sum())

    @property
    def field_of_view(self) -> float:
        """Field of view [rad]: as the log states it, else first to last beam (per-scan: the
        largest such span over the scans)."""
        if self.fov is not None:
            return float(self.fov)
        if self.n_beams < 2:
            return 0.0
        if not self.per_scan_geometry:
            return float(abs(self.angles[-1] - self.angles[0]))
        counts = self.beam_counts()
        rows = np.flatnonzero(counts >= 2)
        if rows.size == 0:
            return 0.0
        a = self.angles[rows]
        return float(np.max(np.abs(a[np.arange(len(rows)), counts[rows] - 1] - a[:, 0])))


def pad_rows(rows: Iterable[ArrayLike]) -> Array:
    """Rows of different lengths as one (N, B) array, B the longest, padded with NaN."""
    rows = [np.asarray(r, dtype=np.float64) for r in rows]
    out = np.full((len(rows), max((len(r) for r in rows), default=0)), np.nan)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return out


def geometry_note(log: Log) -> str | None:
    """What differs between the scans of a per-scan log, e.g. "per-scan beam geometry:
    4 start angles, 180–181 readings" (None for shared angles)."""
    if not log.per_scan_geometry or len(log) == 0:
        return None
    counts = log.beam_counts()
    a = log.angles
    starts = np.unique(np.round(a[counts > 0, 0], 9))
    two = counts >= 2
    steps = np.unique(np.round(a[two, 1] - a[two, 0], 9))
    parts = [f"{len(starts)} start angle{'s' * (len(starts) != 1)}"]
    if len(steps) > 1:
        parts.append(f"{len(steps)} resolutions")
    lo, hi = int(counts.min()), int(counts.max())
    parts.append(f"{lo}–{hi} readings" if lo != hi else f"{lo} readings")
    return "per-scan beam geometry: " + ", ".join(parts)
