"""Submaps: local likelihood fields of a few dozen scans, in the frame of their first scan.

An active submap is a fixed-size grid around its anchor whose likelihood field
grows by splatting each inserted scan (no distance transform per scan). When
it is full it is *finished* once: cropped to its data, and given what loop
closure needs — a coarse field for the wide search (one distance transform of
the small cropped grid) and a free-space mask from ray casting its scans.
"""

from __future__ import annotations

import math
import pickle
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from evoslam import geometry
from evoslam.config import SubmapConfig
from evoslam.grid.raycast import cast_scans, empty_counts
from evoslam.limits import check_grid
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

    def emptied(self) -> Field:
        """The same grid's place, cell size and σ, without its values."""
        return Field(np.zeros((0, 0), np.float32), self.origin, self.res, self.sigma)


def far_value(sigma: float, res: float) -> float:
    """The value a new field's cells start with: 3 σ, up to whole cells (no return near)."""
    return float(np.ceil(3 * sigma / res) * res)


@numba.njit(cache=True, nogil=True)
def densify(
    points: Array, step: float, gap: float, max_gap: float = 0.0, tol: float = 1.0
) -> Array:
    """The points (K, 2) of a scan plus points every ``step`` on the segments joining
    neighbours closer than ``gap`` (a wall seen as a polyline, not a row of dots), and on
    the longer ones, up to ``max_gap``, whose neighbours on both sides continue their line
    within ``tol`` (a wall seen at a grazing angle: its returns lie far apart on it)."""
    K = len(points)
    if K < 2:
        return points
    counts = np.zeros(K - 1, dtype=np.int64)
    for i in range(K - 1):
        length = math.hypot(points[i + 1, 0] - points[i, 0], points[i + 1, 1] - points[i, 1])
        join = length < gap
        if not join and max_gap > gap and K >= 4 and 1 <= i <= K - 3 and length < max_gap:
            join = collinear(points, i, tol)
        if join:
            counts[i] = math.ceil(length / step)
    total = counts.sum()
    if total == 0:
        return points
    out = np.empty((K + total, 2))
    out[:K] = points
    q = K
    for i in range(K - 1):
        n = counts[i]
        for j in range(n):
            t = j / n
            out[q, 0] = points[i, 0] + t * (points[i + 1, 0] - points[i, 0])
            out[q, 1] = points[i, 1] + t * (points[i + 1, 1] - points[i, 1])
            q += 1
    return out


@numba.njit(cache=True, nogil=True)
def collinear(points: Array, i: int, tol: float) -> bool:
    """For the segment (p_i, p_i+1), 1 ≤ i ≤ K−3: do p_i−1 and p_i+2 lie within ``tol`` of
    its line, before and after it?"""
    ax, ay = points[i, 0], points[i, 1]
    bx, by = points[i + 1, 0], points[i + 1, 1]
    ux, uy = bx - ax, by - ay
    norm = max(math.hypot(ux, uy), 1e-12)
    ux, uy = ux / norm, uy / norm
    px, py = points[i - 1, 0] - ax, points[i - 1, 1] - ay
    qx, qy = points[i + 2, 0] - bx, points[i + 2, 1] - by
    return (
        abs(ux * py - uy * px) <= tol
        and abs(ux * qy - uy * qx) <= tol
        and ux * px + uy * py < 0
        and ux * qx + uy * qy > 0
    )


@numba.njit(cache=True, nogil=True)
def _insert(
    hits,
    misses,
    values,
    box,
    ends,
    is_hit,
    local,
    origin,
    res,
    radius,
    gap,
    max_gap,
    tol,
    bridge,
    splat_now,
):
    """:meth:`Submap.insert` compiled: cast the beams, grow the box of touched cells, join
    the returns (:func:`densify`; with ``bridge`` the joins count as hits, one per cell),
    and splat them into the field unless it is about to be rebuilt."""
    c = math.cos(local[2])
    s = math.sin(local[2])
    B = ends.shape[0]
    cells = np.empty((1, B, 2))
    for b in range(B):
        cells[0, b, 0] = (c * ends[b, 0] - s * ends[b, 1] + local[0] - origin[0]) / res
        cells[0, b, 1] = (s * ends[b, 0] + c * ends[b, 1] + local[1] - origin[1]) / res
    sensor = np.empty((1, 2))
    sensor[0, 0] = (local[0] - origin[0]) / res
    sensor[0, 1] = (local[1] - origin[1]) / res
    cast_scans(hits, misses, sensor, cells, is_hit.reshape(1, B))
    lo_x = lo_y = np.inf
    hi_x = hi_y = -np.inf
    for b in range(-1, B):
        x = sensor[0, 0] if b < 0 else cells[0, b, 0]
        y = sensor[0, 1] if b < 0 else cells[0, b, 1]
        lo_x, lo_y, hi_x, hi_y = min(lo_x, x), min(lo_y, y), max(hi_x, x), max(hi_y, y)
    box[0] = min(box[0], math.floor(lo_y))
    box[1] = min(box[1], math.floor(lo_x))
    box[2] = max(box[2], math.floor(hi_y))
    box[3] = max(box[3], math.floor(hi_x))
    ret = np.ascontiguousarray(cells[0][is_hit])
    dense = densify(ret, 0.5, gap, max_gap, tol)
    if bridge and len(dense) > len(ret):
        n = hits.shape[0]
        flat = hits.reshape(-1)
        seen = set()
        for k in range(len(ret), len(dense)):
            ex = math.floor(dense[k, 0])
            ey = math.floor(dense[k, 1])
            if 0 <= ex < n and 0 <= ey < n:
                seen.add(ey * n + ex)
        for q in seen:
            flat[q] += 1
    if splat_now:
        splat(values, dense, res, radius)


HIT_LOGODDS = 0.85  # a cell's log-odds per hit and per miss, as GridConfig's
MISS_LOGODDS = 0.4


def occupied(hits: NDArray[np.int32], misses: NDArray[np.int32]) -> NDArray[np.bool_]:
    """Cells whose log-odds (``HIT_LOGODDS`` per hit, −``MISS_LOGODDS`` per miss) is positive."""
    return hits * HIT_LOGODDS > misses * MISS_LOGODDS


@numba.njit(cache=True, nogil=True, inline="always")
def _occupied_cell(hits: int, misses: int) -> bool:
    """:func:`occupied` of one cell, compiled."""
    return hits * HIT_LOGODDS > misses * MISS_LOGODDS


@numba.njit(cache=True, nogil=True)
def _refield(values, hits, misses, r0, r1, c0, c1, res, radius):
    """The field in rows r0:r1, cols c0:c1 made anew from the :func:`occupied` cells there
    (compiled, no window-sized temporaries: a grown submap's window is 10⁶ cells)."""
    n = 0
    for r in range(r0, r1):
        for c in range(c0, c1):
            if _occupied_cell(hits[r, c], misses[r, c]):
                n += 1
    pts = np.empty((n, 2))
    q = 0
    for r in range(r0, r1):
        for c in range(c0, c1):
            values[r, c] = radius * res
            if _occupied_cell(hits[r, c], misses[r, c]):
                pts[q, 0] = c + 0.5
                pts[q, 1] = r + 0.5
                q += 1
    splat(values, pts, res, radius)


def _arrived(state: dict[str, object]) -> Submap:
    """A submap :meth:`Submap.shipped` sent: its counts as int32 again, its field at the
    value a new submap's cells start with (:meth:`Submap.complete` writes every cell)."""
    sm = Submap.__new__(Submap)
    hits = np.ascontiguousarray(state["hits"], dtype=np.int32)
    f = state["fine"]
    assert isinstance(f, Field)
    cap = far_value(float(state["sigma"]), f.res)  # as Submap.start fills a grid
    state = {
        **state,
        "hits": hits,
        "misses": np.ascontiguousarray(state["misses"], dtype=np.int32),
        "fine": Field(np.full(hits.shape, cap, np.float32), f.origin, f.res, f.sigma),
    }
    sm.__dict__.update(state)
    return sm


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
    grow_to: float = 0.0  # the grid grows to at most this side [m] (0: never grows)
    box: NDArray[np.int64] = field(default_factory=lambda: np.array([1 << 30, 1 << 30, -1, -1]))
    """Cells touched so far: row0, col0, row1, col1 (inclusive)."""
    nodes: list[int] = field(default_factory=list)
    local_poses: list[Array] = field(default_factory=list)  # scans' poses in the anchor frame
    coarse: Field | None = None
    free: NDArray[np.bool_] | None = None
    known: NDArray[np.uint8] | None = None  # cells some beam saw (finished submaps)
    centre: Array = field(default_factory=lambda: np.zeros(2))  # mean scan position (anchor)
    cut: tuple[int, int] = (0, 0)  # rows, cols cut off by close() (fine's origin is before)
    failed_at: int = -(1 << 30)  # the node of the last failed wide loop search against it
    done: bool = False  # finished
    _xy: Array | None = None  # scan_xy, once finished (a loop search reads it every time)

    @classmethod
    def start(cls, anchor: int, pose: Array, cfg: SubmapConfig, reach: float = 0.0) -> Submap:
        """An empty submap anchored at ``pose`` (the scan ``anchor``'s), ``cfg.size`` square;
        with a laser ``reach`` [m], it may grow to hold its scans' returns up to a side of
        2 · (size + reach) (checked against the memory here, before any scan goes in)."""
        size, res, sigma = cfg.size, cfg.resolution, cfg.field_sigma
        n = int(np.ceil(size / res))
        check_grid((n, n), f"a submap of {size:g} m at {res:g} m", 12)
        grow_to = 2 * (size + reach) if reach > 0 else 0.0
        if grow_to > 0:
            m = int(np.ceil(grow_to / res))
            check_grid((m, m), f"a submap grown to {grow_to:g} m at {res:g} m", 12)
        cap = far_value(sigma, res)
        f = Field(
            np.full((n, n), cap, dtype=np.float32), np.array([-size / 2, -size / 2]), res, sigma
        )
        hits, misses = empty_counts((n, n))
        return cls(
            anchor,
            np.asarray(pose, dtype=np.float64).copy(),
            f,
            sigma,
            hits,
            misses,
            cfg.refresh,
            bridge=cfg.bridge_gap,
            bridge_tol=cfg.bridge_tol,
            grow_to=grow_to,
        )

    @property
    def finished(self) -> bool:
        return self.done

    @property
    def scan_xy(self) -> Array:
        """Its scans' positions in the anchor frame (N, 2); kept once it is finished."""
        if self._xy is not None:
            return self._xy
        xy = np.asarray(self.local_poses, dtype=np.float64).reshape(-1, 3)[:, :2]
        if self.done:
            self._xy = xy
        return xy

    def release(self) -> None:
        """Drop the fields and masks of a finished submap (the graph side holds them
        packed): what stays is what the graph side reads of it to choose and place loop
        candidates (anchor, centre) and its list of scans."""
        assert self.done
        self.fine = self.coarse = self.fine.emptied()
        self.free = self.known = None
        self.hits = self.misses = np.zeros((0, 0), dtype=np.int32)  # a closed one's counts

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
        if len(ends):
            self._fit(geometry.transform_points(local, ends))
        f = self.fine
        rebuild = (len(self.nodes) + 1) % self.refresh == 0
        _insert(
            self.hits,
            self.misses,
            f.values,
            self.box,
            np.ascontiguousarray(ends),
            np.ascontiguousarray(is_hit),
            local,
            f.origin,
            f.res,
            self.radius,
            self.gap / f.res,
            self.bridge / f.res,
            self.bridge_tol / f.res,
            self.bridge > 0,
            not rebuild,
        )
        self.nodes.append(node)
        self.local_poses.append(local)
        if rebuild:
            self._rebuild()

    def _fit(self, points: Array) -> None:
        """Grow the grid (about its centre, the anchor) so that ``points`` (anchor frame)
        lie inside it with a metre to spare. A submap of a log that keeps a scan a metre
        or more apart spans 40 m of travel plus the laser's range, more than the grid the
        dense logs need: its newest scans' far returns fell off the grid, and the
        front-end matched on what was left (a corridor's heading drifted twice as fast).
        It grows to at most ``grow_to`` (returns beyond stay out, as beyond any grid)."""
        f = self.fine
        n = f.values.shape[0]
        half = n * f.res / 2
        finite = points[np.all(np.isfinite(points), axis=1)]
        if len(finite) == 0:
            return
        need = min(float(np.abs(finite).max()) + 1.0, self.grow_to / 2)
        if need <= half:
            return
        pad = int(np.ceil((need - half) / f.res))
        m = n + 2 * pad
        check_grid((m, m), f"a submap of {m * f.res:g} m at {f.res:g} m", 12)
        values = np.full((m, m), np.float32(self.radius * f.res))  # as far as it reaches
        values[pad : pad + n, pad : pad + n] = f.values
        hits = np.zeros((m, m), np.int32)
        misses = np.zeros((m, m), np.int32)
        hits[pad : pad + n, pad : pad + n] = self.hits
        misses[pad : pad + n, pad : pad + n] = self.misses
        self.fine = Field(values, f.origin - pad * f.res, f.res, f.sigma)
        self.hits, self.misses = hits, misses
        if self.box[2] >= 0:  # cells touched so far, in the new grid
            self.box += pad

    def _window(self, pad: int) -> tuple[int, int, int, int]:
        """Rows r0:r1 and columns c0:c1 of the touched cells with ``pad`` around them, within
        the grid (empty when nothing was touched)."""
        rows, cols = self.fine.values.shape
        r0, c0 = (max(int(v) - pad, 0) for v in self.box[:2])
        return r0, min(int(self.box[2]) + pad + 1, rows), c0, min(int(self.box[3]) + pad + 1, cols)

    def _rebuild(self) -> None:
        f = self.fine
        r0, r1, c0, c1 = self._window(self.radius + 1)
        if r1 <= r0 or c1 <= c0:
            return
        _refield(f.values, self.hits, self.misses, r0, r1, c0, c1, f.res, self.radius)

    def finish(self, coarse_sigma: float) -> None:
        """Crop to the data; add the coarse field and the free-space mask (done once)."""
        self.close()
        self.complete(coarse_sigma)

    def close(self) -> None:
        """Take no more scans: the front-end's part of :meth:`finish`, cheap. The grids are
        cut to the data with the field's reach around it (all that :meth:`complete` reads),
        so that a finished submap travels small; :meth:`complete` (the graph side's part:
        the field rebuilt, the coarse field, the masks) gives the same fields from them."""
        f = self.fine
        r0, r1, c0, c1 = self._window(self.radius + 1)  # what _rebuild reads
        if r1 > r0 and c1 > c0:
            cut = (slice(r0, r1), slice(c0, c1))
            # the origin stays the whole grid's until complete() crops again (one sum of
            # offsets, as finish() always made it: the same bits)
            self.fine = Field(np.ascontiguousarray(f.values[cut]), f.origin, f.res, f.sigma)
            self.hits = np.ascontiguousarray(self.hits[cut])
            self.misses = np.ascontiguousarray(self.misses[cut])
            self.box = self.box - np.array([r0, c0, r0, c0])
            self.cut = (r0, c0)
        self.done = True

    def shipped(self) -> tuple[object, ...]:
        """How the pipe to the graph process pickles a submap (a reducer of its pickler's
        own table; ``copy`` and other pickling keep the whole object). A closed submap on its
        way to be completed travels as its counts alone, in the fewest bytes that hold them:
        :meth:`complete` makes the field anew from them over the whole closed grid, so its
        values would be sent for nothing (a third of a batch's bytes, which wait in the main
        process while the graph side is busy)."""
        if not (self.done and self.coarse is None and self.hits.size):
            return self.__reduce_ex__(pickle.HIGHEST_PROTOCOL)
        state = self.__dict__.copy()
        state["fine"] = self.fine.emptied()
        if max(int(self.hits.max()), int(self.misses.max())) <= np.iinfo(np.uint16).max:
            state["hits"] = self.hits.astype(np.uint16)
            state["misses"] = self.misses.astype(np.uint16)
        return _arrived, (state,)

    def complete(self, coarse_sigma: float) -> None:
        """The graph side's part of :meth:`finish`, once (a closed submap's fields)."""
        if self.coarse is not None:
            return
        self._rebuild()
        f = self.fine
        r0, r1, c0, c1 = self._window(0)
        if r1 <= r0 or c1 <= c0:
            r0, c0, r1, c1 = 0, 0, 1, 1
        crop = (slice(r0, r1), slice(c0, c1))
        self.fine = Field(
            np.ascontiguousarray(f.values[crop]),
            f.origin + np.array([c0 + self.cut[1], r0 + self.cut[0]]) * f.res,
            f.res,
            f.sigma,
        )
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
