"""Occupancy grid with hit and miss counts (Layer 2; hits alone are Layer 1).

The grid is sized from the data (poses and beam endpoints, plus a margin),
so a log whose odometry starts far from the origin gets a small grid there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from evoslam import beams, geometry
from evoslam.config import GridConfig
from evoslam.grid.raycast import cast_scans, empty_counts
from evoslam.io.mapfile import MapImage
from evoslam.log import Log

Array = NDArray[np.float64]
BAND_CELLS = 1 << 20  # cells of the map turned into an image at once
CHUNK = 1000  # scans cast into a map at once


def scan_endpoints(
    log: Log, poses: Array, cfg: GridConfig, rows: slice = slice(None)
) -> tuple[Array, Array, NDArray]:
    """Sensor positions (N, 2), beam endpoints (N, B', 2) in the world, and hit flags (N, B')
    of the scans ``rows`` (``poses``: theirs).

    No-returns (and returns beyond ``hit_range``) end at ``free_range`` as misses;
    invalid readings (zero or NaN, which also pads short scans) get NaN endpoints and are
    skipped.
    """
    sensor = geometry.compose(poses, log.laser_pose)
    r = log.ranges[rows, :: cfg.beam_stride]
    ang = log.angle_table()[rows, :: cfg.beam_stride]  # each scan's own angles
    hit = (r > 0) & (r < log.max_range)
    if cfg.hit_range is not None:
        hit &= r <= cfg.hit_range
    length = np.where(r > 0, beams.lengths(r, hit, cfg.free_range), np.nan)
    end = beams.ends(sensor[:, 0, None], sensor[:, 1, None], sensor[:, 2, None] + ang, length)
    return sensor[:, :2], end, hit


@dataclass
class OccupancyGrid:
    hits: NDArray[np.int32]
    misses: NDArray[np.int32]
    resolution: float
    origin: Array  # world (x, y) of the lower-left corner of cell (0, 0)

    @classmethod
    def around(cls, points: Array, cfg: GridConfig) -> OccupancyGrid:
        """An empty grid covering ``points`` (K, 2) plus the margin."""
        pts = points[np.all(np.isfinite(points), axis=1)]
        lo = np.floor((pts.min(0) - cfg.margin) / cfg.resolution) * cfg.resolution
        hi = pts.max(0) + cfg.margin
        shape = np.ceil((hi - lo) / cfg.resolution).astype(int) + 1
        hits, misses = empty_counts((int(shape[1]), int(shape[0])))
        return cls(hits, misses, cfg.resolution, lo)

    @classmethod
    def from_log(cls, log: Log, poses: Array, cfg: GridConfig) -> OccupancyGrid:
        """The map of ``log``'s scans at ``poses``, cast :data:`CHUNK` scans at a time (a
        long log's beam ends at once would take more memory than its map)."""
        parts = [slice(a, a + CHUNK) for a in range(0, len(poses), CHUNK)]
        lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
        for rows in parts:  # the extent first, so that the grid is allocated once
            sensors, ends, _ = scan_endpoints(log, poses[rows], cfg, rows)
            pts = np.concatenate([sensors, ends.reshape(-1, 2)])
            pts = pts[np.all(np.isfinite(pts), axis=1)]
            if len(pts):
                lo, hi = np.minimum(lo, pts.min(0)), np.maximum(hi, pts.max(0))
        grid = cls.around(np.stack([lo, hi]) if np.isfinite(lo).all() else poses[:, :2], cfg)
        for rows in parts:
            grid.add(*scan_endpoints(log, poses[rows], cfg, rows))
        return grid

    def to_cells(self, xy: Array) -> Array:
        """World coordinates to continuous cell coordinates (column, row)."""
        return (xy - self.origin) / self.resolution

    def add(self, sensors: Array, ends: Array, hit: NDArray) -> int:
        """Cast beams into the grid; returns the number of cell updates."""
        return int(
            cast_scans(self.hits, self.misses, self.to_cells(sensors), self.to_cells(ends), hit)
        )

    @property
    def known(self) -> NDArray[np.bool_]:
        return (self.hits + self.misses) > 0

    def log_odds(self, cfg: GridConfig) -> Array:
        return self.hits * cfg.l_occ + self.misses * cfg.l_free

    def probability(self, cfg: GridConfig) -> Array:
        return 1.0 / (1.0 + np.exp(-np.clip(self.log_odds(cfg), -50, 50)))

    def to_image(self, cfg: GridConfig) -> MapImage:
        """The map_server image, made a band of rows at a time (the probabilities of a large
        map at once would take 24 bytes a cell)."""
        rows, cols = self.hits.shape
        band = max(1, BAND_CELLS // max(cols, 1))
        data = np.empty((rows, cols), np.uint8)
        for a in range(0, rows, band):
            part = OccupancyGrid(
                self.hits[a : a + band], self.misses[a : a + band], self.resolution, self.origin
            )
            data[a : a + band] = MapImage.from_probability(
                part.probability(cfg), part.known, self.resolution, self.origin
            ).data
        return MapImage(data, float(self.resolution), np.asarray(self.origin, np.float64)[:2])
