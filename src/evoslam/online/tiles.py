"""The whole log's distance field as tiles: memory follows what the laser saw, not the extent.

The final passes match every scan against one map of the whole log. As a dense grid that
map is sized by the log's bounding box, which grows with the square of its length (a 2 km
building: 13 GB at 5 cm); what the scans saw grows with the length. So the field is kept as
square tiles of :data:`TILE` cells, stored only where a wall lies within the field's cap
(:data:`CAP`), and nothing is built at extent size. Beyond the cap the field is flat, so a
point more than a metre from every wall no longer pulls its scan (the re-match's Huber
cost pulled it with constant strength at any distance: an outlier's pull — a person, a
door, glass; with a cap of 5 m belgioioso's seeds 1–3 ended at the same ATE to the mm):

- returns are counted per cell by sorting their cell numbers (only cells with returns
  exist), and the misses only for the cells that could be walls (two returns or more), by
  tracing every beam against a tiled lookup of those cells (:func:`_count_misses`, the
  same Bresenham walk as :func:`evoslam.grid.raycast.cast_scans`, so the walls are the
  dense grid's);
- each tile's distances come from a distance transform of the tile and a rim of the cap's
  width around it (exact up to the cap);
- a pass over some scans asks for the dense crop under their points (:meth:`TiledField.crop`)
  and runs the dense kernels on it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from evoslam.grid.raycast import line_start, line_step
from evoslam.limits import check_grid
from evoslam.online.submap import occupied

Array = NDArray[np.float64]
TILE = 128  # cells on a tile's side (at 5 cm: 6.4 m)
CAP = 1.0  # m: distances are exact up to this and held at it beyond


def _rim(res: float, cap: float) -> int:
    """Cells around a tile that its distance transform must see to be exact up to ``cap``."""
    return math.ceil(cap / res) + 2


def tile_cells(res: float, cap: float = CAP) -> int:
    """The side of a tile [cells]: :data:`TILE`, or larger when the cap's rim would not fit."""
    return max(TILE, 1 << math.ceil(math.log2(_rim(res, cap))))


def tile_bytes(res: float, cap: float = CAP) -> int:
    """A stored tile's distances (float32) and its wall lookup while it is built (int32)."""
    return 2 * 4 * tile_cells(res, cap) ** 2


@dataclass
class TiledField:
    """A distance field [m] held at ``cap`` beyond it, as tiles (``tiles[index[R, C]]`` is
    the tile of rows R·T… and columns C·T…, -1: all at the cap); ``origin`` the world
    position of cell (0, 0)'s lower-left corner."""

    tiles: NDArray[np.float32]  # (n, T, T)
    index: NDArray[np.int32]  # (tile rows, tile columns)
    origin: Array
    res: float
    cap: float

    @property
    def nbytes(self) -> int:
        return int(self.tiles.nbytes + self.index.nbytes)

    def crop(self, lo: Array, hi: Array) -> tuple[NDArray[np.float32], Array]:
        """The dense field over the world box ``lo``–``hi`` (m) and its lower-left corner."""
        T = self.tiles.shape[1]
        c0, r0 = np.floor((np.asarray(lo) - self.origin) / self.res).astype(int)
        c1, r1 = np.ceil((np.asarray(hi) - self.origin) / self.res).astype(int) + 1
        check_grid((r1 - r0, c1 - c0), "a crop of the final field", 4)
        out = np.full((r1 - r0, c1 - c0), self.cap, dtype=np.float32)
        R, C = self.index.shape
        for tr in range(max(r0 // T, 0), min((r1 - 1) // T + 1, R)):
            for tc in range(max(c0 // T, 0), min((c1 - 1) // T + 1, C)):
                k = self.index[tr, tc]
                if k < 0:
                    continue
                a, b = max(tr * T, r0), min((tr + 1) * T, r1)  # rows of the tile in the crop
                c, d = max(tc * T, c0), min((tc + 1) * T, c1)
                out[a - r0 : b - r0, c - c0 : d - c0] = self.tiles[
                    k, a - tr * T : b - tr * T, c - tc * T : d - tc * T
                ]
        return out, self.origin + np.array([c0, r0]) * self.res


@numba.njit(cache=True, nogil=True)
def _count_misses(index, lut, T, sensors, ends, starts, is_hit, misses):
    """Add to ``misses[id]`` every beam (sensor ``sensors[i]`` to ``ends[j]``, cell units,
    scans' beams ``starts[i]``…``starts[i+1]``) that crosses — or ends without a return in —
    a cell whose lookup (``lut[index[r // T, c // T], r % T, c % T]``) is an id ≥ 0. The cell
    walk of :func:`evoslam.grid.raycast.cast_scans`."""
    R, C = index.shape
    for i in range(sensors.shape[0]):
        c0 = int(np.floor(sensors[i, 0]))
        r0 = int(np.floor(sensors[i, 1]))
        for j in range(starts[i], starts[i + 1]):
            if np.isnan(ends[j, 0]) or np.isnan(ends[j, 1]):
                continue  # no beam (as cast_scans skips it)
            r1 = int(np.floor(ends[j, 1]))
            c1 = int(np.floor(ends[j, 0]))
            dr, dc, sr, sc, err = line_start(r0, c0, r1, c1)
            r, c = r0, c0
            last = not is_hit[j]  # a no-return's end cell is a miss too
            while True:
                at_end = r == r1 and c == c1
                if at_end and not last:
                    break
                if r >= 0 and c >= 0:
                    tr = r // T
                    tc = c // T
                    if tr < R and tc < C:
                        k = index[tr, tc]
                        if k >= 0:
                            m = lut[k, r - tr * T, c - tc * T]
                            if m >= 0:
                                misses[m] += 1
                if at_end:
                    break
                r, c, err = line_step(r, c, err, dr, dc, sr, sc)


def walls(
    world: list[Array],
    sensors: Array,
    hits: list[NDArray[np.bool_]],
    origin: Array,
    res: float,
    T: int,
    min_hits: int,
) -> tuple[NDArray[np.int64], NDArray[np.int64], Array]:
    """The occupied cells of the grid cast from the scans (beam ends ``world[i]`` in the
    world, from ``sensors[i]``): rows, columns and the mean of the returns in each, for the
    cells at least ``min_hits`` returns fell in whose log-odds (as
    :func:`evoslam.online.submap.occupied`) is positive."""
    # every scan's ends in cell units, once (not a list of them and its concatenation:
    # with the temporaries below, this pass set the final passes' peak memory)
    for w, h in zip(world, hits, strict=True):  # a mask of each scan's returns
        if len(h) != len(w) or h.dtype != np.bool_:
            raise ValueError(f"a scan of {len(w)} ends needs a mask of as many bools")
    cells = (np.concatenate(world) - origin) / res
    hit = np.concatenate(hits)
    ret = cells[hit]
    if len(ret) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2))
    col = np.floor(ret[:, 0]).astype(np.int64)
    row = np.floor(ret[:, 1]).astype(np.int64)
    width = int(col.max()) + 1
    flat = row * width + col
    del col, row
    uniq, inv, n = np.unique(flat, return_inverse=True, return_counts=True)
    del flat
    mean = np.stack(
        [np.bincount(inv, ret[:, 0]) / n, np.bincount(inv, ret[:, 1]) / n], axis=1
    )  # cell units
    del inv, ret
    keep = n >= min_hits
    uniq, n, mean = uniq[keep], n[keep], mean[keep]
    rows, cols = np.divmod(uniq, width)
    # a lookup of the candidate cells, tiled: only tiles holding one are allocated
    tr, tc = rows // T, cols // T
    R, C = int(rows.max(initial=0)) // T + 1, int(cols.max(initial=0)) // T + 1
    tid, slot = np.unique(tr * C + tc, return_inverse=True)
    check_grid((len(tid), T, T), "the final field's wall lookup", 4)
    index = np.full((R, C), -1, np.int32)
    index.flat[tid] = np.arange(len(tid), dtype=np.int32)
    lut = np.full((len(tid), T, T), -1, np.int32)
    lut[slot, rows - tr * T, cols - tc * T] = np.arange(len(uniq), dtype=np.int32)
    starts = np.concatenate([[0], np.cumsum([len(w) for w in world])]).astype(np.int64)
    misses = np.zeros(len(uniq), np.int64)
    _count_misses(
        index,
        lut,
        T,
        np.ascontiguousarray((sensors - origin) / res),
        np.ascontiguousarray(cells),
        starts,
        hit,
        misses,
    )
    occ = occupied(n, misses)
    return rows[occ], cols[occ], mean[occ] * res


def tiled_field(
    world: list[Array],
    sensors: Array,
    hits: list[NDArray[np.bool_]],
    res: float,
    min_hits: int = 2,
    centroids: bool = False,
    cap: float = CAP,
) -> TiledField:
    """The distance field [m] to the occupied cells of the grid cast from the scans (beam
    ends ``world[i]`` in the world, from ``sensors[i]``) that at least ``min_hits`` returns
    fell in; ``centroids``: to the mean of the returns in the nearest such cell instead of
    its centre. Exact up to ``cap``, ``cap`` beyond."""
    T = tile_cells(res, cap)
    # no wall within the cap of the grid's edge (the least of every end and sensor, taken
    # without a copy of them all)
    low = np.min([a.min(axis=0) for a in (*world, sensors) if len(a)], axis=0)
    origin = low - max(1.0, cap)
    rows, cols, mean = walls(world, sensors, hits, origin, res, T, min_hits)
    if len(rows) == 0:
        return TiledField(
            np.zeros((0, T, T), np.float32), np.full((1, 1), -1, np.int32), origin, res, cap
        )
    rim = _rim(res, cap)
    R, C = int(rows.max()) // T + 2, int(cols.max()) // T + 2  # a rim of tiles beyond the walls
    by_tile = (rows // T) * C + cols // T
    order = np.argsort(by_tile, kind="stable")
    bounds = np.searchsorted(by_tile[order], np.arange(R * C + 1))
    has = np.zeros((R, C), bool)
    has.flat[np.unique(by_tile)] = True
    near = ndimage.binary_dilation(has, np.ones((3, 3), bool))  # tiles a wall is near
    check_grid((int(near.sum()), T, T), "the final field", 4)
    index = np.full((R, C), -1, np.int32)
    kept: list[NDArray[np.float32]] = []
    W = T + 2 * rim
    for tr, tc in zip(*np.nonzero(near), strict=True):
        got = [
            order[bounds[q] : bounds[q + 1]]
            for q in (
                a * C + b
                for a in range(max(tr - 1, 0), min(tr + 2, R))
                for b in range(max(tc - 1, 0), min(tc + 2, C))
            )
        ]
        sel = np.concatenate(got)
        r, c = rows[sel] - (tr * T - rim), cols[sel] - (tc * T - rim)
        ok = (r >= 0) & (r < W) & (c >= 0) & (c < W)
        if not ok.any():
            continue
        r, c, m = r[ok], c[ok], mean[sel][ok]
        free = np.ones((W, W), bool)
        free[r, c] = False
        if not centroids:
            d = ndimage.distance_transform_edt(free)[rim : rim + T, rim : rim + T] * res
        else:
            ir, ic = ndimage.distance_transform_edt(
                free, return_distances=False, return_indices=True
            )
            ir, ic = ir[rim : rim + T, rim : rim + T], ic[rim : rim + T, rim : rim + T]
            mx = np.zeros((W, W))
            my = np.zeros((W, W))
            mx[r, c] = m[:, 0] - (tc * T - rim) * res  # the returns' mean, window frame
            my[r, c] = m[:, 1] - (tr * T - rim) * res
            gx = (np.arange(T) + rim + 0.5) * res
            gy = (np.arange(T) + rim + 0.5) * res
            d = np.hypot(gx[None, :] - mx[ir, ic], gy[:, None] - my[ir, ic])
        d = np.minimum(d, cap).astype(np.float32)
        if (d < cap).any():
            index[tr, tc] = len(kept)
            kept.append(d)
    tiles = np.stack(kept) if kept else np.zeros((0, T, T), np.float32)
    return TiledField(tiles, index, origin, res, cap)
