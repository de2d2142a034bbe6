"""Laser range finder by exact ray casting on the world grid (thesis ``lasserDirection``).

Beam angles follow the CARMEN FLASER convention: beam i of B over a field of
view F points at ``-F/2 + i * (F / (B - 1))`` in the laser frame (B = 1: 0),
so the default 181 beams over 180° are -90°, -89°, ..., 90°. A reader that
computes angles with this formula recovers them exactly.

Ray casting walks the grid cell by cell (Amanatides & Woo 1987, "A fast voxel
traversal algorithm") and returns the exact distance from the beam origin to
the boundary of the first occupied cell it enters; a beam that starts in an
occupied cell reads 0, a beam that reaches ``max_range`` or leaves the grid
first reads exactly ``max_range``. The distance to each crossed boundary is
computed afresh from the cell index, not accumulated, so it is exact to
rounding. Noise: Gaussian with std ``range_sigma`` on hits (clipped to
[0, max_range]); each beam independently drops out with probability
``dropout`` and then reads ``max_range``.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from evoslam.sim.config import SimConfig
from evoslam.sim.world import World

Array = NDArray[np.float64]


def beam_angles(fov: float, n_beams: int) -> Array:
    """Beam angles (B,) in the laser frame: ``-fov/2 + i * fov/(B-1)``."""
    if n_beams == 1:
        return np.zeros(1)
    return -0.5 * fov + np.arange(n_beams, dtype=np.float64) * (fov / (n_beams - 1))


def interlaced_angles(fov: float, n_beams: int, phase: int, interlace: int) -> Array:
    """Beam angles of an interlaced scan: :func:`beam_angles` shifted by ``phase``/``interlace``
    of a step, only those up to +fov/2 (phase 0 gives exactly :func:`beam_angles`)."""
    step = fov / (n_beams - 1)
    a = -0.5 * fov + (phase * step / interlace) + np.arange(n_beams, dtype=np.float64) * step
    return a[a <= 0.5 * fov + 1e-9]


@numba.njit(cache=True)
def _cast(occ, gx, gy, dx, dy, t_max):
    """Grid-unit distance along unit direction (dx, dy) from (gx, gy) to the first hit."""
    rows, cols = occ.shape
    ix = math.floor(gx)
    iy = math.floor(gy)
    if ix < 0 or iy < 0 or ix >= cols or iy >= rows:
        return t_max
    if occ[iy, ix]:
        return 0.0
    sx = 1 if dx > 0.0 else -1
    sy = 1 if dy > 0.0 else -1
    while True:
        # parameter of the next vertical and horizontal cell boundary, from the index
        tx = (ix + (1 if sx > 0 else 0) - gx) / dx if dx != 0.0 else np.inf
        ty = (iy + (1 if sy > 0 else 0) - gy) / dy if dy != 0.0 else np.inf
        if tx < ty:
            t = tx
            ix += sx
        else:
            t = ty
            iy += sy
        if t >= t_max:
            return t_max
        if ix < 0 or iy < 0 or ix >= cols or iy >= rows:
            return t_max
        if occ[iy, ix]:
            return t


@numba.njit(cache=True)
def cast_rays(occ, origin, resolution, poses, angles, max_range):
    """True ranges (N, B) from poses (N, 3) for beam angles (B,) on grid ``occ``.

    ``occ`` is the (rows, cols) boolean grid with row = y, ``origin`` the
    corner of cell (0, 0). No noise.
    """
    n, b = poses.shape[0], angles.shape[0]
    out = np.empty((n, b))
    t_max = max_range / resolution
    for i in range(n):
        gx = (poses[i, 0] - origin[0]) / resolution
        gy = (poses[i, 1] - origin[1]) / resolution
        for j in range(b):
            a = poses[i, 2] + angles[j]
            t = _cast(occ, gx, gy, math.cos(a), math.sin(a), t_max)
            out[i, j] = max_range if t >= t_max else t * resolution
    return out


def true_ranges(world: World, poses: ArrayLike, angles: ArrayLike, max_range: float) -> Array:
    """Noise-free ranges (N, B) in ``world`` from poses (N, 3)."""
    p = np.ascontiguousarray(np.asarray(poses, dtype=np.float64).reshape(-1, 3))
    return cast_rays(
        np.ascontiguousarray(world.occupied),
        world.origin.astype(np.float64),
        float(world.resolution),
        p,
        np.asarray(angles, dtype=np.float64),
        float(max_range),
    )


def lasserDirection(  # noqa: N802 (the thesis' name)
    world: World,
    poses: ArrayLike,
    cfg: SimConfig,
    rng: np.random.Generator,
) -> tuple[Array, Array]:
    """Simulated scans from poses (N, 3): ranges (N, B) at full precision, angles (B,), or
    with ``cfg.interlace`` > 1 angles (N, B), a row per scan, short scans NaN-padded.

    Draws range noise (N, B) then dropouts (N, B) from ``rng`` (padding included, so the
    draws do not depend on the beam layout).
    """
    angles = beam_angles(cfg.fov, cfg.n_beams)
    if cfg.interlace == 1:
        r = true_ranges(world, poses, angles, cfg.max_range)
    else:
        p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        phase = np.arange(len(p)) % cfg.interlace
        rows = [
            interlaced_angles(cfg.fov, cfg.n_beams, k, cfg.interlace) for k in range(cfg.interlace)
        ]
        angles = np.full((len(p), cfg.n_beams), np.nan)
        r = np.full((len(p), cfg.n_beams), np.nan)
        for k, a in enumerate(rows):
            angles[phase == k, : len(a)] = a
            r[phase == k, : len(a)] = true_ranges(world, p[phase == k], a, cfg.max_range)
    noise = rng.standard_normal(r.shape) * cfg.range_sigma
    drop = rng.random(r.shape) < cfg.dropout
    hit = r < cfg.max_range
    r = np.where(hit, np.clip(r + noise, 0.0, cfg.max_range), cfg.max_range)
    r[drop] = cfg.max_range
    if cfg.interlace > 1:
        r[np.isnan(angles)] = np.nan
    return r, angles
