"""The final pass: every processed scan re-matched against one map built from the optimised poses.

The pose graph makes the submaps globally consistent but leaves each scan where
its front-end put it inside its (rigid) submap, so errors of the front-end
inside a submap and the seams between submaps stay. After the batch
optimisation one global occupancy grid is cast from all processed scans at
their optimised poses (its occupied cells only: what was seen through later
leaves the map), its distance transform gives one field, and Gauss–Newton
moves every scan (all of its returns, not the thinned set) to that field,
held near its optimised pose by a prior. Repeated ``rounds`` times, each
round's map built from the previous round's poses. The field's distances go to
the mean of the returns in the nearest occupied cell (walls lie between cell
centres). Then the scans the motion filter skipped are matched once against
the map from the final poses (:func:`match_all`), from their interpolated poses.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from evoslam import geometry, parallel
from evoslam.grid.raycast import cast_scans, empty_counts
from evoslam.limits import FIELD, FIELD_PLAIN, check_grid
from evoslam.online.kernels import gauss_newton
from evoslam.online.submap import Field, occupied

Array = NDArray[np.float64]
# a check of one match: (matched pose, start, field, points) -> the pose to keep
Check = Callable[[Array, Array, Field, Array], Array]
MIN_CHUNK = 200  # scans a thread takes at least (a chunk's work must pay for its thread)


def global_field(
    poses: Array,
    ends: list[Array],
    hits: list[NDArray[np.bool_]],
    res: float,
    min_hits: int = 2,
    centroids: bool = False,
) -> tuple[NDArray[np.float32], Array]:
    """Distance field [m] to the occupied cells of the grid cast from all scans at ``poses``
    that at least ``min_hits`` returns fell in (one scan's own stray imprint does not hold
    it in place), and the field's lower-left corner. ``centroids``: distances to the mean
    of the returns in the nearest such cell instead of its centre (walls off the grid)."""
    world = [geometry.transform_points(p, e) for p, e in zip(poses, ends, strict=True)]
    allp = np.concatenate([*world, poses[:, :2]])
    origin = allp.min(axis=0) - 1.0
    shape = tuple((np.ceil((allp.max(axis=0) + 1.0 - origin) / res).astype(int))[::-1])
    check_grid(shape, "the final field", FIELD if centroids else FIELD_PLAIN)
    hit_grid, miss_grid = empty_counts(shape)
    for p, w, h in zip(poses, world, hits, strict=True):
        cast_scans(
            hit_grid, miss_grid, ((p[:2] - origin) / res)[None], ((w - origin) / res)[None], h[None]
        )
    occ = occupied(hit_grid, miss_grid) & (hit_grid >= min_hits)
    if not occ.any():
        return np.full(shape, 1e3, dtype=np.float32), origin
    if not centroids:
        return (ndimage.distance_transform_edt(~occ) * res).astype(np.float32), origin
    # sub-cell walls: the distance to the mean of the returns in the nearest occupied cell
    ret = np.concatenate([w[h] for w, h in zip(world, hits, strict=True)]) - origin
    col = np.clip((ret[:, 0] / res).astype(np.intp), 0, shape[1] - 1)
    row = np.clip((ret[:, 1] / res).astype(np.intp), 0, shape[0] - 1)
    flat = row * shape[1] + col
    n = np.bincount(flat, minlength=occ.size).astype(np.float64)
    cx = np.bincount(flat, ret[:, 0], occ.size) / np.maximum(n, 1)
    cy = np.bincount(flat, ret[:, 1], occ.size) / np.maximum(n, 1)
    empty = n == 0  # an occupied cell no return fell in (cast rounding): its centre
    rr, cc = np.divmod(np.arange(occ.size), shape[1])
    cx[empty] = (cc[empty] + 0.5) * res
    cy[empty] = (rr[empty] + 0.5) * res
    ir, ic = ndimage.distance_transform_edt(~occ, return_distances=False, return_indices=True)
    near = (ir * shape[1] + ic).ravel()
    del ir, ic
    gx = (np.arange(shape[1]) + 0.5) * res
    gy = (np.arange(shape[0]) + 0.5) * res
    dx = gx[None, :] - cx[near].reshape(shape)
    dy = gy[:, None] - cy[near].reshape(shape)
    return np.hypot(dx, dy).astype(np.float32), origin


def rematch(
    poses: Array,
    ends: list[Array],
    hits: list[NDArray[np.bool_]],
    res: float,
    sigma: float,
    w_xy: float,
    w_th: float,
    iterations: int,
    rounds: int,
    extra: Callable[[NDArray[np.float32], Array], None] | None = None,
    centroids: bool = False,
    check: Check | None = None,
) -> Array:
    """Poses of the processed scans after ``rounds`` of map-from-poses, poses-from-map;
    ``extra(field, origin)`` is then called with the map built from the final poses (to
    match other scans against it). ``check``: what of each match to keep (e.g. only its
    motion along what the scan constrains)."""
    poses = np.array(poses, dtype=np.float64)
    pts = [np.ascontiguousarray(e[h]) for e, h in zip(ends, hits, strict=True)]
    for _ in range(rounds):
        fld, origin = global_field(poses, ends, hits, res, centroids=centroids)
        poses = match_all(fld, origin, res, sigma, poses, pts, w_xy, w_th, iterations, check)
    if extra is not None:
        extra(*global_field(poses, ends, hits, res, centroids=centroids))
    return poses


def match_all(
    fld: NDArray[np.float32],
    origin: Array,
    res: float,
    sigma: float,
    guesses: Array,
    points: list[Array],
    w_xy: float,
    w_th: float,
    iterations: int,
    check: Check | None = None,
) -> Array:
    """Gauss–Newton of each scan (points (K, 2), robot frame) to ``fld`` from its guess,
    held near it by the prior; scans with fewer than 3 points keep their guess.
    ``check``: as :func:`rematch`'s. Chunks of scans run in parallel (each scan on its
    own: the result does not depend on how they are cut)."""
    start = np.array(guesses, dtype=np.float64)
    whole = Field(fld, origin, res, sigma)

    def fit(lo: int, hi: int) -> Array:
        out = start[lo:hi].copy()
        for k in range(lo, hi):
            if len(points[k]) >= 3:
                p = start[k]
                moved, _ = gauss_newton(
                    fld, origin, res, sigma, p, points[k], p, w_xy, w_th, iterations
                )
                out[k - lo] = moved if check is None else check(moved, p, whole, points[k])
        return out

    return np.concatenate(parallel.chunks(fit, len(start), MIN_CHUNK)).reshape(-1, 3)
