"""How far a scan match can be trusted: its covariance, degeneracy and disagreement with odometry.

Every front-end match and every loop closure is judged before it is used:

- **Covariance from the match.** The Gauss–Newton information Σ w·JJᵀ of the scan's
  distances at the matched pose (:func:`~evoslam.online.kernels.information`), scaled by
  the residual variance (at least ``sigma²``) and inflated by ``kappa`` (neighbouring
  returns on one wall do not err independently): Σ = κ·σ̂²·(Σ w·JJᵀ)⁻¹, plus a floor.
- **Degeneracy.** The largest standard deviation of the translation and its direction:
  along a corridor or at a dead end one direction is barely constrained, and the
  covariance says so.
- **Disagreement with odometry.** The squared Mahalanobis distance between the match and
  the odometry prediction under both covariances, against a χ² gate.
- **Margin.** The search's best score minus its runner-up's
  (:class:`~evoslam.online.matcher.Found`): a second, distinct pose that explains the
  scan almost as well makes the match ambiguous.

Covariances here are in the frame the pose was matched in (additive x, y, θ);
:func:`to_local` turns one into the local frame of the pose, the frame of GTSAM's
Pose2 between-factor errors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from evoslam.online.kernels import information, score_poses
from evoslam.online.submap import Field

Array = NDArray[np.float64]

# a match with fewer informative points than this is no match at all
MIN_POINTS = 6
UNKNOWN = np.diag([1e4, 1e4, 1e2])  # the covariance of "no information"
FAN = 8  # translation directions the score profile is probed in


@dataclass(frozen=True)
class Quality:
    """What one match is worth (see the module docstring)."""

    cov: Array  # (3, 3) covariance in the matching frame
    points: int  # points that carried information
    sigma_weak: float  # largest translational standard deviation [m]
    weak: Array  # its unit direction in the matching frame
    sigma_theta: float  # heading standard deviation [rad]

    def degenerate(self, limit_xy: float, limit_theta: float) -> bool:
        return self.sigma_weak > limit_xy or self.sigma_theta > limit_theta


def assess(fld: Field, points: Array, pose: Array, sigma: float, kappa: float,
           floor: Array, probe: tuple[float, float] = (0.0, 0.0), min_drop: float = 0.0,
           score_points: Array | None = None) -> Quality:
    """The quality of ``points`` (robot frame) matched at ``pose`` on ``fld``; ``floor``
    (3,) the smallest standard deviations a match can claim (m, m, rad).

    ``probe`` (m, rad) > 0: the score profile decides degeneracy at the scale of the
    search, where the Hessian only sees the slope at the optimum (which the ends of what a
    submap saw of a wall give, along a featureless corridor too). Along each principal
    direction of the covariance (the two of the translation, and the heading) the mean
    likelihood of ``score_points`` (default ``points``) is taken at ± the probe; where it
    falls by less than ``min_drop`` of its value at ``pose``, moving the scan costs nothing
    and the direction gets the variance of no information."""
    H, r2, n = information(fld.values, np.asarray(fld.origin, dtype=np.float64), float(fld.res),
                           float(fld.sigma), np.asarray(pose, dtype=np.float64),
                           np.ascontiguousarray(points, dtype=np.float64))
    if n < MIN_POINTS:
        return describe(UNKNOWN.copy(), n)
    s2 = max(r2 / max(n - 3, 1), sigma * sigma)
    cov = invert(H / (kappa * s2)) + np.diag(np.asarray(floor, dtype=np.float64) ** 2)
    if probe[0] > 0:
        cov = flatten(cov, fld, points if score_points is None else score_points, pose, probe,
                      min_drop)
    return describe(cov, n)


def flatten(cov: Array, fld: Field, points: Array, pose: Array, probe: tuple[float, float],
            min_drop: float) -> Array:
    """``cov`` with "no information" along the directions in which the score profile of
    ``points`` is flat (see :func:`assess`): the flattest of eight translation directions
    (the Hessian's own axes can be tilted by the very slopes the probe distrusts), and the
    heading."""
    angles = np.arange(FAN) * np.pi / FAN
    dirs = [np.array([np.cos(a) * probe[0], np.sin(a) * probe[0], 0.0]) for a in angles]
    dirs.append(np.array([0.0, 0.0, probe[1]]))
    probes = np.array([pose + sign * d for d in dirs for sign in (1.0, -1.0)] + [pose])
    s = score_poses(fld.values, np.asarray(fld.origin, dtype=np.float64), float(fld.res),
                    float(fld.sigma), probes, np.ascontiguousarray(points, dtype=np.float64))
    base = max(float(s[-1]), 1e-9)
    drop = np.array([base - 0.5 * (s[2 * j] + s[2 * j + 1]) for j in range(FAN + 1)]) / base
    out = cov.copy()
    j = int(np.argmin(drop[:FAN]))
    if drop[j] < min_drop:  # no information along that translation direction
        v = np.array([np.cos(angles[j]), np.sin(angles[j]), 0.0])
        out += UNKNOWN[0, 0] * np.outer(v, v)
        if drop[(j + FAN // 2) % FAN] < min_drop:  # nor across it
            out[:2, :2] += UNKNOWN[0, 0] * np.eye(2)
    if drop[FAN] < min_drop:
        out[2, 2] += UNKNOWN[2, 2]
    return out


def describe(cov: Array, points: int = 0) -> Quality:
    """A :class:`Quality` of a given covariance."""
    vals, vecs = np.linalg.eigh(cov[:2, :2])
    return Quality(cov, points, float(np.sqrt(max(vals[-1], 0.0))), vecs[:, -1],
                   float(np.sqrt(max(cov[2, 2], 0.0))))


def invert(m: Array) -> Array:
    """Inverse of a symmetric information or covariance matrix, eigenvalues clamped so that
    a direction without information gets the variance of "no information", not infinity."""
    vals, vecs = np.linalg.eigh(0.5 * (m + m.T))
    cap = float(UNKNOWN.max())
    inv = 1.0 / np.clip(vals, 1.0 / cap, None)
    return (vecs * inv) @ vecs.T


def fuse(a: Array, b: Array) -> Array:
    """The covariance of two independent estimates of one pose combined."""
    return invert(invert(a) + invert(b))


def mahalanobis2(delta: Array, cov: Array) -> float:
    """δᵀ Σ⁻¹ δ with the heading difference wrapped."""
    d = np.array(delta, dtype=np.float64)
    d[2] = np.arctan2(np.sin(d[2]), np.cos(d[2]))
    return float(d @ np.linalg.solve(cov, d))


def to_local(cov: Array, theta: float) -> Array:
    """A covariance of an additive perturbation of a pose with heading ``theta`` turned into
    its own (right-perturbation) frame."""
    c, s = np.cos(theta), np.sin(theta)
    A = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return A @ cov @ A.T


def odometry_cov(step: Array, noise: tuple[float, float, float, float]) -> Array:
    """The odometry error model's covariance of one step (σ_xy = a + b·travel,
    σ_θ = c + d·|turn|)."""
    a, b, c, d = noise
    s_xy = a + b * float(np.hypot(step[0], step[1]))
    s_th = c + d * abs(float(step[2]))
    return np.diag([s_xy**2, s_xy**2, s_th**2])
