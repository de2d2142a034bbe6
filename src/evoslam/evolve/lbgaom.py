"""LBGAOM: the line-based GA (thesis chapter 6, DESIGN §4.5).

The search space is a set of lines instead of pixels: every scan's segments
(:mod:`evoslam.lines`, extracted once) are placed by the candidate path, and the
fitness looks only at them — tens of segments per scan instead of hundreds of
beams and thousands of cells.

Line fitness. A placed segment has an orientation φ ∈ [0, π) and an offset d
of its (infinite) line from the world origin. Each segment's length is splatted
bilinearly over the four nearest (φ, d) bins (3°, 8 cm), so collinear segments
from different scans pile up in the same bins and the score is continuous in
the poses. With L_b the length in bin b and K the number of occupied bins
(line clusters):

    F_lines = (Σ_b L_b² / Σ_i l_i) / F_lines(raw odometry) − λ · K / M

The first term rewards stacking (like Layer 1's hits per cell, for lengths);
the second penalises a map that needs many distinct lines. Bins do not split a
line along its length: binning the position along the line as well let the
search gain fitness by sliding segments along walls into the same bin, which
made the path worse (see docs/decisions.md).

The GA is the path GA with a Gaussian mutation (``--mutation gaussian``) or
HOM's particle-filter mutation (``--mutation hom``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from evoslam import geometry
from evoslam.fitness import FitnessResult
from evoslam.lines import SCAN, X1, X2, Y1, Y2, Lines

Array = NDArray[np.float64]


_GOLDEN = np.int64(-7046029254386353131)  # 0x9E3779B97F4A7C15 as a signed 64-bit integer


@numba.njit(cache=True)
def _one_path(path, seg, a_res, d_res, bits):
    """(Σ L_b², occupied bins) of one path, each segment's length splatted bilinearly over
    the four nearest (orientation, offset) bins.

    ``seg`` rows: scan, midpoint x, y (robot frame), cos φ, sin φ, φ, length.
    """
    size = 1 << bits
    mask = size - 1
    keys = np.full(size, -1, np.int64)
    sums = np.zeros(size)
    m = seg.shape[0]
    used = np.empty(4 * m, np.int64)
    n_used = 0
    n_a = int(np.ceil(np.pi / a_res))
    inv_a, inv_d = 1.0 / a_res, 1.0 / d_res
    big = 1 << 20  # keeps bin coordinates positive so int() truncation is floor()
    last = -1
    c = s = px = py = pt = 0.0
    for i in range(m):
        k = int(seg[i, 0])
        if k != last:
            px, py, pt = path[k, 0], path[k, 1], path[k, 2]
            c, s = np.cos(pt), np.sin(pt)
            last = k
        mx = px + c * seg[i, 1] - s * seg[i, 2]
        my = py + s * seg[i, 1] + c * seg[i, 2]
        ux = c * seg[i, 3] - s * seg[i, 4]  # world direction, by angle addition
        uy = s * seg[i, 3] + c * seg[i, 4]
        phi = seg[i, 5] + pt
        while phi >= np.pi:  # orientation modulo π
            phi -= np.pi
        while phi < 0.0:
            phi += np.pi
        if uy < 0.0 or (uy == 0.0 and ux < 0.0):
            ux, uy = -ux, -uy
        fa = phi * inv_a
        fd = (-uy * mx + ux * my) * inv_d + big
        length = seg[i, 6]
        # bilinear splat over (orientation, offset): Σ L_b² becomes continuous in the pose
        ia, idd = int(fa), int(fd)
        wa, wd = fa - ia, fd - idd
        for da in range(2):
            for dd in range(2):
                w = (wa if da else 1.0 - wa) * (wd if dd else 1.0 - wd)
                key = ((ia + da) % n_a) * 4_194_319 + idd + dd
                h = ((key * _GOLDEN) >> (64 - bits)) & mask  # Fibonacci hashing
                while keys[h] != -1 and keys[h] != key:
                    h = (h + 1) & mask
                if keys[h] == -1:
                    keys[h] = key
                    used[n_used] = h
                    n_used += 1
                sums[h] += w * length
    sq = 0.0
    for j in range(n_used):
        v = sums[used[j]]
        sq += v * v
    return sq, n_used


@numba.njit(cache=True, parallel=True)
def line_stats(paths, seg, a_res, d_res, bits):
    """Per path (P, N, 3): (Σ L_b², occupied bins), averaged over two staggered lattices."""
    P = paths.shape[0]
    out = np.zeros((P, 2))
    for p in numba.prange(P):
        out[p, 0], out[p, 1] = _one_path(paths[p], seg, a_res, d_res, bits)
    return out


@dataclass
class LineFitness:
    """Scores populations of paths (P, N, 3) on the log's extracted lines."""

    lines: Lines
    laser_pose: Array
    reference_path: Array
    angle_res: float = np.radians(3.0)
    offset_res: float = 0.08
    penalty: float = 0.5

    def __post_init__(self) -> None:
        t = self.lines.table
        # segments in the robot frame: midpoint, direction, orientation, length
        p1 = geometry.transform_points(self.laser_pose, t[:, [X1, Y1]])
        p2 = geometry.transform_points(self.laser_pose, t[:, [X2, Y2]])
        d = p2 - p1
        length = np.hypot(d[:, 0], d[:, 1])
        phi = np.arctan2(d[:, 1], d[:, 0])
        mid = 0.5 * (p1 + p2)
        self.seg = np.ascontiguousarray(np.c_[t[:, SCAN], mid, np.cos(phi), np.sin(phi), phi,
                                              length])
        self.total_length = float(length.sum())
        # at most 4 bins per segment: the table never fills beyond half
        self.bits = max(10, int(np.ceil(np.log2(max(len(self.seg), 1) * 8))))
        self.evaluations = 0
        self.f_reference = 1.0
        self.f_reference = float(self(self.reference_path).terms["stacking"][0])
        self.evaluations = 0

    @property
    def primitives(self) -> int:
        """Primitives scored per evaluation (the size of the search space's phenotype)."""
        return len(self.seg)

    def __call__(self, paths: Array) -> FitnessResult:
        paths = np.asarray(paths, dtype=np.float64)
        if paths.ndim == 2:
            paths = paths[None]
        if len(self.seg) == 0:
            z = np.zeros(len(paths))
            self.evaluations += len(paths)
            return FitnessResult(z, {"stacking": z, "clusters": z, "segments": z})
        st = line_stats(np.ascontiguousarray(paths), self.seg, self.angle_res, self.offset_res,
                        self.bits)
        self.evaluations += len(paths)
        stacking = st[:, 0] / max(self.total_length, 1e-12)
        clusters = st[:, 1]
        values = stacking / self.f_reference - self.penalty * clusters / len(self.seg)
        return FitnessResult(values, {"stacking": stacking, "clusters": clusters,
                                      "segments": np.full(len(paths), float(len(self.seg)))})


@dataclass
class GaussianMutation:
    """LBGAOM's mutation: each gene with probability p gets N(0, (sigma · bound)²), clipped."""

    p: float
    sigma: float
    bounds: Array

    def __call__(self, children: Array, parent_rank: Array, score, rng: np.random.Generator):
        mask = rng.random(children.shape) < self.p
        step = rng.normal(size=children.shape) * self.sigma * self.bounds
        return np.clip(children + mask * step, -self.bounds, self.bounds), None, 0
