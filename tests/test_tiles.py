"""The tiled final field: the dense field's values up to its cap, memory by what was seen."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from scipy import ndimage

from evoslam import geometry
from evoslam.grid.raycast import cast_scans
from evoslam.limits import GridSizeError, check_along, tiles_along
from evoslam.online.final import crops, global_field
from evoslam.online.mapper import beam_ends
from evoslam.online.submap import occupied
from evoslam.online.tiles import CAP, tile_bytes
from tests.test_online import loops_world


def dense_field(poses, ends, hits, res, min_hits=2, centroids=False):
    """The field as one dense grid over the whole extent (what the tiles must reproduce)."""
    world = [geometry.transform_points(p, e) for p, e in zip(poses, ends, strict=True)]
    allp = np.concatenate([*world, poses[:, :2]])
    origin = allp.min(axis=0) - 1.0
    shape = tuple(np.ceil((allp.max(axis=0) + 1.0 - origin) / res).astype(int)[::-1])
    h, m = np.zeros(shape, np.int32), np.zeros(shape, np.int32)
    for p, w, k in zip(poses, world, hits, strict=True):
        cast_scans(h, m, ((p[:2] - origin) / res)[None], ((w - origin) / res)[None], k[None])
    occ = occupied(h, m) & (h >= min_hits)
    if not centroids:
        return ndimage.distance_transform_edt(~occ) * res, origin
    ret = np.concatenate([w[k] for w, k in zip(world, hits, strict=True)]) - origin
    flat = (ret[:, 1] // res).astype(int) * shape[1] + (ret[:, 0] // res).astype(int)
    n = np.bincount(flat, minlength=occ.size)
    cx = np.bincount(flat, ret[:, 0], occ.size) / np.maximum(n, 1)
    cy = np.bincount(flat, ret[:, 1], occ.size) / np.maximum(n, 1)
    ir, ic = ndimage.distance_transform_edt(~occ, return_distances=False, return_indices=True)
    near = ir * shape[1] + ic
    gx = (np.arange(shape[1]) + 0.5) * res
    gy = (np.arange(shape[0]) + 0.5) * res
    return np.hypot(gx[None, :] - cx[near], gy[:, None] - cy[near]), origin


def test_tiles_hold_the_dense_field_up_to_the_cap():
    log, truth = loops_world()
    idx = np.arange(0, len(log), 4)
    ends, hits = zip(*(beam_ends(log, int(i), 0.1, 30.0) for i in idx), strict=True)
    poses = truth[idx] + [0.02, -0.01, 0.003]  # off the truth: walls seen twice, blurred
    for centroids in (False, True):
        dense, origin = dense_field(poses, ends, hits, 0.05, centroids=centroids)
        tiled = global_field(poses, list(ends), list(hits), 0.05, centroids=centroids)
        assert np.allclose(tiled.origin, origin)
        hi = origin + (np.array(dense.shape[::-1]) - 1) * 0.05
        crop, corner = tiled.crop(origin, hi)
        assert np.allclose(corner, origin) and crop.shape == dense.shape
        assert np.abs(crop - np.minimum(dense, CAP)).max() < 1e-5
        assert (dense < CAP).mean() > 0.2  # the comparison covers walls, not only the cap
        # a crop reaching beyond the tiles (and below the origin) is the cap there
        part, corner = tiled.crop(origin - 3.0, origin + 2.0)
        k = round(3.0 / 0.05)
        assert (part[:k] == CAP).all() and (part[:, :k] == CAP).all()
        assert (
            np.abs(
                part[k:, k:] - np.minimum(dense[: part.shape[0] - k, : part.shape[1] - k], CAP)
            ).max()
            < 1e-5
        )


def test_a_long_corridor_costs_its_length_not_its_box():
    """A 2 km corridor bent into an L: its box is a square kilometre (1.6 GB of distances
    at 5 cm), its walls a few hundred tiles."""
    along = np.arange(0.0, 1000.0, 0.5)
    path = np.concatenate([np.stack([along, 0 * along], 1), np.stack([0 * along + 1000, along], 1)])
    heading = np.concatenate([np.zeros(len(along)), np.full(len(along), np.pi / 2)])
    poses = np.column_stack([path, heading])
    x = np.linspace(-4.0, 4.0, 161)
    wall = np.concatenate([np.stack([x, x * 0 + 1.5], 1), np.stack([x, x * 0 - 1.5], 1)])
    ends = [wall] * len(poses)
    hits = [np.ones(len(wall), bool)] * len(poses)
    tracemalloc.start()
    tiled = global_field(poses, ends, hits, 0.05, centroids=True)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert tiled.nbytes < 60e6 and peak < 300e6  # measured 41 MB kept, 211 MB peak
    mid, _ = tiled.crop([500.0, -3.0], [501.0, 3.0])
    col = mid[:, 10]  # across the corridor: two walls, 3 m apart
    assert col.min() < 0.036 and col.max() == CAP  # a cell centre is at most 3.5 cm off
    low = np.flatnonzero(col < 0.1)
    assert 4 <= len(low) <= 8 and np.ptp(low) * 0.05 > 2.8
    # the crops of a pass follow the path: a few MB each, not the box
    pts = [wall] * len(poses)
    cut = crops(poses, pts, 0.05)
    assert sum(b - a for a, b, _, _ in cut) == len(poses)
    assert max(np.prod((hi - lo) / 0.05) for _, _, lo, hi in cut) <= 4_000_000


def test_the_check_before_work_counts_tiles_along_the_path():
    along = np.arange(0.0, 1000.0, 0.1)
    straight = np.stack([along, 0 * along], 1)
    n = tiles_along(straight, 10.0, 6.4)
    # the band 1000 m × 20 m touches at least its area in tiles; the discs' tiles at most
    # the band widened by two tiles each side
    assert 1000 * 20 / 6.4**2 <= n <= (1000 / 6.4 + 8) * (20 / 6.4 + 6)
    bent = np.concatenate([straight, np.stack([0 * along + 1000, along], 1)])
    assert tiles_along(bent, 10.0, 6.4) < 2.2 * n  # its length, not its box (24 000 tiles)
    # astronomically long: refused before any work, and said so
    huge = np.array([[0.0, 0.0], [1e8, 0.0]])
    with pytest.raises(GridSizeError, match="a path too long to count"):
        check_along(huge, 80.0, 6.4, tile_bytes(0.05), 0.0, "the final field")
    assert tile_bytes(0.05) == 8 * 128**2 and tile_bytes(0.005) == 8 * 256**2  # rim fits
    with pytest.raises(GridSizeError, match=r"tiles of 6.4 m within 80 m .* need"):
        check_along(straight, 80.0, 6.4, 1e12, 0.0, "the final field")
