"""Numba kernels that build a whole population's hit/miss grids and reduce them to statistics.

A candidate path places every scan; its beam endpoints are hits and points
along each beam are misses. Materialising P maps of millions of cells would
dominate the cost, so each individual's counts live in a scratch grid only
while its statistics are reduced (parallel over the population):

- ``n_hits``      Σ H(c)                (beam endpoints that fell in the grid)
- ``n_cells``     |{c : H(c) > 0}|      (distinct occupied cells)
- ``contra``      Σ min(H(c), M(c))     (hits contradicted by misses)
- ``n_misses``    Σ M(c)
- ``updates``     cell updates performed (hits + misses, for throughput figures)

Misses come either from ``free`` points (sampled along each beam, fast) or, with
``traverse=True``, from an exact Bresenham traversal of every beam.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from evoslam.grid.raycast import END_NONE, _trace

N_STATS = 5


@numba.njit(cache=True, inline="always")
def _cell(x, y, ax, ay, inv_res, r_off, c_off, rows, cols):
    # global cell index relative to a fixed anchor, so every call partitions space alike
    c = int(np.floor((x - ax) * inv_res)) - c_off
    r = int(np.floor((y - ay) * inv_res)) - r_off
    if r < 0 or r >= rows or c < 0 or c >= cols:
        return -1
    return r * cols + c


@numba.njit(cache=True)
def _one(path, hit_local, free_local, anchor, res, offset, rows, cols, traverse, sensor_local):
    ax, ay = anchor[0], anchor[1]
    r_off, c_off = offset[0], offset[1]
    inv = 1.0 / res
    H = np.zeros(rows * cols, dtype=np.int32)
    M = np.zeros(rows * cols, dtype=np.int32)
    M2 = M.reshape(rows, cols)  # a view, for the shared Bresenham tracer
    n_scans, n_beams = hit_local.shape[0], hit_local.shape[1]
    touched = np.empty(n_scans * n_beams, dtype=np.int64)
    n_touched = 0
    n_hits = 0
    updates = 0
    for i in range(n_scans):
        px, py, pt = path[i, 0], path[i, 1], path[i, 2]
        c, s = np.cos(pt), np.sin(pt)
        sx = px + c * sensor_local[0] - s * sensor_local[1]
        sy = py + s * sensor_local[0] + c * sensor_local[1]
        for j in range(n_beams):
            lx, ly = hit_local[i, j, 0], hit_local[i, j, 1]
            if not np.isnan(lx):
                k = _cell(
                    px + c * lx - s * ly,
                    py + s * lx + c * ly,
                    ax,
                    ay,
                    inv,
                    r_off,
                    c_off,
                    rows,
                    cols,
                )
                if k >= 0:
                    if H[k] == 0:
                        touched[n_touched] = k
                        n_touched += 1
                    H[k] += 1
                    n_hits += 1
                    updates += 1
        if traverse:
            for j in range(free_local.shape[1]):
                lx, ly = free_local[i, j, 0], free_local[i, j, 1]
                if np.isnan(lx):
                    continue
                ex = px + c * lx - s * ly
                ey = py + s * lx + c * ly
                c0 = int(np.floor((sx - ax) * inv)) - c_off
                r0 = int(np.floor((sy - ay) * inv)) - r_off
                c1 = int(np.floor((ex - ax) * inv)) - c_off
                r1 = int(np.floor((ey - ay) * inv)) - r_off
                # every cell from the sensor up to the beam's end cell is a miss
                updates += _trace(M2, M2, r0, c0, r1, c1, END_NONE)
        else:
            for j in range(free_local.shape[1]):
                lx, ly = free_local[i, j, 0], free_local[i, j, 1]
                if np.isnan(lx):
                    continue
                k = _cell(
                    px + c * lx - s * ly,
                    py + s * lx + c * ly,
                    ax,
                    ay,
                    inv,
                    r_off,
                    c_off,
                    rows,
                    cols,
                )
                if k >= 0:
                    M[k] += 1
                    updates += 1
    contra = 0
    for t in range(n_touched):
        k = touched[t]
        contra += min(H[k], M[k])
    return n_hits, n_touched, contra, updates - n_hits, updates


@numba.njit(cache=True, parallel=True)
def population_stats(
    paths, hit_local, free_local, anchor, res, offset, rows, cols, traverse, sensor_local
):
    """Statistics (P, 5) of the grids of ``paths`` (P, N, 3); see the module docstring.

    ``hit_local`` (N, B, 2) are beam endpoints in the robot frame (NaN: no hit);
    ``free_local`` (N, F, 2) free-space points, or with ``traverse`` the ends of
    the free segments of each beam (traced from the sensor). Cells are
    ``floor((x - anchor) / res) - offset`` (row offset first), inside ``rows × cols``.
    """
    P = paths.shape[0]
    out = np.zeros((P, 5), dtype=np.int64)
    for p in numba.prange(P):
        a, b, c, d, e = _one(
            paths[p], hit_local, free_local, anchor, res, offset, rows, cols, traverse, sensor_local
        )
        out[p, 0] = a
        out[p, 1] = b
        out[p, 2] = c
        out[p, 3] = d
        out[p, 4] = e
    return out


def as_stats(out: NDArray[np.int64]) -> dict[str, NDArray[np.int64]]:
    return {
        "n_hits": out[:, 0],
        "n_cells": out[:, 1],
        "contra": out[:, 2],
        "n_misses": out[:, 3],
        "updates": out[:, 4],
    }
