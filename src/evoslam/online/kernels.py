"""Numba kernels of the online pipeline: distance splatting, batched scoring, Gauss–Newton.

A field here is a truncated distance field: per cell the distance [m] from its
centre to the nearest wall point, capped. It grows incrementally by splatting
each point with a running minimum, so a submap's field never needs a distance
transform while it grows. Scores use the likelihood exp(−d²/2σ²); the local
refinement minimises mean d²/2σ² (its second-order twin, quadratic where the
likelihood is quartic) with a Huber weight, plus the motion prior.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numba
import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from evoslam.online.submap import Field

Array = NDArray[np.float64]


@numba.njit(cache=True, nogil=True)
def splat(field, cells, res, radius):
    """field[r, c] = min(field, distance [m]) around each point (K, 2) in cell units (x, y)."""
    rows, cols = field.shape
    res2 = res * res
    for k in range(cells.shape[0]):
        px = cells[k, 0]
        py = cells[k, 1]
        c0 = math.floor(px) - radius
        r0 = math.floor(py) - radius
        for r in range(max(r0, 0), min(r0 + 2 * radius + 1, rows)):
            dy = r + 0.5 - py
            dy2 = dy * dy
            for c in range(max(c0, 0), min(c0 + 2 * radius + 1, cols)):
                dx = c + 0.5 - px
                d2 = dx * dx + dy2
                f = field[r, c]
                if d2 * res2 < f * f:  # the square root only where the field changes
                    v = math.sqrt(d2) * res
                    if v < f:
                        field[r, c] = v


# exp(−u²/2) tabulated for u in [0, LUT_TOP] (beyond it the likelihood is below 2e-8 and
# counts as 0), read with linear interpolation (error at most 1.1e-6): the scoring kernel's
# exp was half its time
LUT_TOP = 6.0
LUT_N = 2048
_LUT = np.exp(-0.5 * (np.arange(LUT_N + 2) * (LUT_TOP / LUT_N)) ** 2)


@numba.njit(cache=True, nogil=True, inline="always")
def likelihood_at(field, ri, ci, scale):
    """exp(−d²/2σ²) of cell (ri, ci), interpolated in the table; ``scale`` = LUT_N / (LUT_TOP
    σ) turns the cell's distance [m] into a table index (0 beyond the table)."""
    t = field[ri, ci] * scale
    if t < LUT_N:
        k = int(t)
        return _LUT[k] + (t - k) * (_LUT[k + 1] - _LUT[k])
    return 0.0


@numba.njit(cache=True, nogil=True)
def score_poses(field, origin, res, sigma, poses, points):
    """Mean likelihood exp(−d²/2σ²) (nearest cell, 0 outside) of ``points`` (B, 2) at each
    pose (P, 3). Serial: one call is a few thousand points, too little to pay for a
    parallel region's join (see :mod:`evoslam.parallel`)."""
    rows, cols = field.shape
    scale = LUT_N / (LUT_TOP * sigma)  # distance [m] to table index
    inv_res = 1.0 / res
    P = poses.shape[0]
    B = points.shape[0]
    out = np.zeros(P)
    for p in range(P):
        c = math.cos(poses[p, 2])
        s = math.sin(poses[p, 2])
        ox = (poses[p, 0] - origin[0]) * inv_res
        oy = (poses[p, 1] - origin[1]) * inv_res
        acc = 0.0
        for b in range(B):
            x = (c * points[b, 0] - s * points[b, 1]) * inv_res + ox
            y = (s * points[b, 0] + c * points[b, 1]) * inv_res + oy
            ci = math.floor(x)
            ri = math.floor(y)
            if 0 <= ri < rows and 0 <= ci < cols:
                acc += likelihood_at(field, ri, ci, scale)
        out[p] = acc / max(B, 1)
    return out


@numba.njit(cache=True, nogil=True)
def score_offsets(field, origin, res, sigma, centre, genes, points, prior, w_xy, w_th):
    """Poses ``centre`` + ``genes`` (P, 3) and their score: mean likelihood
    (:func:`score_poses`) minus the motion prior w_xy·|xy − prior_xy|² + w_θ·(θ − prior_θ)²
    (heading difference wrapped) — one call per generation of the pose search."""
    poses = np.empty_like(genes)
    for p in range(genes.shape[0]):
        for a in range(3):
            poses[p, a] = centre[a] + genes[p, a]
    out = score_poses(field, origin, res, sigma, poses, points)
    if w_xy != 0.0 or w_th != 0.0:
        for p in range(genes.shape[0]):
            d0 = poses[p, 0] - prior[0]
            d1 = poses[p, 1] - prior[1]
            d2 = poses[p, 2] - prior[2]
            d2 = math.atan2(math.sin(d2), math.cos(d2))
            out[p] -= w_xy * (d0 * d0 + d1 * d1) + w_th * d2 * d2
    return poses, out


@numba.njit(cache=True, nogil=True)
def count_in(mask, origin, res, pose, points):
    """How many of ``points`` (B, 2) placed at ``pose`` fall in True cells of ``mask``."""
    rows, cols = mask.shape
    c = math.cos(pose[2])
    s = math.sin(pose[2])
    n = 0
    for b in range(points.shape[0]):
        x = c * points[b, 0] - s * points[b, 1] + pose[0]
        y = s * points[b, 0] + c * points[b, 1] + pose[1]
        ci = math.floor((x - origin[0]) / res)
        ri = math.floor((y - origin[1]) / res)
        if 0 <= ri < rows and 0 <= ci < cols and mask[ri, ci]:
            n += 1
    return n


@numba.njit(cache=True, nogil=True)
def normal_equations(field, origin, res, sigma, pose, points, prior, w_xy, w_th):
    """Cost, gradient (3,) and Gauss–Newton Hessian (3, 3) of
    mean ρ(d)/2σ² + w_xy·|xy − prior_xy|² + w_th·(θ − prior_θ)², d bilinear in the field,
    ρ Huber with knee σ (points off the field's support count as a constant)."""
    rows, cols = field.shape
    c = math.cos(pose[2])
    s = math.sin(pose[2])
    H = np.zeros((3, 3))
    g = np.zeros(3)
    cost = 0.0
    B = points.shape[0]
    inv_b = 1.0 / (max(B, 1) * sigma * sigma)
    J = np.zeros(3)
    for b in range(B):
        px = points[b, 0]
        py = points[b, 1]
        x = c * px - s * py + pose[0]
        y = s * px + c * py + pose[1]
        u = (x - origin[0]) / res - 0.5  # continuous index of cell centres
        v = (y - origin[1]) / res - 0.5
        i = math.floor(u)
        j = math.floor(v)
        if i < 0 or j < 0 or i + 1 >= cols or j + 1 >= rows:
            cost += 4.5 * sigma * sigma * inv_b
            continue
        fu = u - i
        fv = v - j
        f00 = field[j, i]
        f10 = field[j, i + 1]
        f01 = field[j + 1, i]
        f11 = field[j + 1, i + 1]
        f = f00 * (1 - fu) * (1 - fv) + f10 * fu * (1 - fv) + f01 * (1 - fu) * fv + f11 * fu * fv
        dfx = ((f10 - f00) * (1 - fv) + (f11 - f01) * fv) / res
        dfy = ((f01 - f00) * (1 - fu) + (f11 - f10) * fu) / res
        e = f
        w = 1.0 if e <= sigma else sigma / e  # Huber
        J[0] = dfx
        J[1] = dfy
        J[2] = dfx * (-s * px - c * py) + dfy * (c * px - s * py)
        cost += (0.5 * e * e if e <= sigma else sigma * (e - 0.5 * sigma)) * inv_b
        for a in range(3):
            g[a] += w * J[a] * e * inv_b
            for k in range(3):
                H[a, k] += w * J[a] * J[k] * inv_b
    d0 = pose[0] - prior[0]
    d1 = pose[1] - prior[1]
    d2 = pose[2] - prior[2]
    d2 = math.atan2(math.sin(d2), math.cos(d2))
    cost += w_xy * (d0 * d0 + d1 * d1) + w_th * d2 * d2
    g[0] += 2 * w_xy * d0
    g[1] += 2 * w_xy * d1
    g[2] += 2 * w_th * d2
    H[0, 0] += 2 * w_xy
    H[1, 1] += 2 * w_xy
    H[2, 2] += 2 * w_th
    return cost, g, H


@numba.njit(cache=True, nogil=True)
def _lm(field, origin, res, sigma, pose, points, prior, w_xy, w_th, iterations):
    """The loop of :func:`gauss_newton`, compiled (no Python overhead per iteration)."""
    pose = pose.copy()
    cost, g, H = normal_equations(field, origin, res, sigma, pose, points, prior, w_xy, w_th)
    lam = 1e-3
    for _ in range(iterations):
        A = H + lam * np.diag(np.diag(H) + 1e-9)
        if abs(np.linalg.det(A)) < 1e-300:
            break
        step = np.linalg.solve(A, -g)
        cand = pose + step
        c2, g2, H2 = normal_equations(field, origin, res, sigma, cand, points, prior, w_xy, w_th)
        if c2 < cost:
            pose, cost, g, H = cand, c2, g2, H2
            lam *= 0.3
            if np.abs(step[:2]).max() < 1e-4 and abs(step[2]) < 1e-4:
                break
        else:
            lam *= 10.0
    return pose, cost


def gauss_newton(
    field: Field,
    pose: Array,
    points: Array,
    *,
    prior: Array,
    w_xy: float,
    w_th: float,
    iterations: int,
) -> tuple[Array, float]:
    """Levenberg–Marquardt-damped Gauss–Newton on the cost of :func:`normal_equations`, on
    ``field`` (its values, corner, cell size and σ)."""
    out, cost = _lm(
        field.values,
        np.asarray(field.origin, dtype=np.float64),
        float(field.res),
        float(field.sigma),
        np.asarray(pose, dtype=np.float64),
        np.ascontiguousarray(points, np.float64),
        np.asarray(prior, dtype=np.float64),
        float(w_xy),
        float(w_th),
        int(iterations),
    )
    return out, float(cost)


@numba.njit(cache=True, nogil=True)
def jacobians(field, origin, res, sigma, pose, points):
    """Per point (B, 2) at ``pose``: the Jacobian (B, 3) of its distance d(pose) (bilinear
    in the field), d itself, its Huber weight (knee σ), and whether it carries information
    (inside the field, on a slope: beyond the field's truncation it has none). The model of
    :func:`normal_equations`, point by point and without the prior."""
    rows, cols = field.shape
    c = math.cos(pose[2])
    s = math.sin(pose[2])
    B = points.shape[0]
    J = np.zeros((B, 3))
    e = np.zeros(B)
    w = np.zeros(B)
    ok = np.zeros(B, dtype=np.bool_)
    for b in range(B):
        px = points[b, 0]
        py = points[b, 1]
        x = c * px - s * py + pose[0]
        y = s * px + c * py + pose[1]
        u = (x - origin[0]) / res - 0.5
        v = (y - origin[1]) / res - 0.5
        i = math.floor(u)
        j = math.floor(v)
        if i < 0 or j < 0 or i + 1 >= cols or j + 1 >= rows:
            continue
        fu = u - i
        fv = v - j
        f00 = field[j, i]
        f10 = field[j, i + 1]
        f01 = field[j + 1, i]
        f11 = field[j + 1, i + 1]
        d = f00 * (1 - fu) * (1 - fv) + f10 * fu * (1 - fv) + f01 * (1 - fu) * fv + f11 * fu * fv
        dfx = ((f10 - f00) * (1 - fv) + (f11 - f01) * fv) / res
        dfy = ((f01 - f00) * (1 - fu) + (f11 - f10) * fu) / res
        if dfx == 0.0 and dfy == 0.0:
            continue
        J[b, 0] = dfx
        J[b, 1] = dfy
        J[b, 2] = dfx * (-s * px - c * py) + dfy * (c * px - s * py)
        e[b] = d
        w[b] = 1.0 if d <= sigma else sigma / d
        ok[b] = True
    return J, e, w, ok


@numba.njit(cache=True, nogil=True)
def observed(hits, misses, origin, res, pose, points, reach):
    """Which of ``points`` (B, 2) placed at ``pose`` lie within ``reach`` cells of a cell
    that some beam of the grid's scans ended in or crossed (hits + misses > 0; an empty
    ``misses`` array: hits > 0 alone, e.g. a mask of the known cells)."""
    rows, cols = hits.shape
    both = misses.size > 0
    c = math.cos(pose[2])
    s = math.sin(pose[2])
    out = np.zeros(points.shape[0], dtype=np.bool_)
    for b in range(points.shape[0]):
        x = c * points[b, 0] - s * points[b, 1] + pose[0]
        y = s * points[b, 0] + c * points[b, 1] + pose[1]
        ci = math.floor((x - origin[0]) / res)
        ri = math.floor((y - origin[1]) / res)
        for r in range(max(ri - reach, 0), min(ri + reach + 1, rows)):
            for q in range(max(ci - reach, 0), min(ci + reach + 1, cols)):
                if hits[r, q] > 0 or (both and misses[r, q] > 0):
                    out[b] = True
                    break
            if out[b]:
                break
    return out


@numba.njit(cache=True, nogil=True)
def amcl_weights(field, origin, res, sigma, poses, points, z_hit, z_rand):
    """AMCL's likelihood-field weight of ``points`` (B, 2) at each pose (P, 3): 1 + Σ (z_hit ·
    likelihood + z_rand)³, the likelihood as :func:`score_poses` looks it up (none off the
    field) — for localisation on a saved map (:mod:`evoslam.localize.field`)."""
    rows, cols = field.shape
    scale = LUT_N / (LUT_TOP * sigma)
    inv_res = 1.0 / res
    P = poses.shape[0]
    B = points.shape[0]
    out = np.zeros(P)
    for p in range(P):
        c = math.cos(poses[p, 2])
        s = math.sin(poses[p, 2])
        ox = (poses[p, 0] - origin[0]) * inv_res
        oy = (poses[p, 1] - origin[1]) * inv_res
        acc = 0.0
        for b in range(B):
            x = (c * points[b, 0] - s * points[b, 1]) * inv_res + ox
            y = (s * points[b, 0] + c * points[b, 1]) * inv_res + oy
            ci = math.floor(x)
            ri = math.floor(y)
            like = 0.0
            if 0 <= ri < rows and 0 <= ci < cols:
                like = likelihood_at(field, ri, ci, scale)
            pz = z_hit * like + z_rand
            acc += pz * pz * pz
        out[p] = 1.0 + acc
    return out
