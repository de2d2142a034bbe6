"""A saved map as what localisation scores poses on: the distance field of its occupied
cells, its free cells (where a robot can be), and two batched scores of scan points.

Any map_server map works (evoslam's or another's: trinary PGM + YAML, read by
:func:`evoslam.io.mapfile.read_map`). The field is the online pipeline's kind
(:class:`evoslam.online.submap.Field`: a capped distance [m] per cell, the likelihood
exp(−d²/2σ²) looked up by :func:`evoslam.online.kernels.score_poses`), so the tracker can
use the online matcher on it unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from evoslam.config.localize import FieldConfig
from evoslam.errors import InputError
from evoslam.io.mapfile import FREE, OCCUPIED, MapImage
from evoslam.limits import check_grid
from evoslam.online.kernels import amcl_weights, gauss_newton, score_poses
from evoslam.online.submap import Field

Array = NDArray[np.float64]
MIN_FREE = 4  # free cells: fewer is no map a robot can be localised in
MIN_OCCUPIED = 10  # occupied cells: fewer give a scan nothing to agree with
FIELD_BYTES = 32  # per cell while the field is made (the transform's float64 and indices)


@dataclass
class MapField:
    """The map's field, its free cells and where they are."""

    field: Field
    free: NDArray[np.bool_]  # (rows, cols): cells a robot can stand in
    free_xy: Array  # (F, 2) centres of the free cells
    image: MapImage
    global_sigma: float = 0.25  # σ of the global searches' likelihood
    walls: Array | None = None  # the map's wall directions (:func:`wall_directions`)

    @property
    def res(self) -> float:
        return self.field.res

    @property
    def extent(self) -> tuple[float, float]:
        """Width and height [m] of the map."""
        rows, cols = self.free.shape
        return cols * self.res, rows * self.res

    def uniform(self, n: int, rng: np.random.Generator, headings: Array | None = None) -> Array:
        """``n`` poses uniform over the free space (a free cell, a point in it, a heading:
        uniform, or one of ``headings`` (modulo π, either way round) within 2°)."""
        k = rng.integers(0, len(self.free_xy), n)
        xy = self.free_xy[k] + rng.uniform(-0.5, 0.5, (n, 2)) * self.res
        if headings is None or len(headings) == 0:
            th = rng.uniform(-math.pi, math.pi, n)
        else:
            th = headings[rng.integers(0, len(headings), n)] + math.pi * rng.integers(0, 2, n)
            th = (th + rng.normal(0.0, math.radians(2.0), n) + math.pi) % (2 * math.pi) - math.pi
        return np.column_stack([xy, th])

    def cells(self, xy: Array) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.bool_]]:
        """Row and column of the cell under each point (..., 2), and whether it is on the map."""
        col, row = np.floor((np.asarray(xy) - self.field.origin) / self.res).astype(np.intp).T
        rows, cols = self.free.shape
        return row, col, (row >= 0) & (row < rows) & (col >= 0) & (col < cols)

    def on_free(self, poses: Array) -> NDArray[np.bool_]:
        """Which poses (P, 3) stand on a free cell."""
        row, col, inside = self.cells(poses[:, :2])
        out = np.zeros(len(poses), dtype=bool)
        out[inside] = self.free[row[inside], col[inside]]
        return out

    def mean_likelihood(self, poses: Array, points: Array, sigma: float | None = None) -> Array:
        """HOM's fitness: mean exp(−d²/2σ²) (σ: ``global_sigma`` unless given) of ``points``
        (B, 2, robot frame) at each pose (P, 3), the online matcher's score; 0 where the pose
        is not on a free cell."""
        f = self.field
        s = self.global_sigma if sigma is None else sigma
        out = score_poses(f.values, f.origin, f.res, s, np.ascontiguousarray(poses), points)
        return np.where(self.on_free(poses), out, 0.0)

    def climb(self, pose: Array, points: Array, iterations: int) -> tuple[Array, float]:
        """Gauss–Newton from ``pose`` on the sharp field (σ of the tracker), and the mean
        likelihood there (0 off the free cells)."""
        f = self.field
        out, _ = gauss_newton(
            f, pose, points, prior=pose, w_xy=0.0, w_th=0.0, iterations=iterations
        )
        out[2] = (out[2] + math.pi) % (2 * math.pi) - math.pi
        return out, float(self.mean_likelihood(out[None], points, f.sigma)[0])

    def amcl_weight(
        self, poses: Array, points: Array, z_hit: float, z_rand: float, reach: float
    ) -> Array:
        """AMCL's likelihood-field weight: 1 + Σ pz³, pz = z_hit·exp(−d²/2σ²) + z_rand / R
        (R = ``reach``, the laser's range); 0 where the pose is not on a free cell."""
        f = self.field
        out = amcl_weights(
            f.values, f.origin, f.res, self.global_sigma, np.ascontiguousarray(poses), points,
            z_hit, z_rand / max(reach, 1e-6),
        )  # fmt: skip
        return np.where(self.on_free(poses), out, 0.0)


def map_field(image: MapImage, cfg: FieldConfig, where: str = "map") -> MapField:
    """The :class:`MapField` of ``image``, or an InputError when it is not a map a robot can
    be localised in (too few free or occupied cells, a grid too large)."""
    rows, cols = image.data.shape
    check_grid((rows, cols), f"the field of the map {where}", FIELD_BYTES)
    occupied = image.data == OCCUPIED
    free = image.data == FREE
    if occupied.sum() < MIN_OCCUPIED:
        raise InputError(
            f"{int(occupied.sum())} occupied cells, expected at least {MIN_OCCUPIED}: "
            "a map with walls to agree with",
            where,
        )
    if free.sum() < MIN_FREE:
        raise InputError(
            f"{int(free.sum())} free cells, expected at least {MIN_FREE}: free space for the "
            "robot to be in",
            where,
        )
    # a scan's returns lie on surfaces that face free space: the field is the distance to
    # those (a filled map's solid walls would let points deep inside them score as hits);
    # two cells of reach, as a map's free rays may stop a cell short of the wall
    surface = occupied & ndimage.binary_dilation(free, np.ones((3, 3), bool), iterations=2)
    if surface.sum() < MIN_OCCUPIED:
        raise InputError(
            f"{int(surface.sum())} occupied cells beside free space, expected at least "
            f"{MIN_OCCUPIED}: walls a scan can see",
            where,
        )
    # the exact Euclidean transform, capped: only the surfaces' neighbourhood matters
    d = ndimage.distance_transform_edt(~surface) * image.resolution
    values = np.minimum(d, cfg.cap).astype(np.float32)
    fld = Field(values, np.asarray(image.origin, dtype=np.float64), image.resolution, cfg.sigma)
    return MapField(
        fld, free, image.cell_centers(free), image, cfg.global_sigma, wall_directions(image)
    )


ORIENT_BINS = 180  # 1° bins of a wall's direction, modulo π
MIN_DIRECTIONS = 10  # neighbour pairs a scan needs to tell its walls' directions


def wall_directions(image: MapImage) -> Array:
    """Histogram (``ORIENT_BINS``, modulo π, sums to 1) of the directions of the map's walls:
    the occupancy image's gradients (Sobel on a blurred image), weighted by their strength."""
    occ = ndimage.gaussian_filter((image.data == OCCUPIED).astype(np.float64), 1.0)
    gy = ndimage.sobel(occ, axis=0)
    gx = ndimage.sobel(occ, axis=1)
    mag = np.hypot(gx, gy)
    strong = mag > 0.1 * mag.max() if mag.max() > 0 else mag > 0
    # a wall runs across its gradient
    angle = (np.arctan2(gy[strong], gx[strong]) + math.pi / 2) % math.pi
    return _histogram(angle, mag[strong])


def scan_directions(points: Array, gap: float = 0.3) -> Array | None:
    """The same histogram for a scan's points (in their order): the directions between
    neighbours closer than ``gap`` [m]; None when too few neighbours are that close to
    tell a direction (a sparse or far scan)."""
    d = np.diff(points, axis=0)
    length = np.hypot(d[:, 0], d[:, 1])
    ok = (length > 1e-6) & (length < gap)
    if ok.sum() < MIN_DIRECTIONS:
        return None
    return _histogram(np.arctan2(d[ok, 1], d[ok, 0]) % math.pi, np.ones(int(ok.sum())))


def _histogram(angle: Array, weight: Array) -> Array:
    h = np.bincount(
        np.minimum((angle / math.pi * ORIENT_BINS).astype(np.intp), ORIENT_BINS - 1),
        weights=weight,
        minlength=ORIENT_BINS,
    )
    h = ndimage.gaussian_filter1d(h, 2.0, mode="wrap")
    s = h.sum()
    return h / s if s > 0 else np.full(ORIENT_BINS, 1.0 / ORIENT_BINS)


def heading_candidates(walls: Array, scan: Array | None, n: int) -> Array | None:
    """The ``n`` rotations (rad, modulo π) that best lay the scan's wall directions onto the
    map's: the peaks of the circular cross-correlation of the two histograms. Each stands
    for two headings, θ and θ + π. None when the scan tells no direction, or the
    correlation is flat (no rotation fits better than another)."""
    if scan is None:
        return None
    corr = np.real(np.fft.ifft(np.fft.fft(walls) * np.conj(np.fft.fft(scan))))
    peak = (corr >= np.roll(corr, 1)) & (corr >= np.roll(corr, -1))
    idx = np.flatnonzero(peak)
    if corr.max() - corr.min() <= 1e-3 * max(abs(corr.max()), 1e-12):
        return None
    idx = idx[np.argsort(-corr[idx], kind="stable")][:n]
    return idx * (math.pi / ORIENT_BINS)
