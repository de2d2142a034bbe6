"""SE(2) pose arrays: compose, inverse, relative motion, angle wrap, alignment.

Poses are float64 arrays of shape (..., 3) = (x, y, theta); every function
broadcasts over leading dimensions, so a population of paths (P, T, 3) is
handled in one call.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
TWO_PI = 2.0 * np.pi


def _one(p: ArrayLike) -> tuple[float, float, float] | None:
    """A single finite pose as three floats, else None (the array path handles it).

    Per-scan code composes single poses thousands of times a second; as floats these take
    a tenth of numpy's time on 0-d slices, with the same operations in the same order and
    numpy's own cos and sin (which may be SIMD code of its own, not the C library's), so
    the same bits: tests/test_geometry.py checks it."""
    if type(p) is np.ndarray and p.shape == (3,) and p.dtype == np.float64:
        x, y, t = p.tolist()
        if math.isfinite(x) and math.isfinite(y) and math.isfinite(t):
            return x, y, t
    return None


def _cos_sin(t: float) -> tuple[float, float]:
    return float(np.cos(t)), float(np.sin(t))


def _wrap1(a: float) -> float:
    return (a + math.pi) % TWO_PI - math.pi


def wrap(angle: ArrayLike) -> Array:
    """Wrap angles to [-pi, pi)."""
    a = np.asarray(angle, dtype=np.float64)
    return (a + np.pi) % TWO_PI - np.pi


def compose(a: ArrayLike, b: ArrayLike) -> Array:
    """a ⊕ b: pose b expressed in frame a, carried to the world frame."""
    if (p := _one(a)) is not None and (q := _one(b)) is not None:
        c1, s1 = _cos_sin(p[2])
        return np.array(
            [p[0] + c1 * q[0] - s1 * q[1], p[1] + s1 * q[0] + c1 * q[1], _wrap1(p[2] + q[2])]
        )
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap(a[..., 2] + b[..., 2])], axis=-1)


def inverse(p: ArrayLike) -> Array:
    """⊖p such that p ⊕ (⊖p) = identity."""
    if (q := _one(p)) is not None:
        c1, s1 = _cos_sin(q[2])
        return np.array([-c1 * q[0] - s1 * q[1], s1 * q[0] - c1 * q[1], _wrap1(-q[2])])
    p = np.asarray(p, dtype=np.float64)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    x = -c * p[..., 0] - s * p[..., 1]
    y = s * p[..., 0] - c * p[..., 1]
    return np.stack([x, y, wrap(-p[..., 2])], axis=-1)


def relative(a: ArrayLike, b: ArrayLike) -> Array:
    """(⊖a) ⊕ b: the motion from pose a to pose b, in the frame of a."""
    return compose(inverse(a), b)


def increments(path: ArrayLike) -> Array:
    """Relative motions between consecutive poses: (..., T, 3) -> (..., T-1, 3)."""
    path = np.asarray(path, dtype=np.float64)
    return relative(path[..., :-1, :], path[..., 1:, :])


def integrate(start: ArrayLike, steps: ArrayLike) -> Array:
    """Compose relative motions from ``start``: inverse of :func:`increments`.

    ``steps`` is (..., T-1, 3); the result (..., T, 3) starts with ``start``.
    Vectorised: the heading is a cumulative sum, positions follow from it.
    """
    start = np.asarray(start, dtype=np.float64)
    steps = np.asarray(steps, dtype=np.float64)
    lead = np.broadcast_shapes(start.shape[:-1], steps.shape[:-2])
    start = np.broadcast_to(start, (*lead, 3))
    steps = np.broadcast_to(steps, (*lead, *steps.shape[-2:]))
    theta0 = start[..., None, 2]
    # heading of the frame each step is expressed in
    heading = theta0 + np.concatenate(
        [np.zeros((*lead, 1)), np.cumsum(steps[..., :-1, 2], axis=-1)], axis=-1
    )
    c, s = np.cos(heading), np.sin(heading)
    dx = c * steps[..., 0] - s * steps[..., 1]
    dy = s * steps[..., 0] + c * steps[..., 1]
    x = start[..., None, 0] + np.concatenate([np.zeros((*lead, 1)), np.cumsum(dx, -1)], -1)
    y = start[..., None, 1] + np.concatenate([np.zeros((*lead, 1)), np.cumsum(dy, -1)], -1)
    th = theta0 + np.concatenate([np.zeros((*lead, 1)), np.cumsum(steps[..., 2], -1)], -1)
    return np.stack([x, y, wrap(th)], axis=-1)


def transform_points(pose: ArrayLike, points: ArrayLike) -> Array:
    """Carry points (..., N, 2) given in frame ``pose`` (..., 3) to the world frame."""
    pose = np.asarray(pose, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    c = np.cos(pose[..., 2])[..., None]
    s = np.sin(pose[..., 2])[..., None]
    x = pose[..., 0, None] + c * pts[..., 0] - s * pts[..., 1]
    y = pose[..., 1, None] + s * pts[..., 0] + c * pts[..., 1]
    return np.stack([x, y], axis=-1)


def align_se2(source: ArrayLike, target: ArrayLike) -> Array:
    """Rigid SE(2) transform T minimising Σ|T·source_i − target_i|² (Kabsch/Umeyama, no scale).

    ``source`` and ``target`` are matched (N, 2) or (N, 3) arrays (only x, y
    are used). Returns T as a pose (3,); apply it with :func:`compose` to
    poses or :func:`transform_points` to points.
    """
    src = np.asarray(source, dtype=np.float64)[:, :2]
    dst = np.asarray(target, dtype=np.float64)[:, :2]
    if src.shape != dst.shape or src.shape[0] == 0:
        raise ValueError(
            f"align_se2 needs two matched non-empty point sets, got {src.shape}, {dst.shape}"
        )
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    # 2D closed form: angle maximising Σ b·R(θ)a
    sxx = np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])
    sxy = np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    theta = np.arctan2(sxy, sxx)
    c, s = np.cos(theta), np.sin(theta)
    t = mu_d - np.array([c * mu_s[0] - s * mu_s[1], s * mu_s[0] + c * mu_s[1]])
    return np.array([t[0], t[1], wrap(theta)])


def yaw_to_quaternion(theta: ArrayLike) -> Array:
    """Yaw-only unit quaternions (..., 4) = (qx, qy, qz, qw)."""
    th = np.asarray(theta, dtype=np.float64)
    z = np.zeros_like(th)
    return np.stack([z, z, np.sin(th / 2), np.cos(th / 2)], axis=-1)


def quaternion_to_yaw(q: ArrayLike) -> Array:
    """Yaw of quaternions (..., 4) = (qx, qy, qz, qw)."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
