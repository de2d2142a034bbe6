"""GA operators on gene arrays (P, G), vectorised over the population.

All randomness comes from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def tournament(fitness: Array, n: int, q: int, rng: np.random.Generator) -> NDArray[np.intp]:
    """q-tournament: ``n`` winners, each the fittest of ``q`` individuals drawn with replacement."""
    entrants = rng.integers(0, len(fitness), size=(n, q))
    return entrants[np.arange(n), np.argmax(fitness[entrants], axis=1)]


def crossover(
    a: Array, b: Array, kind: str, p: float, rng: np.random.Generator, unit: int = 2
) -> tuple[Array, Array]:
    """Recombine parent pairs (n, G) into two children each, with probability ``p`` per pair.

    ``one_point``/``two_point`` cut at multiples of ``unit`` genes (whole
    segments); ``uniform`` swaps each gene with probability 1/2. At every
    position the two children hold the two parents' genes.
    """
    n, G = a.shape
    if kind == "uniform":
        swap = rng.random((n, G)) < 0.5
    else:
        units = G // unit
        pos = np.arange(units)
        if kind == "one_point":
            cut = rng.integers(1, max(units, 2), size=(n, 1))
            swap_u = pos[None, :] >= cut
        elif kind == "two_point":
            c = np.sort(rng.integers(1, max(units, 2), size=(n, 2)), axis=1)
            swap_u = (pos[None, :] >= c[:, :1]) & (pos[None, :] < c[:, 1:])
        else:
            raise ValueError(f"unknown crossover {kind!r}")
        swap = np.repeat(swap_u, unit, axis=1)
    swap &= (rng.random(n) < p)[:, None]
    return np.where(swap, b, a), np.where(swap, a, b)


def fixed_mutation(
    genes: Array, p: float, step: Array, bounds: Array, rng: np.random.Generator
) -> tuple[Array, NDArray[np.bool_]]:
    """Each gene with probability ``p`` gets ±``step`` (the thesis' common mutation), clipped.

    Returns the mutated genes and the mask of genes that were chosen.
    """
    mask = rng.random(genes.shape) < p
    sign = np.where(rng.random(genes.shape) < 0.5, -1.0, 1.0)
    out = np.clip(genes + mask * sign * step, -bounds, bounds)
    return out, mask
