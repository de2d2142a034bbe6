"""The path chromosome "based on path" (thesis chapter 4).

The odometry trace is cut into segments of ``segment_length`` metres of
travel. Each segment has two genes: ``c_d`` scales its travelled distance by
(1 + c_d) and ``c_φ`` adds to its heading change (spread over the segment's
steps in proportion to their travel). Decoding composes the corrected
increments into a path. Genes are laid out segment-major, ``[d0, φ0, d1, φ1, …]``,
so crossover points at even positions keep a segment's genes together.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from evoslam import geometry
from evoslam.config import ChromosomeConfig
from evoslam.errors import InputError

Array = NDArray[np.float64]


@dataclass
class PathChromosome:
    start: Array  # (3,) first odometry pose: every decoded path starts here
    steps: Array  # (N-1, 3) odometry increments, each in the frame of the previous pose
    segment: NDArray[np.intp]  # (N-1,) segment of each step
    share: Array  # (N-1,) share of its segment's heading correction
    bounds: Array  # (G,) = (2S,) symmetric gene bounds

    @property
    def n_segments(self) -> int:
        return len(self.bounds) // 2

    @property
    def n_genes(self) -> int:
        return len(self.bounds)

    @classmethod
    def from_odometry(cls, odom: Array, cfg: ChromosomeConfig, source: str = "") -> PathChromosome:
        """Segment an odometry path; a path too short for two segments is an error."""
        odom = np.asarray(odom, dtype=np.float64)
        if len(odom) < 3:
            raise InputError(
                f"{len(odom)} scans are too few to optimise a path (need ≥ 3)", source or None
            )
        steps = geometry.increments(odom)
        travel = np.hypot(steps[:, 0], steps[:, 1])
        total = float(travel.sum())
        n_seg = int(total // cfg.segment_length)
        if n_seg < 2:
            raise InputError(
                f"the odometry path is {total:.2f} m long: too short for two "
                f"segments of {cfg.segment_length} m (set chromosome.segment_length lower)",
                source or None,
            )
        if n_seg > len(steps):
            raise InputError(
                f"chromosome.segment_length {cfg.segment_length:g} m cuts the "
                f"{total:.2f} m path into {n_seg} segments, more than its "
                f"{len(steps)} odometry steps (set it to at least "
                f"{total / len(steps):.3g} m)",
                source or None,
            )
        before = np.concatenate([[0.0], np.cumsum(travel)[:-1]])
        # the remainder after the last whole segment joins the last segment
        segment = np.minimum((before // cfg.segment_length).astype(np.intp), n_seg - 1)
        seg_travel = np.bincount(segment, weights=travel, minlength=n_seg)
        seg_count = np.bincount(segment, minlength=n_seg)
        share = np.where(
            seg_travel[segment] > 0,
            travel / np.maximum(seg_travel[segment], 1e-12),
            1.0 / seg_count[segment],
        )
        turn = np.bincount(segment, weights=np.abs(steps[:, 2]), minlength=n_seg)
        bounds = np.empty(2 * n_seg)
        bounds[0::2] = cfg.bound_distance
        bounds[1::2] = cfg.bound_heading + cfg.bound_heading_turn * turn
        return cls(odom[0].copy(), steps, segment, share, bounds)

    def decode(self, genes: Array) -> Array:
        """Paths (P, N, 3) of genes (P, G)."""
        genes = np.ascontiguousarray(np.atleast_2d(np.asarray(genes, dtype=np.float64)))
        return _decode(self.start, self.steps, self.segment, self.share, genes)

    def genes_of(self, path: Array) -> Array:
        """Genes (G,) whose decoded path follows ``path`` (N, 3) segment by segment: its travel
        over the odometry's minus 1, its heading change minus the odometry's. Not clipped to
        the bounds; ``genes_of(decode(g)[0]) == g``. For analyses against a true path."""
        steps = geometry.increments(np.asarray(path, dtype=np.float64))
        S = self.n_segments
        travel = np.bincount(self.segment, np.hypot(steps[:, 0], steps[:, 1]), S)
        odo = np.bincount(self.segment, np.hypot(self.steps[:, 0], self.steps[:, 1]), S)
        genes = np.empty(2 * S)
        genes[0::2] = travel / odo - 1.0
        genes[1::2] = np.bincount(self.segment, steps[:, 2], S) - np.bincount(
            self.segment, self.steps[:, 2], S
        )
        return genes


@numba.njit(cache=True, parallel=True)
def _decode(start, steps, segment, share, genes):
    """:func:`geometry.integrate` of the corrected increments, one path per thread: the
    population's paths are decoded in one pass instead of through (P, N) temporaries."""
    P = genes.shape[0]
    n = steps.shape[0]
    out = np.empty((P, n + 1, 3))
    for p in numba.prange(P):
        x, y, th = start[0], start[1], start[2]
        out[p, 0, 0], out[p, 0, 1] = x, y
        out[p, 0, 2] = (th + np.pi) % (2.0 * np.pi) - np.pi
        for i in range(n):
            g = 2 * segment[i]
            scale = 1.0 + genes[p, g]
            c, s = np.cos(th), np.sin(th)
            x += (c * steps[i, 0] - s * steps[i, 1]) * scale
            y += (s * steps[i, 0] + c * steps[i, 1]) * scale
            th += steps[i, 2] + genes[p, g + 1] * share[i]
            out[p, i + 1, 0], out[p, i + 1, 1] = x, y
            out[p, i + 1, 2] = (th + np.pi) % (2.0 * np.pi) - np.pi
    return out
