"""Limits checked before work: plausible values in logs, grids that fit in memory.

A grid's size follows from the area a log covers and the resolution, so one
huge reading, a tiny resolution or a huge margin asks for more memory than the
machine has. Every grid is checked when it is allocated (:func:`check_grid`), and
:func:`check_extent` checks the grids a run will build from the log's odometry and
the settings before the run starts, so that the error comes before the work.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import sys
from collections.abc import Callable

import numpy as np
import psutil
from numpy.typing import NDArray

from evoslam.errors import EvoslamError

# what a robot log may hold: beyond these a value is no value of a real robot or laser
MAX_READING = 1000.0  # [m] a range reading beyond this is no reading of a real laser
MAX_COORD = 1e8  # [m] beyond UTM and ECEF coordinates: no pose of a robot log
MAX_ANGLE = 1e4  # [rad] headings may be unwrapped, not astronomical
MAX_TIME = 1e11  # [s] about 3000 years of Unix time

SHARE = 0.5  # a grid may take at most this share of the memory available now
COUNTS = 8  # bytes per cell: hit and miss counts (int32)
RETURN_BYTES = 96  # the final field's arrays per beam of the log while its walls are found
MAX_SAMPLES = 5_000_000  # a path sampled finer than this is too long to count its tiles


def _trimmer() -> Callable[[int], int] | None:
    """glibc's ``int malloc_trim(size_t pad)``, where there is one (not on musl, macOS)."""
    if not sys.platform.startswith("linux"):
        return None
    with contextlib.suppress(OSError, AttributeError):
        trim = ctypes.CDLL(None).malloc_trim
        trim.argtypes = [ctypes.c_size_t]
        trim.restype = ctypes.c_int
        return trim
    return None


_TRIM = _trimmer()


def give_back() -> None:
    """Hand the free pages of the heap back to the system (glibc's ``malloc_trim``; a no-op
    elsewhere). glibc keeps what a run freed — the scans' temporaries, a finished pass's
    arrays — as holes in its heap, resident: on Intel 190 MB of the 470 MB the main
    process held after its run. Called between the run's phases, so that one phase's peak
    does not stand on the last one's leftovers."""
    if _TRIM is not None:
        _TRIM(0)


class GridSizeError(EvoslamError):
    """A grid the machine cannot hold."""


def _gb(n: float) -> str:
    return f"{n / 2**30:.1f} GB"


def check_grid(shape: tuple[float, ...], what: str, bytes_per_cell: int = COUNTS) -> None:
    """Raise :class:`GridSizeError` if a grid of ``shape`` cells would take more than
    ``SHARE`` of the memory available now."""
    need = math.prod(float(s) for s in shape) * bytes_per_cell  # float: may be astronomical
    have = psutil.virtual_memory().available
    if need > SHARE * have:
        dims = " × ".join(f"{s:,.0f}" if s < 1e15 else f"{s:.3g}" for s in map(float, shape))
        raise GridSizeError(
            f"{what}: a grid of {dims} cells needs {_gb(need)}, more than "
            f"{SHARE:.0%} of the memory available ({_gb(have)}); use a coarser "
            "resolution or a smaller margin"
        )


def check_extent(
    xy: NDArray[np.float64],
    reach: float,
    margin: float,
    resolution: float,
    what: str,
    bytes_per_cell: int = COUNTS,
) -> None:
    """Check the grid around positions ``xy`` (K, 2) grown by ``reach`` + ``margin`` [m]
    at ``resolution`` before it is built (see :func:`check_grid`)."""
    pts = xy[np.all(np.isfinite(xy), axis=1)]
    if len(pts) == 0:
        return
    span = pts.max(0) - pts.min(0) + 2 * (reach + margin)
    shape = tuple(float(s) / resolution + 1 for s in span[::-1])
    check_grid(shape, what, bytes_per_cell)


def tiles_along(xy: NDArray[np.float64], reach: float, tile: float) -> int:
    """How many square tiles of ``tile`` metres lie within ``reach`` of the path ``xy``
    (K, 2): all that a tiled grid of what a laser saw along it can hold. The path is
    sampled every half tile; the count is exact for its samples' discs, so the bound."""
    pts = xy[np.all(np.isfinite(xy), axis=1)]
    if len(pts) == 0:
        return 0
    seg = np.diff(pts, axis=0)
    n = np.ceil(np.hypot(seg[:, 0], seg[:, 1]) / (tile / 2)).astype(np.int64)
    if n.sum() > MAX_SAMPLES:
        return -1
    at = np.repeat(np.arange(len(seg)), n)
    frac = (np.arange(len(at)) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n, n)
    samples = np.concatenate([pts[:1], pts[at] + frac[:, None] * seg[at]])
    centres = np.unique(np.floor(samples / tile).astype(np.int64), axis=0)
    r = math.ceil(reach / tile) + 1
    o = np.arange(-r, r + 1)
    off = np.stack(np.meshgrid(o, o), -1).reshape(-1, 2)
    off = off[np.hypot(off[:, 0], off[:, 1]) <= r + 1]
    seen = np.zeros((0, 2), np.int64)
    step = max(1, 4_000_000 // len(off))
    for a in range(0, len(centres), step):
        got = (centres[a : a + step, None, :] + off[None]).reshape(-1, 2)
        seen = np.unique(np.concatenate([seen, got]), axis=0)
    return len(seen)


def check_along(
    xy: NDArray[np.float64],
    reach: float,
    tile: float,
    bytes_per_tile: float,
    fixed: float,
    what: str,
) -> None:
    """Raise :class:`GridSizeError` if a tiled grid of what a laser saw within ``reach`` of
    the path ``xy`` — tiles of ``tile`` metres, ``bytes_per_tile`` each, plus ``fixed``
    bytes — would take more than ``SHARE`` of the memory available now."""
    count = tiles_along(xy, reach, tile)
    have = psutil.virtual_memory().available
    need = count * bytes_per_tile + fixed
    if count < 0 or need > SHARE * have:
        size = "a path too long to count" if count < 0 else f"{count:,} tiles of {tile:g} m"
        raise GridSizeError(
            f"{what}: {size} within {reach:g} m of the odometry's path need "
            f"{'more than ' + _gb(fixed) if count < 0 else _gb(need)}, more than "
            f"{SHARE:.0%} of the memory available ({_gb(have)}); use a coarser "
            "resolution or a shorter max_range"
        )
