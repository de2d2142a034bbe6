"""Map fitness of candidate paths (Layer 1, Layer 2) and scan-to-map fitness of candidate poses.

Thesis chapter 4. For a candidate path every scan is placed and its beams cast:
endpoints are hits H(c), cells along the beams misses M(c).

- Layer 1: F1 = Σ H / |{c : H(c) > 0}|, the mean hits per occupied cell. A
  consistent path stacks repeated observations of a wall on the same cells.
- Layer 2: F = w1·f1 + w2·f2 with f1 = F1 / F1(raw odometry) and
  f2 = 1 − Σ min(H, M) / Σ H (cells one scan sees occupied and another free).

Every call scores a whole population (P, N, 3) and returns the raw terms too,
so the scale can be compared with the thesis' numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from evoslam import beams, geometry
from evoslam.config import FitnessConfig
from evoslam.grid.counts import as_stats, population_stats
from evoslam.log import Log

Array = NDArray[np.float64]


@dataclass
class FitnessResult:
    """Fitness per individual and the raw terms it was made of (arrays of shape (P,))."""

    values: Array
    terms: dict[str, Array] = field(default_factory=dict)

    def row(self, i: int) -> dict[str, float]:
        return {"fitness": float(self.values[i]), **{k: float(v[i]) for k, v in self.terms.items()}}


def beam_points(log: Log, cfg: FitnessConfig) -> tuple[Array, Array, Array]:
    """Hit endpoints (N, B, 2), free points (N, F, 2) in the robot frame, and the sensor pose.

    Invalid entries (and NaN readings) are NaN. With ``free_samples = 0`` the free points are the
    ends of each beam's free segment (to be traced cell by cell).
    """
    r = log.ranges[:, :: cfg.beam_stride]
    # (B,) shared by every scan, or (N, B) with each scan's own angles (NaN padding)
    ang = log.angles[..., :: cfg.beam_stride]
    hit = (r > 0) & (r < log.max_range)
    if cfg.hit_range is not None:
        hit &= r <= cfg.hit_range
    lp = log.laser_pose
    a = lp[2] + ang  # (B,) or (N, B)
    hits = beams.ends(lp[0], lp[1], a, r)
    hits[~hit] = np.nan
    # sampled free space ends 1.5 cells before a hit so the wall's own cell is not
    # marked free; traced beams stop just before the hit's cell by construction
    before = 0.0 if cfg.free_samples == 0 else 1.5 * cfg.resolution
    free_len = beams.lengths(r, hit, cfg.free_range, before)
    free_len = np.where((r > 0) & (free_len > 0), free_len, np.nan)
    if cfg.free_samples == 0:
        free = beams.ends(lp[0], lp[1], a, free_len)
    else:
        k = np.arange(1, cfg.free_samples + 1) / cfg.free_samples  # (S,)
        d = free_len[..., None] * k  # (N, B, S)
        free = beams.ends(lp[0], lp[1], a[..., None], d)
        free = free.reshape(len(log), -1, 2)
    return np.ascontiguousarray(hits), np.ascontiguousarray(free), lp.copy()


class PathFitness:
    """Scores populations of paths (P, N, 3) of one log; counts every path it scores."""

    def __init__(self, log: Log, cfg: FitnessConfig, reference: Array | None = None):
        self.cfg = cfg
        self.hits, self.free, self.sensor = beam_points(log, cfg)
        pts = np.concatenate([self.hits.reshape(-1, 2), self.free.reshape(-1, 2)])
        self.reach = float(np.nanmax(np.hypot(pts[:, 0], pts[:, 1]))) + cfg.resolution
        self.anchor = np.asarray(log.odom[0, :2], dtype=np.float64).copy()
        self.evaluations = 0
        self.cell_updates = 0
        ref = log.odom if reference is None else reference
        stats = self._stats(ref[None])
        self.f1_reference = float(stats["n_hits"][0] / max(stats["n_cells"][0], 1))
        self.cells_per_path = self.cell_updates  # primitives one evaluation scores
        self.evaluations = 0
        self.cell_updates = 0

    def _stats(self, paths: Array, upto: int | None = None) -> dict[str, NDArray[np.int64]]:
        res = self.cfg.resolution
        n = paths.shape[1] if upto is None else upto
        paths = paths[:, :n]
        lo = np.min(paths[..., :2], axis=(0, 1)) - self.reach
        hi = np.max(paths[..., :2], axis=(0, 1)) + self.reach
        off = np.floor((lo - self.anchor) / res).astype(np.int64)
        size = np.floor((hi - self.anchor) / res).astype(np.int64) - off + 1
        out = population_stats(
            np.ascontiguousarray(paths, dtype=np.float64),
            self.hits[:n],
            self.free[:n],
            self.anchor,
            res,
            np.array([off[1], off[0]]),
            int(size[1]),
            int(size[0]),
            self.cfg.free_samples == 0,
            self.sensor,
        )
        self.evaluations += len(paths)
        self.cell_updates += int(out[:, 4].sum())
        return as_stats(out)

    def __call__(
        self, paths: Array, upto: int | None = None, reference: float | None = None
    ) -> FitnessResult:
        """Score paths (P, N, 3); ``upto`` scores only the first scans (a partial path, for
        sequential filters), with Layer 2's f1 normalised by ``reference`` (default: raw
        odometry's F1 over the whole log)."""
        paths = np.asarray(paths, dtype=np.float64)
        if paths.ndim == 2:
            paths = paths[None]
        s = self._stats(paths, upto)
        n_hits = s["n_hits"].astype(np.float64)
        F1 = n_hits / np.maximum(s["n_cells"], 1)
        terms = {
            "F1": F1,
            "n_hits": n_hits,
            "n_cells": s["n_cells"].astype(np.float64),
            "contradictions": s["contra"].astype(np.float64),
        }
        if self.cfg.layer == 1:
            return FitnessResult(F1, terms)
        f1 = F1 / (self.f1_reference if reference is None else reference)
        f2 = 1.0 - s["contra"] / np.maximum(n_hits, 1.0)
        terms.update(f1=f1, f2=f2)
        return FitnessResult(self.cfg.w1 * f1 + self.cfg.w2 * f2, terms)


class ScanFitness:
    """Scan-to-map fitness of candidate poses (P, 3) of one scan against a likelihood field.

    The mean over the scan's endpoints of exp(−d²/2σ²) (d: distance to the
    nearest occupied cell), minus ``free_penalty`` × the share of endpoints
    that fall in confidently free cells (Layer 2 knowledge).
    """

    def __init__(
        self,
        field: Array,
        free: NDArray[np.bool_],
        resolution: float,
        origin: Array,
        free_penalty: float = 0.5,
    ):
        self.field, self.free = field, free
        self.resolution, self.origin = resolution, np.asarray(origin, dtype=np.float64)
        self.free_penalty = free_penalty
        self.evaluations = 0

    def __call__(self, poses: Array, points: Array) -> FitnessResult:
        """Score ``poses`` (P, 3) of a scan whose endpoints are ``points`` (B, 2), robot frame."""
        poses = np.atleast_2d(np.asarray(poses, dtype=np.float64))
        world = geometry.transform_points(poses[:, None, :], points[None])  # (P, B, 2)
        cell = np.floor((world - self.origin) / self.resolution).astype(np.int64)
        rows, cols = self.field.shape
        inside = (
            (cell[..., 0] >= 0)
            & (cell[..., 0] < cols)
            & (cell[..., 1] >= 0)
            & (cell[..., 1] < rows)
        )
        r = np.clip(cell[..., 1], 0, rows - 1)
        c = np.clip(cell[..., 0], 0, cols - 1)
        like = np.where(inside, self.field[r, c], 0.0).mean(axis=1)
        in_free = np.where(inside, self.free[r, c], False).mean(axis=1)
        self.evaluations += len(poses)
        return FitnessResult(
            like - self.free_penalty * in_free, {"likelihood": like, "in_free": in_free}
        )
