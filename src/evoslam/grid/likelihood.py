"""Likelihood field of an occupancy grid: exp(−d²/2σ²) of the distance to the nearest wall.

The distance transform is scipy's exact Euclidean one (``distance_transform_edt``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from evoslam.config import GridConfig
from evoslam.fitness.grid import ScanFitness
from evoslam.grid.occupancy import OccupancyGrid
from evoslam.io.mapfile import FREE_THRESH, OCCUPIED_THRESH


def likelihood_field(
    occupied: NDArray[np.bool_], resolution: float, sigma: float
) -> NDArray[np.float64]:
    """exp(−d²/2σ²) with d the distance [m] from each cell centre to the nearest occupied cell."""
    if not occupied.any():
        return np.zeros(occupied.shape)
    d = ndimage.distance_transform_edt(~occupied) * resolution
    return np.exp(-0.5 * (d / sigma) ** 2)


def scan_fitness(
    grid: OccupancyGrid, cfg: GridConfig, sigma: float = 0.1, free_penalty: float = 0.5
) -> ScanFitness:
    """The scan-to-map fitness of :mod:`evoslam.fitness.grid` for ``grid``."""
    p = grid.probability(cfg)
    known = grid.known
    field = likelihood_field(known & (p > OCCUPIED_THRESH), grid.resolution, sigma)
    return ScanFitness(field, known & (p < FREE_THRESH), grid.resolution, grid.origin, free_penalty)
