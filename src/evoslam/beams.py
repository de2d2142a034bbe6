"""Where a laser beam ends: one rule for the map, the fitness, the online submaps and plots.

A return ends at its range. A no-return (a reading at or beyond the log's maximum range,
or a return farther than a ``hit_range`` that is not trusted) still says the space along
it was free, but only so far: it ends at ``free_range``. The end points are
``origin + length · (cos θ, sin θ)`` with θ the frame's heading plus the beam's angle.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
FREE_RANGE = 8.0  # the default of ``free_range`` in the grid and fitness settings [m]


def lengths(r: Array, hit: NDArray[np.bool_], free_range: float, before: float = 0.0) -> Array:
    """How far each beam of ranges ``r`` marks its way: a return to ``before`` short of its
    range (free space stops short of the wall's own cell), a no-return to ``free_range``."""
    return np.where(hit, r - before, np.minimum(r, free_range))


def ends(x: Array | float, y: Array | float, angle: Array, length: Array) -> Array:
    """End points (..., 2) of beams from (``x``, ``y``) at ``angle`` (in the frame of the
    points) of ``length``; the arguments broadcast."""
    return np.stack([x + length * np.cos(angle), y + length * np.sin(angle)], axis=-1)
