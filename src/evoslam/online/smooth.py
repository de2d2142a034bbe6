"""The last step: every scan's pose smoothed with direct scan-to-scan matches of its neighbours.

Matching each scan to one global map places it well in the map, but two scans a
moment apart each land a little off on their own (the map blurs a wall seen from
two passes a few centimetres apart; each scan snaps to its side). Matching the
scans to each other directly does not have that error: point-to-line ICP of
each scan against the previous one (and the one before), along the scan order of
its returns (the nearest return by bearing, then the line through it and its
neighbour: polar correspondences, as in Censi's PL-ICP). Then one pose graph
over all scans: those ICP edges (their covariance from the point-to-line
information, which is large along a corridor's axis on its own) and a prior at
every scan's map-matched pose. Locally the poses follow the scans, globally the
map. ICP starts from the graph's poses, and an edge that disagrees with them beyond
``max_jump`` is left out (a wrong correspondence set).
"""

from __future__ import annotations

import math

import gtsam
import numba
import numpy as np
from numpy.typing import NDArray

from evoslam import geometry, parallel
from evoslam.online.quality import covariance, to_local

Array = NDArray[np.float64]
MIN_CHUNK = 400  # scan pairs a thread takes at least
ICP_SIGMA = 0.01  # an ICP edge's least residual σ [m] ...
ICP_FLOOR = np.array([0.002, 0.002, 0.001])  # ... its least σ (m, m, rad) ...
ICP_JUMP = (0.1, 0.05)  # ... and how far (m, rad) it may move from where it started


@numba.njit(cache=True, nogil=True)
def _correspond(ref, bearings, lp, pose, pts, d_max, gap, window, A, b):
    """Point-to-line residual rows of ``pts`` at ``pose`` against ``ref`` (rows of the
    linear system in A (M, 3), b (M,)); returns how many were found."""
    c = math.cos(pose[2])
    s = math.sin(pose[2])
    n_ref = ref.shape[0]
    m = 0
    for k in range(pts.shape[0]):
        px = pts[k, 0]
        py = pts[k, 1]
        x = c * px - s * py + pose[0]
        y = s * px + c * py + pose[1]
        th = math.atan2(y - lp[1], x - lp[0]) - lp[2]  # wrapped, as the sorted bearings,
        while th > math.pi:  # by whole turns (atan2 of its sine and cosine was a third of
            th -= 2 * math.pi  # the ICP's time)
        while th < -math.pi:
            th += 2 * math.pi
        j0 = np.searchsorted(bearings, th)
        best = -1
        bd = d_max * d_max
        for j in range(max(j0 - window, 0), min(j0 + window + 1, n_ref)):
            dx = ref[j, 0] - x
            dy = ref[j, 1] - y
            d2 = dx * dx + dy * dy
            if d2 < bd:
                bd = d2
                best = j
        if best < 0:
            continue
        # the line through the nearest return and its nearer neighbour on the same surface
        other = -1
        od = gap * gap
        for j in (best - 1, best + 1):
            if 0 <= j < n_ref:
                dx = ref[j, 0] - ref[best, 0]
                dy = ref[j, 1] - ref[best, 1]
                d2 = dx * dx + dy * dy
                if d2 < od and d2 > 1e-12:
                    od = d2
                    other = j
        if other < 0:
            continue
        tx = ref[other, 0] - ref[best, 0]
        ty = ref[other, 1] - ref[best, 1]
        norm = math.sqrt(tx * tx + ty * ty)
        nx = -ty / norm
        ny = tx / norm
        r = nx * (x - ref[best, 0]) + ny * (y - ref[best, 1])
        A[m, 0] = nx
        A[m, 1] = ny
        A[m, 2] = nx * (-s * px - c * py) + ny * (c * px - s * py)
        b[m] = r
        m += 1
    return m


@numba.njit(cache=True, nogil=True)
def pl_icp(ref, bearings, lp, pts, init, iterations, d_max, d_min, gap, window, huber):
    """Pose of ``pts`` (robot frame) in ``ref``'s frame from ``init``: point-to-line ICP
    with polar correspondences, the match distance shrinking from ``d_max`` to ``d_min``.
    Returns the pose, Σ w·JJᵀ (3, 3), Σ w·r² and the number of correspondences."""
    pose = init.copy()
    M = pts.shape[0]
    A = np.zeros((M, 3))
    b = np.zeros(M)
    H = np.zeros((3, 3))
    r2 = 0.0
    m = 0
    for it in range(iterations):
        d = d_max + (d_min - d_max) * it / max(iterations - 1, 1)
        m = _correspond(ref, bearings, lp, pose, pts, d, gap, window, A, b)
        if m < 6:
            return pose, np.zeros((3, 3)), 0.0, m
        H[:, :] = 0.0
        g = np.zeros(3)
        r2 = 0.0
        for k in range(m):
            w = 1.0 if abs(b[k]) <= huber else huber / abs(b[k])
            for p in range(3):
                g[p] += w * A[k, p] * b[k]
                for q in range(3):
                    H[p, q] += w * A[k, p] * A[k, q]
            r2 += w * b[k] * b[k]
        reg = H + 1e-9 * np.eye(3)
        step = -np.linalg.solve(reg, g)
        pose = pose + step
        if abs(step[0]) < 1e-5 and abs(step[1]) < 1e-5 and abs(step[2]) < 1e-5:
            break
    return pose, H, r2, m


def by_bearing(points: Array, lp: Array) -> tuple[Array, Array]:
    """A scan's returns sorted by bearing from the laser, and the bearings."""
    th = geometry.wrap(np.arctan2(points[:, 1] - lp[1], points[:, 0] - lp[0]) - lp[2])
    o = np.argsort(th, kind="stable")
    return np.ascontiguousarray(points[o]), np.ascontiguousarray(th[o])


def icp_edge(
    ref: tuple[Array, Array],
    points: Array,
    lp: Array,
    init: Array,
    kappa: float,
    sigma: float,
    floor: Array,
    max_jump: tuple[float, float],
) -> tuple[Array, Array] | None:
    """Point-to-line ICP of ``points`` against ``ref`` (:func:`by_bearing` of the reference
    scan) from ``init`` (the pose of the scan in the reference's frame): the pose and its
    covariance in the scan's frame, or None when there are too few returns or
    correspondences, or the result moved beyond ``max_jump`` (m, rad) from ``init``."""
    if len(points) < 6 or len(ref[0]) < 6:
        return None
    pose, H, r2, m = pl_icp(
        ref[0], ref[1], lp, np.ascontiguousarray(points), init, 15, 0.3, 0.1, 0.5, 6, 0.03
    )
    if m < 20:
        return None
    d = pose - init
    d[2] = math.remainder(d[2], 2 * math.pi)
    if math.hypot(d[0], d[1]) > max_jump[0] or abs(d[2]) > max_jump[1]:
        return None
    cov, _ = covariance(H, r2, m, sigma, kappa, floor)
    return pose, to_local(cov, float(pose[2]))


def icp_edges(
    poses: Array,
    points: list[Array],
    lp: Array,
    pairs: list[tuple[int, int]],
    kappa: float,
    sigma: float,
    floor: Array,
    max_jump: tuple[float, float],
) -> list[tuple[int, int, Array, Array]]:
    """ICP edges (i, j, pose of j in i's frame, its covariance in j's frame) of the scan
    ``pairs`` (those of one reference scan one after another), from and checked against
    their current ``poses``."""
    lp = np.asarray(lp, dtype=np.float64)
    ij = np.asarray(pairs, dtype=np.intp).reshape(-1, 2)
    inits = geometry.relative(poses[ij[:, 0]], poses[ij[:, 1]])  # all at once: per pair
    # it was a sixth of the time

    def part(lo: int, hi: int) -> list[tuple[int, int, Array, Array]]:
        edges = []
        last, ref = -1, (np.zeros((0, 2)), np.zeros(0))
        for q in range(lo, hi):
            a, b = int(ij[q, 0]), int(ij[q, 1])
            if a != last:
                last, ref = a, by_bearing(points[a], lp)
            e = icp_edge(ref, points[b], lp, inits[q], kappa, sigma, floor, max_jump)
            if e is not None:
                edges.append((a, b, *e))
        return edges

    return [e for chunk in parallel.chunks(part, len(ij), MIN_CHUNK) for e in chunk]


def along(
    start: Array,
    points: list[Array],
    lp: Array,
    index: NDArray[np.intp],
    *,
    gaps: tuple[int, ...] = (1, 2),
    kappa: float = 30.0,
    sigma: float = ICP_SIGMA,
    floor: Array | None = None,
    max_jump: tuple[float, float] = ICP_JUMP,
) -> list[tuple[int, int, Array, Array]]:
    """The smoothing's ICP edges between the scans ``index`` ``gaps`` apart; ``points``:
    each scan's returns in the robot frame. The ICP runs from, and is checked against, the
    relative poses of ``start`` (the poses before the map-matching, smooth along the scans:
    a scan the map-matching displaced does not drag its ICP along; robust priors at the
    poses, so that such a scan's prior would give way, were tried and cost more than they
    gained)."""
    floor = ICP_FLOOR if floor is None else floor
    seq = [
        (int(index[p]), int(index[p + g]))
        for p in range(len(index))
        for g in gaps
        if p + g < len(index)
    ]
    return icp_edges(start, points, lp, seq, kappa, sigma, floor, max_jump)


def smooth(
    poses: Array,
    edges: list[tuple[int, int, Array, Array]],
    index: NDArray[np.intp],
    *,
    prior_sigmas: Array,
) -> Array:
    """``poses`` (N, 3) of every scan with the scans ``index`` smoothed (see the module
    docstring) along the ICP ``edges`` (:func:`along`: made first, so that the scans'
    points can be dropped before the optimisation)."""
    if not edges:
        return poses
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    prior = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(prior_sigmas, dtype=np.float64))
    for i in index:
        p = gtsam.Pose2(*map(float, poses[i]))
        values.insert(int(i), p)
        graph.add(gtsam.PriorFactorPose2(int(i), p, prior))
    for a, b, rel, cov in edges:
        graph.add(
            gtsam.BetweenFactorPose2(
                a, b, gtsam.Pose2(*map(float, rel)), gtsam.noiseModel.Gaussian.Covariance(cov)
            )
        )
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(20)
    res = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    out = poses.copy()
    got = np.asarray(gtsam.utilities.extractPose2(res), dtype=np.float64)  # in key order
    out[np.sort(index)] = got
    return out
