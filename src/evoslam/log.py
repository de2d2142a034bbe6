"""The laser log data model: scans with time, ranges, beam angles, odometry.

A :class:`Log` holds one laser stream as arrays (fast, vectorised); iterating
it yields :class:`Scan` records. Readers stream records line by line
(:func:`evoslam.io.carmen.iter_records`), so a consumer can also process a
log without holding it.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from evoslam import geometry

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Scan:
    """One laser scan.

    ``ranges`` in metres (a reading >= ``max_range`` is a no-return), ``angles``
    in the laser frame, ``odom`` the robot's odometry pose (x, y, theta) at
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
            [np.interp(t, self.times, self.poses[:, 0]),
             np.interp(t, self.times, self.poses[:, 1]),
             np.interp(t, self.times, th)],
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
    ranges : (N, B) ranges [m]
    angles : (B,) beam angles in the laser frame [rad]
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
        if self.ranges.ndim != 2 or self.ranges.shape[1] != len(self.angles):
            raise ValueError("ranges and angles disagree in beam count")
        if self.odometry is None:
            self.odometry = OdometryStream(self.times.copy(), self.odom.copy())

    def __len__(self) -> int:
        return len(self.times)

    @property
    def n_beams(self) -> int:
        return int(self.ranges.shape[1])

    def scan(self, i: int) -> Scan:
        return Scan(float(self.times[i]), self.ranges[i], self.angles, self.odom[i],
                    self.max_range, self.laser_pose)

    def __iter__(self) -> Iterator[Scan]:
        for i in range(len(self)):
            yield self.scan(i)

    @classmethod
    def from_scans(cls, scans: Iterable[Scan], source: str = "",
                   odometry: OdometryStream | None = None) -> Log:
        """Collect scans of one laser (same beam count) into a Log."""
        scans = list(scans)
        if not scans:
            raise ValueError("no scans")
        return cls(
            times=np.array([s.time for s in scans]),
            ranges=np.stack([s.ranges for s in scans]),
            angles=np.asarray(scans[0].angles, dtype=np.float64),
            odom=np.stack([s.odom for s in scans]),
            max_range=float(scans[0].max_range),
            laser_pose=np.asarray(scans[0].laser_pose, dtype=np.float64),
            odometry=odometry,
            source=source,
        )

    def subset(self, index: NDArray[np.intp]) -> Log:
        """The scans at ``index`` (same sensor, same odometry stream)."""
        return Log(self.times[index], self.ranges[index], self.angles, self.odom[index],
                   self.max_range, self.laser_pose, self.odometry, self.source, self.fov,
                   list(self.notes))

    def valid_mask(self) -> NDArray[np.bool_]:
        """Beams with a real return: finite, positive, below the maximum range."""
        r = self.ranges
        return np.isfinite(r) & (r > 0.0) & (r < self.max_range)

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0]) if len(self) > 1 else 0.0

    @property
    def odometry_length(self) -> float:
        """Path length of the odometry [m]."""
        d = np.diff(self.odometry.poses[:, :2], axis=0)
        return float(np.hypot(d[:, 0], d[:, 1]).sum())

    @property
    def field_of_view(self) -> float:
        """Field of view [rad]: as the log states it, else first to last beam."""
        if self.fov is not None:
            return float(self.fov)
        if self.n_beams < 2:
            return 0.0
        return float(abs(self.angles[-1] - self.angles[0]))
