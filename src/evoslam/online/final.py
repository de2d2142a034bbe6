"""The final pass: every processed scan re-matched against one map built from the optimised poses.

The pose graph makes the submaps globally consistent but leaves each scan where
its front-end put it inside its (rigid) submap, so errors of the front-end
inside a submap and the seams between submaps stay. After the batch
optimisation one global occupancy grid is cast from all processed scans at
their optimised poses (its occupied cells only: what was seen through later
leaves the map), its distance transform gives one field (in tiles, where walls
are: :mod:`evoslam.online.tiles`), and Gauss–Newton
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

from evoslam import geometry, parallel
from evoslam.online.kernels import gauss_newton
from evoslam.online.submap import Field
from evoslam.online.tiles import TiledField, tiled_field

Array = NDArray[np.float64]
# a check of one match: (matched pose, start, field, points) -> the pose to keep
Check = Callable[[Array, Array, Field, Array], Array]
MIN_CHUNK = 200  # scans a worker takes at least (a chunk's work must pay for its process)
GROUP = 50  # scans sharing one crop of the final field at most ...
CROP_CELLS = 4_000_000  # ... and its cells at most (16 MB), unless one scan needs more
PAD = 1.0  # m around a crop's points: more than a re-match moves a scan


def global_field(
    poses: Array,
    ends: list[Array],
    hits: list[NDArray[np.bool_]],
    res: float,
    min_hits: int = 2,
    centroids: bool = False,
) -> TiledField:
    """Distance field [m] to the occupied cells of the grid cast from all scans at ``poses``
    that at least ``min_hits`` returns fell in (one scan's own stray imprint does not hold
    it in place), exact up to :data:`~evoslam.online.tiles.CAP` and held there beyond, in
    tiles (:mod:`evoslam.online.tiles`). ``centroids``: distances to the mean of the returns
    in the nearest such cell instead of its centre (walls off the grid)."""
    world = [geometry.transform_points(p, e) for p, e in zip(poses, ends, strict=True)]
    return tiled_field(world, poses[:, :2], hits, res, min_hits, centroids)


def rematch(
    poses: Array,
    ends: list[Array],
    hits: list[NDArray[np.bool_]],
    *,
    res: float,
    sigma: float,
    w_xy: float,
    w_th: float,
    iterations: int,
    rounds: int,
    extra: Callable[[TiledField], None] | None = None,
    centroids: bool = False,
    check: Check | None = None,
) -> Array:
    """Poses of the processed scans after ``rounds`` of map-from-poses, poses-from-map;
    ``extra(field)`` is then called with the map built from the final poses (to
    match other scans against it). ``check``: what of each match to keep (e.g. only its
    motion along what the scan constrains)."""
    poses = np.array(poses, dtype=np.float64)
    pts = [np.ascontiguousarray(e[h]) for e, h in zip(ends, hits, strict=True)]
    for _ in range(rounds):
        fld = global_field(poses, ends, hits, res, centroids=centroids)
        poses = match_all(fld, sigma, poses, pts, w_xy, w_th, iterations, check)
    if extra is not None:
        extra(global_field(poses, ends, hits, res, centroids=centroids))
    return poses


def match_all(
    fld: TiledField,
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
    ``check``: as :func:`rematch`'s. Consecutive scans share a dense crop of the field
    under their points (:func:`crops`); groups of them run in parallel (each scan on its
    own against the same values: the result does not depend on how they are cut)."""
    start = np.array(guesses, dtype=np.float64)
    cut = crops(start, points, fld.res)
    min_groups = max(1, MIN_CHUNK // GROUP)

    def fit(lo: int, hi: int) -> Array:
        out = start[cut[lo][0] : cut[hi - 1][1]].copy()
        base = cut[lo][0]
        for a, b, box_lo, box_hi in cut[lo:hi]:
            values, origin = fld.crop(box_lo, box_hi)
            whole = Field(values, origin, fld.res, sigma)
            for k in range(a, b):
                if len(points[k]) >= 3:
                    p = start[k]
                    moved, _ = gauss_newton(
                        whole,
                        p,
                        points[k],
                        prior=p,
                        w_xy=w_xy,
                        w_th=w_th,
                        iterations=iterations,
                    )
                    out[k - base] = moved if check is None else check(moved, p, whole, points[k])
        return out

    if not cut:
        return start
    return np.concatenate(parallel.chunks(fit, len(cut), min_groups)).reshape(-1, 3)


def crops(guesses: Array, points: list[Array], res: float) -> list[tuple[int, int, Array, Array]]:
    """Runs of consecutive scans (first, end) that share one dense crop of the final field,
    and the crop's world box: their points at their guesses and :data:`PAD` around — at
    most :data:`GROUP` scans and :data:`CROP_CELLS` cells (unless one scan alone needs
    more). Cut from the scans alone, so the same whatever the number of workers."""
    out: list[tuple[int, int, Array, Array]] = []
    a, lo, hi = 0, None, None
    for k, (p, q) in enumerate(zip(guesses, points, strict=True)):
        w = geometry.transform_points(p, q) if len(q) else p[None, :2]
        klo, khi = np.minimum(w.min(0), p[:2]) - PAD, np.maximum(w.max(0), p[:2]) + PAD
        if lo is not None:
            nlo, nhi = np.minimum(lo, klo), np.maximum(hi, khi)
            if k - a < GROUP and np.prod((nhi - nlo) / res) <= CROP_CELLS:
                lo, hi = nlo, nhi
                continue
            out.append((a, k, lo, hi))
        a, lo, hi = k, klo, khi
    if lo is not None:
        out.append((a, len(guesses), lo, hi))
    return out
