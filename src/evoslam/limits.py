"""Limits checked before work: plausible values in logs, grids that fit in memory.

A grid's size follows from the area a log covers and the resolution, so one
huge reading, a tiny resolution or a huge margin asks for more memory than the
machine has. Every grid is checked when it is allocated (:func:`check_grid`), and
:func:`check_extent` checks the grids a run will build from the log's odometry and
the settings before the run starts, so that the error comes before the work.
"""

from __future__ import annotations

import math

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
# bytes per cell: hit and miss counts (int32); the final field's peak while it is built
# (measured with tracemalloc: 86 with the centroids of the returns, 42 without)
COUNTS = 8
FIELD = 96
FIELD_PLAIN = 48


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
