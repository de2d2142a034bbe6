"""How far a scan match can be trusted: its covariance, degeneracy and disagreement with odometry.

Every front-end match and every loop closure is judged before it is used:

- **Covariance from the match.** The Gauss–Newton information Σ w·JJᵀ of the scan's
  distances at the matched pose (:func:`~evoslam.online.kernels.jacobians`), scaled by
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

import numba
import numpy as np
from numpy.typing import NDArray

from evoslam.geometry import wrap
from evoslam.online.kernels import jacobians, score_poses
from evoslam.online.submap import Field

Array = NDArray[np.float64]

# a match with fewer informative points than this is no match at all
MIN_POINTS = 6
UNKNOWN = np.diag([1e4, 1e4, 1e2])  # the covariance of "no information"
CAP = float(UNKNOWN.max())
FAN = 8  # translation directions the score profile is probed in
_A = np.arange(FAN) * np.pi / FAN
DIRS = np.array([[np.cos(a), np.sin(a), 0.0] for a in _A] + [[0.0, 0.0, 1.0]])
"""The probe directions: eight translations, then the heading."""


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


def assess(
    fld: Field,
    points: Array,
    pose: Array,
    sigma: float,
    kappa: float,
    floor: Array,
    probe: tuple[float, float] = (0.0, 0.0),
    min_drop: float = 0.0,
) -> Quality:
    """The quality of ``points`` (robot frame) matched at ``pose`` on ``fld``; ``floor``
    (3,) the smallest standard deviations a match can claim (m, m, rad).

    ``probe`` (m, rad) > 0: the information is bounded by the score profile at the scale of
    the search, where the Hessian only sees slopes at the optimum — and the ripple of a
    wall's field, the end of what a submap saw of a wall, or a row of grazing returns give
    slopes along a featureless corridor too. The scan is moved by ± the probe along eight
    translation directions and turned by ± the probe; where its mean likelihood falls by a
    share f of its value, the match holds at most the information of
    (f − min_drop) / (1 − min_drop) of its points with full slopes along that direction:
    none below ``min_drop`` (a profile that flat is the ripple of the fields, not a
    feature), all of it for a fall to zero. Compiled in one piece (:func:`_assess`): it
    runs for every match and, in the final pass, for every scan."""
    cov, n = _assess(
        fld.values,
        np.asarray(fld.origin, dtype=np.float64),
        float(fld.res),
        float(fld.sigma),
        np.ascontiguousarray(points, dtype=np.float64),
        np.asarray(pose, dtype=np.float64),
        float(sigma),
        float(kappa),
        np.asarray(floor, dtype=np.float64),
        float(probe[0]),
        float(probe[1]),
        float(min_drop),
    )
    return describe(cov, int(n))


@numba.njit(cache=True, nogil=True)
def _invert(m):
    """:func:`invert`, compiled."""
    vals, vecs = np.linalg.eigh(0.5 * (m + m.T))
    inv = 1.0 / np.maximum(vals, 1.0 / CAP)
    return (vecs * inv) @ vecs.T


@numba.njit(cache=True, nogil=True)
def _assess(
    values, origin, res, fsigma, points, pose, sigma, kappa, floor, probe_xy, probe_th, min_drop
):
    """The covariance of :func:`assess` and the number of informative points. The profile
    widens the covariance along its flattest translation direction, the one across it, and
    the heading, to at least the inverse of the profile's information. Where the directions
    are correlated this leaves more information along them than a cut in information form
    would; that cut was measured and was worse (MIT CSAIL seeds 1-3: 0.0290-0.0299 m against
    0.0287-0.0294 m)."""
    J, e, w, ok = jacobians(values, origin, res, fsigma, pose, points)
    n = 0
    H = np.zeros((3, 3))
    r2 = 0.0
    rr = 0.0
    for b in range(len(ok)):
        if ok[b]:
            n += 1
            r2 += w[b] * e[b] * e[b]
            rr += points[b, 0] ** 2 + points[b, 1] ** 2
            for a in range(3):
                for c in range(3):
                    H[a, c] += w[b] * J[b, a] * J[b, c]
    if n < MIN_POINTS:
        return UNKNOWN.copy(), n
    s2 = max(r2 / max(n - 3, 1), sigma * sigma)
    cov = _invert(H / (kappa * s2)) + np.diag(floor**2)
    if probe_xy <= 0:
        return cov, n
    # the profile: the mean likelihood at ± the probe along each direction, and at the pose
    full = n / (kappa * s2)
    fulls = (full, full, full * rr / n)
    step = DIRS * np.array([probe_xy, probe_xy, probe_th])
    m = DIRS.shape[0]
    probes = np.empty((2 * m + 1, 3))
    probes[:m] = pose + step
    probes[m : 2 * m] = pose - step
    probes[2 * m] = pose
    s = score_poses(values, origin, res, fsigma, probes, points)
    base = max(s[2 * m], 1e-9)
    fall = np.empty(m)
    for k in range(m):
        f = min(max((base - 0.5 * (s[k] + s[m + k])) / base, 0.0), 1.0)
        fall[k] = min(max((f - min_drop) / max(1.0 - min_drop, 1e-9), 0.0), 1.0)
    j = int(np.argmin(fall[:FAN]))
    for t in range(3):
        k = (j, (j + FAN // 2) % FAN, FAN)[t]
        v = DIRS[k]
        var = v @ cov @ v
        least = 1.0 / max(fall[k] * fulls[t], 1.0 / UNKNOWN[0, 0])
        if k == FAN:
            least = min(least, UNKNOWN[2, 2])
        if var < least:
            cov = cov + (least - var) * np.outer(v, v)
    return cov, n


def covariance(
    H: Array, r2: float, n: int, sigma: float, kappa: float, floor: Array
) -> tuple[Array, float]:
    """κ·σ̂²·H⁻¹ + floor² for the information ``H`` = Σ w·JJᵀ of ``n`` residuals whose
    weighted squares sum to ``r2`` (σ̂² = r2 / (n − 3), at least ``sigma``²); and σ̂²."""
    s2 = max(r2 / max(n - 3, 1), sigma * sigma)
    return invert(H / (kappa * s2)) + np.diag(np.asarray(floor, dtype=np.float64) ** 2), s2


def keep_constrained(moved: Array, start: Array, match: Quality, start_cov: Array) -> Array:
    """``moved`` (a match from ``start``, its quality ``match``) fused with ``start`` (its
    covariance ``start_cov``): along what the scan constrains the match, along what it does
    not the start."""
    d = np.array(moved, dtype=np.float64) - start
    d[2] = wrap(d[2])
    return start + start_cov @ np.linalg.solve(start_cov + match.cov, d)


def describe(cov: Array, points: int = 0) -> Quality:
    """A :class:`Quality` of a given covariance."""
    vals, vecs = np.linalg.eigh(cov[:2, :2])
    return Quality(
        cov,
        points,
        float(np.sqrt(max(vals[-1], 0.0))),
        vecs[:, -1],
        float(np.sqrt(max(cov[2, 2], 0.0))),
    )


def invert(m: Array) -> Array:
    """Inverse of a symmetric information or covariance matrix, eigenvalues clamped so that
    a direction without information gets the variance of "no information", not infinity."""
    return _invert(np.ascontiguousarray(m, dtype=np.float64))


def fuse(a: Array, b: Array) -> Array:
    """The covariance of two independent estimates of one pose combined."""
    return invert(invert(a) + invert(b))


def mahalanobis2(delta: Array, cov: Array) -> float:
    """δᵀ Σ⁻¹ δ with the heading difference wrapped."""
    d = np.array(delta, dtype=np.float64)
    d[2] = wrap(d[2])
    return float(d @ np.linalg.solve(cov, d))


def to_local(cov: Array, theta: float) -> Array:
    """A covariance of an additive perturbation of a pose with heading ``theta`` turned into
    its own (right-perturbation) frame."""
    c, s = np.cos(theta), np.sin(theta)
    A = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return A @ cov @ A.T


def free_heading(cov: Array, sigma: float) -> Array:
    """``cov`` with its heading made independent of its translation and ``sigma`` [rad]
    wide: an edge that measures where the pose went, not which way it turned."""
    c = np.array(cov, dtype=np.float64)
    c[2, :2] = 0.0
    c[:2, 2] = 0.0
    c[2, 2] = sigma * sigma
    return c


def odometry_cov(step: Array, noise: tuple[float, float, float, float]) -> Array:
    """The odometry error model's covariance of one step (σ_xy = a + b·travel,
    σ_θ = c + d·|turn|)."""
    a, b, c, d = noise
    s_xy = a + b * float(np.hypot(step[0], step[1]))
    s_th = c + d * abs(float(step[2]))
    return np.diag([s_xy**2, s_xy**2, s_th**2])
