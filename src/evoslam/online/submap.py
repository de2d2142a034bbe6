"""Submaps: local likelihood fields of a few dozen scans, in the frame of their first scan.

An active submap is a fixed-size grid around its anchor whose likelihood field
grows by splatting each inserted scan (no distance transform per scan). When
it is full it is *finished* once: cropped to its data, and given what loop
closure needs — a coarse field for the wide search (one distance transform of
the small cropped grid) and a free-space mask from ray casting its scans.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from evoslam import geometry
from evoslam.grid.raycast import cast_scans, empty_counts
from evoslam.online.kernels import splat

Array = NDArray[np.float64]


@dataclass
class Field:
    """A truncated distance field [m] (rows = y, cols = x), lower-left corner, cell size, and
    the σ of its likelihood exp(−d²/2σ²)."""

    values: NDArray[np.float32]
    origin: Array
    res: float
    sigma: float


def densify(points: Array, step: float, gap: float, max_gap: float = 0.0,
            tol: float = 1.0) -> Array:
    """The points (K, 2) of a scan plus points every ``step`` on the segments joining
    neighbours closer than ``gap`` (a wall seen as a polyline, not a row of dots), and on
    the longer ones, up to ``max_gap``, whose neighbours on both sides continue their line
    within ``tol`` (a wall seen at a grazing angle: its returns lie far apart on it)."""
    if len(points) < 2:
        return points
    d = np.diff(points, axis=0)
    length = np.hypot(d[:, 0], d[:, 1])
    join = length < gap
    if max_gap > gap and len(points) >= 4:
        join[1:-1] |= (length[1:-1] < max_gap) & collinear(points, tol)
    n = np.where(join, np.ceil(length / step).astype(np.int64), 0)
    seg = np.repeat(np.arange(len(d)), n)
    if len(seg) == 0:
        return points
    t = (np.arange(len(seg)) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(np.maximum(n, 1), n)
    extra = points[seg] + t[:, None] * d[seg]
    return np.ascontiguousarray(np.concatenate([points, extra]))


def collinear(points: Array, tol: float) -> NDArray[np.bool_]:
    """For each inner segment (p_i, p_i+1), i = 1 … K−3: do p_i−1 and p_i+2 lie within
    ``tol`` of its line, before and after it?"""
    a, b = points[1:-2], points[2:-1]
    u = b - a
    u /= np.maximum(np.hypot(u[:, 0], u[:, 1]), 1e-12)[:, None]
    before, after = points[:-3] - a, points[3:] - b
    cross = np.abs(u[:, 0] * before[:, 1] - u[:, 1] * before[:, 0])
    cross2 = np.abs(u[:, 0] * after[:, 1] - u[:, 1] * after[:, 0])
    ahead = (u * before).sum(1) < 0
    ahead2 = (u * after).sum(1) > 0
    return (cross <= tol) & (cross2 <= tol) & ahead & ahead2


def occupied(hits: NDArray[np.int32], misses: NDArray[np.int32]) -> NDArray[np.bool_]:
    """Cells whose log-odds (0.85 per hit, −0.4 per miss, as GridConfig) is positive."""
    return hits * 0.85 > misses * 0.4


@dataclass
class Submap:
    anchor: int  # node (processed-scan number) whose frame the submap lives in
    anchor_pose: Array  # the anchor's front-end pose when the submap started
    fine: Field
    sigma: float
    hits: NDArray[np.int32]
    misses: NDArray[np.int32]
    refresh: int = 5
    gap: float = 0.3  # neighbouring returns closer than this [m] are joined
    bridge: float = 0.0  # ... and up to this far apart when they continue a line [m]
    bridge_tol: float = 0.05  # ... within this distance [m]
    box: NDArray[np.int64] = field(default_factory=lambda: np.array([1 << 30, 1 << 30, -1, -1]))
    """Cells touched so far: row0, col0, row1, col1 (inclusive)."""
    nodes: list[int] = field(default_factory=list)
    local_poses: list[Array] = field(default_factory=list)  # scans' poses in the anchor frame
    coarse: Field | None = None
    free: NDArray[np.bool_] | None = None
    known: NDArray[np.uint8] | None = None  # cells some beam saw (finished submaps)
    centre: Array = field(default_factory=lambda: np.zeros(2))  # mean scan position (anchor)
    failed_at: int = -(1 << 30)  # the node of the last failed wide loop search against it
    done: bool = False  # finished

    @classmethod
    def start(cls, anchor: int, pose: Array, size: float, res: float, sigma: float,
              refresh: int = 5, bridge: float = 0.0, bridge_tol: float = 0.05) -> Submap:
        n = int(np.ceil(size / res))
        cap = np.ceil(3 * sigma / res) * res
        f = Field(np.full((n, n), cap, dtype=np.float32), np.array([-size / 2, -size / 2]), res,
                  sigma)
        hits, misses = empty_counts((n, n))
        return cls(anchor, np.asarray(pose, dtype=np.float64).copy(), f, sigma, hits, misses,
                   refresh, bridge=bridge, bridge_tol=bridge_tol)

    @property
    def finished(self) -> bool:
        return self.done

    def release(self) -> None:
        """Drop the fields and masks of a finished submap (the loop-closure worker holds
        them): what stays is what the main loop reads of it (anchor, centre, nodes)."""
        assert self.done
        self.fine = self.coarse = Field(np.zeros((0, 0), np.float32), self.fine.origin,
                                        self.fine.res, self.fine.sigma)
        self.free = self.known = None

    @property
    def radius(self) -> int:
        return int(np.ceil(3 * self.sigma / self.fine.res))

    def to_local(self, pose: Array) -> Array:
        """A front-end pose in this submap's frame."""
        return geometry.relative(self.anchor_pose, pose)

    def insert(self, node: int, pose: Array, ends: Array, is_hit: NDArray[np.bool_]) -> None:
        """Add a scan at front-end ``pose``: beam ends (B, 2, robot frame), which are returns.

        Returns are splatted into the field at once; every ``refresh`` scans the
        field is rebuilt from the occupied cells only, so that what later scans
        see as free (people walking by) leaves the field.
        """
        local = self.to_local(pose)
        f = self.fine
        cells = (geometry.transform_points(local, ends) - f.origin) / f.res
        sensor = (local[:2] - f.origin) / f.res
        cast_scans(self.hits, self.misses, sensor[None], cells[None], is_hit[None])
        lo = np.floor(np.minimum(cells.min(0), sensor)).astype(np.int64)
        hi = np.floor(np.maximum(cells.max(0), sensor)).astype(np.int64)
        self.box = np.concatenate([np.minimum(self.box[:2], lo[::-1]),
                                   np.maximum(self.box[2:], hi[::-1])])
        self.nodes.append(node)
        self.local_poses.append(local)
        ret = cells[is_hit]
        dense = densify(ret, 0.5, self.gap / f.res, self.bridge / f.res, self.bridge_tol / f.res)
        if self.bridge > 0 and len(dense) > len(ret):
            # the joins count as returns, so the wall stays whole when the field is rebuilt
            # from the occupied cells (one count per cell and scan)
            ex = np.floor(dense[len(ret):]).astype(np.intp)
            n = self.hits.shape[0]
            ok = (ex >= 0).all(1) & (ex < n).all(1)
            self.hits.ravel()[np.unique(ex[ok, 1] * n + ex[ok, 0])] += 1
        if len(self.nodes) % self.refresh == 0:
            self._rebuild()
        else:
            splat(f.values, dense, f.res, self.radius)

    def _rebuild(self) -> None:
        f = self.fine
        n = f.values.shape[0]
        pad = self.radius + 1
        r0, c0 = (max(int(v) - pad, 0) for v in self.box[:2])
        r1, c1 = (min(int(v) + pad + 1, n) for v in self.box[2:])
        if r1 <= r0 or c1 <= c0:
            return
        win = (slice(r0, r1), slice(c0, c1))
        rows, cols = np.nonzero(occupied(self.hits[win], self.misses[win]))
        f.values[win] = self.radius * f.res
        pts = np.stack([cols + c0 + 0.5, rows + r0 + 0.5], axis=-1).astype(np.float64)
        splat(f.values, pts, f.res, self.radius)

    def finish(self, coarse_sigma: float) -> None:
        """Crop to the data; add the coarse field and the free-space mask (done once)."""
        self._rebuild()
        f = self.fine
        n = f.values.shape[0]
        r0, c0 = (max(int(v), 0) for v in self.box[:2])
        r1, c1 = (min(int(v) + 1, n) for v in self.box[2:])
        if r1 <= r0 or c1 <= c0:
            r0, c0, r1, c1 = 0, 0, 1, 1
        crop = (slice(r0, r1), slice(c0, c1))
        self.fine = Field(np.ascontiguousarray(f.values[crop]),
                          f.origin + np.array([c0, r0]) * f.res, f.res, f.sigma)
        hits, misses = self.hits[crop], self.misses[crop]
        occ = occupied(hits, misses)
        if occ.any():
            coarse = (ndimage.distance_transform_edt(~occ) * f.res).astype(np.float32)
        else:
            coarse = np.full_like(self.fine.values, 1e3)
        self.coarse = Field(coarse, self.fine.origin, f.res, coarse_sigma)
        self.free = (misses >= 2) & ~occ & (self.fine.values > 2 * f.res)
        self.known = ((hits + misses) > 0).astype(np.uint8)
        self.centre = np.array(self.local_poses)[:, :2].mean(axis=0)
        self.hits = self.misses = np.zeros((0, 0), dtype=np.int32)  # no longer needed
        self.done = True
