"""LBGAOM: the line-based GA (thesis chapter 6).

The search space is a set of lines instead of pixels: every scan's segments
(:mod:`evoslam.lines`, extracted once) are placed by the candidate path, and the
fitness looks only at them — a few segments per scan instead of hundreds of
beams and thousands of cells. Collinear segments of 12 consecutive scans are
merged into one primitive placed by the middle scan's pose (see
:func:`merge_blocks`), which leaves about a sixth of the segments to place.

Line fitness. A placed segment has an orientation φ and an offset d of its
(infinite) line from the start of the path. By default lines are directed: φ ∈ [0, 2π)
with the laser on the segment's left, so the two faces of a thin wall, seen from its two
sides, are two lines (undirected, φ ∈ [0, π), stacking rewarded moving them onto one,
which bent the path by the wall's thickness: docs/results/ch6/). Each segment's length is
spread over the 5 × 5 nearest (φ, d) bins (3°, 8 cm) with a Gaussian kernel
(σ = 0.85 bin), so collinear segments from different scans pile up in the same
bins and the score is continuous in the poses. With L_b the length in bin b and
K the number of occupied bins (in segment footprints of 25 bins):

    F_lines = (Σ_b L_b² / Σ_i l_i) / F_lines(raw odometry) − λ · K / M

The first term rewards stacking (like Layer 1's hits per cell, for lengths);
the second penalises a map that needs many distinct lines. Two properties keep
the optimum at the true path: moving the whole map rigidly changes the score by
about 1 % (a bilinear splat over 2 × 2 bins changed it by up to 60 %: the GA
bent paths to put walls on bin centres), and a line whose orientation wraps
meets itself (directed lines: periodic over 2π; undirected: at π, at the mirrored
offset), so walls along x are not split in two.
Bins do not split a line along its length: binning the position along the line
as well let the search gain fitness by sliding segments along walls into the
same bin, which made the path worse (see docs/decisions.md).

The GA is the path GA with a Gaussian mutation (``--mutation gaussian``) or
HOM's particle-filter mutation (``--mutation hom``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from evoslam import geometry
from evoslam.fitness.grid import FitnessResult
from evoslam.lines import SCAN, X1, X2, Y1, Y2, Lines

Array = NDArray[np.float64]


_TAPS = 5  # each coordinate spreads over its 5 nearest lattice points
_S = 0.85  # Gaussian kernel std in bins: Σ w² then varies by 0.6 % between lattice positions,
# so the score barely depends on where lines sit between bin centres (4 taps: 4 %)
_TABLE = 4096  # the weights are tabulated over a bin in steps of 1/4096 (0.02 mm, 0.0007°)


def _weight_table() -> Array:
    """Normalised Gaussian weights of the 5 taps nearest a coordinate, for each of _TABLE + 1
    positions of the coordinate between two bin centres (row j: fraction j / _TABLE)."""
    frac = np.arange(_TABLE + 1) / _TABLE  # f − round(f) + 0.5 ∈ [0, 1]
    k = np.arange(_TAPS) - _TAPS // 2
    g = np.exp(-0.5 * ((frac[:, None] - 0.5) - k[None, :]) ** 2 / (_S * _S))
    return np.ascontiguousarray(g / g.sum(axis=1, keepdims=True))


_W = _weight_table()


@numba.njit(cache=True, inline="always")
def _taps(f):
    """Lattice index of the first of the 5 taps nearest coordinate ``f`` (bins) and the row
    of their weights in ``_W``: a table lookup instead of five exponentials."""
    c = np.floor(f + 0.5)
    return int(c) - _TAPS // 2, int((f - c + 0.5) * _TABLE + 0.5)


@numba.njit(cache=True)
def _one_path(path, seg, n_a, n_d, origin, grid, touched, directed):
    """(Σ L_b², occupied bins / taps²) of one path; ``grid`` (n_a × n_d, flat) is zero on
    entry and on return.

    ``seg`` rows: scan, midpoint x, y (robot frame), cos φ, sin φ, φ, length. Orientation
    bins span [0, π) exactly; offsets are measured from ``origin`` on a lattice symmetric
    about 0, so a line whose orientation wraps past π lands at the mirrored offset (it is the
    same line with its direction reversed). ``directed``: orientations span [0, 2π) with the
    laser on each segment's left, so the two faces of a thin wall are two lines, and the
    orientation is periodic without mirroring.
    """
    turn = 2.0 * np.pi if directed else np.pi
    c_d = (n_d - 1) // 2
    inv_d = 1.0 / origin[2]
    n_touched = 0
    last = -1
    c = s = px = py = pt = 0.0
    for i in range(seg.shape[0]):
        k = int(seg[i, 0])
        if k != last:
            px, py, pt = path[k, 0] - origin[0], path[k, 1] - origin[1], path[k, 2]
            c, s = np.cos(pt), np.sin(pt)
            last = k
        mx = px + c * seg[i, 1] - s * seg[i, 2]
        my = py + s * seg[i, 1] + c * seg[i, 2]
        ux = c * seg[i, 3] - s * seg[i, 4]  # world direction, by angle addition
        uy = s * seg[i, 3] + c * seg[i, 4]
        # orientation in [0, turn): the direction's angle less whole turns; undirected, an
        # odd number of half turns reverses the direction, so orientation and offset agree
        theta = (seg[i, 5] + pt) / turn
        half = np.floor(theta)
        phi = theta - half  # in units of the turn
        if not directed and half % 2 != 0:
            ux, uy = -ux, -uy
        ia, ra = _taps(phi * n_a)
        idd, rd = _taps((-uy * mx + ux * my) * inv_d + c_d)
        wa = _W[ra]
        wd = _W[rd]
        length = seg[i, 6]
        if ia >= 0 and ia + _TAPS <= n_a and idd >= 0 and idd + _TAPS <= n_d:
            for ta in range(_TAPS):  # the common case: no wrap, no lattice edge
                la = wa[ta] * length
                base = (ia + ta) * n_d + idd
                for td in range(_TAPS):
                    b = base + td
                    old = grid[b]
                    grid[b] = old + la * wd[td]
                    if old == 0.0:
                        touched[n_touched] = b
                        n_touched += grid[b] != 0.0
            continue
        for ta in range(_TAPS):
            a = ia + ta
            mirror = (a < 0 or a >= n_a) and not directed
            a = a % n_a
            la = wa[ta] * length
            for td in range(_TAPS):
                d = idd + td
                if mirror:
                    d = 2 * c_d - d
                if d < 0 or d >= n_d:
                    continue
                b = a * n_d + d
                old = grid[b]
                grid[b] = old + la * wd[td]
                if old == 0.0:
                    touched[n_touched] = b
                    n_touched += grid[b] != 0.0
    sq = 0.0
    for j in range(n_touched):
        v = grid[touched[j]]
        sq += v * v
        grid[touched[j]] = 0.0
    return sq, n_touched / (_TAPS * _TAPS)


@numba.njit(cache=True, parallel=True)
def line_stats(paths, seg, n_a, n_d, origin, threads, directed=False):
    """Per path (P, N, 3): (Σ L_b², occupied bins in segment footprints)."""
    P = paths.shape[0]
    out = np.zeros((P, 2))
    chunks = max(1, min(P, threads))
    grids = np.zeros((chunks, n_a * n_d))  # one flat scratch lattice per chunk of paths
    touched = np.empty((chunks, _TAPS * _TAPS * seg.shape[0]), np.int64)
    for t in numba.prange(chunks):
        for p in range(t, P, chunks):
            out[p, 0], out[p, 1] = _one_path(
                paths[p], seg, n_a, n_d, origin, grids[t], touched[t], directed
            )
    return out


@numba.njit(cache=True)
def _cluster(block, phi, offset, length, tol_a, tol_d, directed=False):
    """Cluster id of each segment: within a block, segments are taken longest first and join
    the first cluster whose line (that of its longest segment) is within ``tol_a`` in
    orientation and ``tol_d`` in offset, else start one. Undirected orientations are in
    [0, π), and a line near π is compared with the one near 0 at the mirrored offset;
    directed ones in [0, 2π), compared across the wrap as they are. ``block`` is sorted."""
    n = len(block)
    out = np.empty(n, np.int64)
    rep_a = np.empty(n)
    rep_d = np.empty(n)
    n_clusters = 0
    i = 0
    while i < n:
        j = i
        while j < n and block[j] == block[i]:
            j += 1
        first = n_clusters
        for k in np.argsort(-length[i:j]) + i:
            hit = -1
            for c in range(first, n_clusters):
                da = phi[k] - rep_a[c]
                off = offset[k]
                if directed:
                    da = (da + np.pi) % (2.0 * np.pi) - np.pi
                elif abs(da) > 0.5 * np.pi:  # across the wrap: the same line, reversed
                    da -= np.copysign(np.pi, da)
                    off = -off
                if abs(da) <= tol_a and abs(off - rep_d[c]) <= tol_d:
                    hit = c
                    break
            if hit < 0:
                rep_a[n_clusters] = phi[k]
                rep_d[n_clusters] = offset[k]
                hit = n_clusters
                n_clusters += 1
            out[k] = hit
        i = j
    return out


def merge_blocks(
    scan: NDArray[np.intp],
    mid: Array,
    phi: Array,
    length: Array,
    odom: Array,
    block: int,
    tol_a: float,
    tol_d: float,
    directed: bool = False,
) -> Array:
    """The fitness's primitives: segments of ``block`` consecutive scans that lie on one line
    (within ``tol_a`` and ``tol_d`` of its longest segment) merged into one (summed length,
    length-weighted midpoint and direction), expressed in the robot frame of the block's
    middle scan and placed by its pose.

    Within a block the scans keep their odometry poses relative to the middle one: a path's
    corrections would move them by a few centimetres (the 4 % distance bound over half a
    block's travel, about 0.7 m for 12 scans on the simulated worlds, is 2.8 cm; heading
    corrections add to it), while the fitness has several times fewer primitives to place.
    The last, shorter block is anchored at the log's last scan. Returns rows scan (the
    anchor), midpoint x, y, cos φ, sin φ, φ, length, sorted by scan.
    """
    keep = length > 0  # a zero-length segment has no direction
    scan, mid, phi, length = scan[keep], mid[keep], phi[keep], length[keep]
    if len(scan) == 0:
        return np.zeros((0, 7))
    if block <= 1:  # every segment on its own
        return np.ascontiguousarray(np.c_[scan, mid, np.cos(phi), np.sin(phi), phi, length])
    anchor = np.minimum((scan // block) * block + block // 2, len(odom) - 1)
    rel = geometry.relative(odom[anchor], odom[scan])  # each scan in its anchor's frame
    mid = geometry.transform_points(rel, mid[:, None, :])[:, 0]
    turn = 2 * np.pi if directed else np.pi
    phi = np.mod(phi + rel[:, 2], turn)  # a line's orientation (direction-free unless directed)
    offset = -np.sin(phi) * mid[:, 0] + np.cos(phi) * mid[:, 1]
    order = np.argsort(anchor, kind="stable")
    anchor, mid, phi, offset, length = (
        anchor[order],
        mid[order],
        phi[order],
        offset[order],
        length[order],
    )
    group = _cluster(anchor, phi, offset, length, tol_a, tol_d, directed)
    n = int(group.max()) + 1
    w = np.bincount(group, weights=length, minlength=n)
    mx = np.bincount(group, weights=length * mid[:, 0], minlength=n) / w
    my = np.bincount(group, weights=length * mid[:, 1], minlength=n) / w
    # mean direction (undirected: of the doubled angle, so orientations near 0 and π agree)
    k = 1 if directed else 2
    c2 = np.bincount(group, weights=length * np.cos(k * phi), minlength=n)
    s2 = np.bincount(group, weights=length * np.sin(k * phi), minlength=n)
    ang = np.arctan2(s2, c2) / k
    block_of = np.empty(n, np.int64)
    block_of[group] = anchor  # every member of a cluster has its block's anchor
    return np.ascontiguousarray(np.c_[block_of, mx, my, np.cos(ang), np.sin(ang), ang, w])


@dataclass
class LineFitness:
    """Scores populations of paths (P, N, 3) on the log's extracted lines."""

    lines: Lines
    laser_pose: Array
    reference_path: Array
    angle_res: float = np.radians(3.0)
    offset_res: float = 0.08
    penalty: float = 0.5
    merge_scans: int = 12
    directed: bool = True  # as LBGAOMConfig's default

    def __post_init__(self) -> None:
        t = self.lines.table
        # segments in the robot frame: midpoint, direction, orientation, length
        p1 = geometry.transform_points(self.laser_pose, t[:, [X1, Y1]])
        p2 = geometry.transform_points(self.laser_pose, t[:, [X2, Y2]])
        d = p2 - p1
        if self.directed:  # the laser on each segment's left: the side the wall was seen from
            lp = np.asarray(self.laser_pose, dtype=np.float64)[:2]
            left = d[:, 0] * (lp[1] - p1[:, 1]) - d[:, 1] * (lp[0] - p1[:, 0]) >= 0
            d = np.where(left[:, None], d, -d)
        length = np.hypot(d[:, 0], d[:, 1])
        phi = np.arctan2(d[:, 1], d[:, 0])
        mid = 0.5 * (p1 + p2)
        self.n_segments = len(t)
        self.seg = merge_blocks(
            t[:, SCAN].astype(np.intp),
            mid,
            phi,
            length,
            np.asarray(self.reference_path, dtype=np.float64),
            self.merge_scans,
            0.5 * self.angle_res,
            0.5 * self.offset_res,
            self.directed,
        )
        self.total_length = float(length.sum())
        # lattice: orientation bins dividing the turn (2π directed, π undirected) exactly;
        # offsets from the reference path's start, symmetric about 0 and wide enough for
        # every segment the reference path places
        self.n_a = max(1, round((2 if self.directed else 1) * np.pi / self.angle_res))
        ref = np.asarray(self.reference_path, dtype=np.float64)
        # a decoded path stays within its arc length (stretched by at most the distance bound,
        # < 10 %) of its start, so no candidate places a line off the lattice
        reach = 1.1 * float(np.hypot(*np.diff(ref[:, :2], axis=0).T).sum()) if len(ref) else 0.0
        if len(self.seg):
            reach += float(np.hypot(self.seg[:, 1], self.seg[:, 2]).max())
        c_d = int(np.ceil((reach + 2.0) / self.offset_res))
        self.n_d = 2 * c_d + 1
        self.origin = (
            np.array([ref[0, 0], ref[0, 1], self.offset_res])
            if len(ref)
            else np.array([0.0, 0.0, self.offset_res])
        )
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
        if paths.shape[1:] != (len(self.reference_path), 3):
            raise ValueError(
                f"paths of shape {paths.shape[1:]}: expected one pose per scan, "
                f"({len(self.reference_path)}, 3)"
            )
        if len(self.seg) == 0:
            z = np.zeros(len(paths))
            self.evaluations += len(paths)
            return FitnessResult(z, {"stacking": z, "clusters": z, "segments": z})
        st = line_stats(
            np.ascontiguousarray(paths),
            self.seg,
            self.n_a,
            self.n_d,
            self.origin,
            numba.get_num_threads(),
            self.directed,
        )
        self.evaluations += len(paths)
        stacking = st[:, 0] / max(self.total_length, 1e-12)
        clusters = st[:, 1]
        values = stacking / self.f_reference - self.penalty * clusters / self.n_segments
        return FitnessResult(
            values,
            {
                "stacking": stacking,
                "clusters": clusters,
                "segments": np.full(len(paths), float(len(self.seg))),
            },
        )
