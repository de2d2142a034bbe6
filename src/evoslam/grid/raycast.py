"""Numba kernels that cast whole scans into hit and miss count grids.

Beams are traced cell by cell (Bresenham) from the sensor's cell to the
endpoint's cell; every cell before the endpoint gets a miss, the endpoint a
hit when the beam returned (no-returns end in a miss: free space only).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from evoslam.limits import check_grid

END_NONE, END_HIT, END_MISS = 0, 1, 2


@numba.njit(cache=True, nogil=True, inline="always")
def line_start(r0, c0, r1, c1):
    """The state of a Bresenham walk from cell (r0, c0) to (r1, c1): |Δr|, |Δc|, the steps'
    signs and the error term (:func:`line_step` advances it)."""
    dr = abs(r1 - r0)
    dc = abs(c1 - c0)
    return dr, dc, 1 if r1 > r0 else -1, 1 if c1 > c0 else -1, dc - dr


@numba.njit(cache=True, nogil=True, inline="always")
def line_step(r, c, err, dr, dc, sr, sc):
    """The next cell of the walk, and its error term."""
    e2 = 2 * err
    if e2 > -dr:
        err -= dr
        c += sc
    if e2 < dc:
        err += dc
        r += sr
    return r, c, err


@numba.njit(cache=True, nogil=True)
def _trace(hits, misses, r0, c0, r1, c1, end):
    """Misses on the cells from (r0, c0) up to, not including, (r1, c1); then per ``end``
    nothing, a hit or a miss on (r1, c1). Returns the number of cell updates."""
    rows, cols = hits.shape
    dr, dc, sr, sc, err = line_start(r0, c0, r1, c1)
    r, c = r0, c0
    n = 0
    while not (r == r1 and c == c1):
        if 0 <= r < rows and 0 <= c < cols:
            misses[r, c] += 1
            n += 1
        r, c, err = line_step(r, c, err, dr, dc, sr, sc)
    if end != END_NONE and 0 <= r1 < rows and 0 <= c1 < cols:
        if end == END_HIT:
            hits[r1, c1] += 1
        else:
            misses[r1, c1] += 1
        n += 1
    return n


@numba.njit(cache=True, nogil=True)
def cast_scans(hits, misses, sensors, endpoints, is_hit):
    """Accumulate beams into ``hits``/``misses`` (int32 grids, modified in place).

    ``sensors`` (N, 2) and ``endpoints`` (N, B, 2) are in continuous cell
    coordinates (column, row); ``is_hit`` (N, B) marks returns; beams with a
    NaN endpoint are skipped. Returns the number of cell updates.
    """
    total = 0
    for i in range(endpoints.shape[0]):
        c0 = int(np.floor(sensors[i, 0]))
        r0 = int(np.floor(sensors[i, 1]))
        for j in range(endpoints.shape[1]):
            x = endpoints[i, j, 0]
            y = endpoints[i, j, 1]
            if np.isnan(x) or np.isnan(y):
                continue
            total += _trace(
                hits,
                misses,
                r0,
                c0,
                int(np.floor(y)),
                int(np.floor(x)),
                END_HIT if is_hit[i, j] else END_MISS,
            )
    return total


def empty_counts(
    shape: tuple[int, int], what: str = "map"
) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
    """Hit and miss counts of a grid of ``shape``, once it is known to fit in memory."""
    check_grid(shape, what)
    return np.zeros(shape, dtype=np.int32), np.zeros(shape, dtype=np.int32)
