"""The front-end: one processed scan matched against its submap, judged, and its edge's covariance.

The evolutionary search runs around the odometry prediction (motion prior in the
score), Gauss–Newton refines it; then Gauss–Newton once more on the points that
fall where the submap has seen anything (points beyond its known area say
nothing about the pose, but scored as misses they pull the scan back into the
known area: along a corridor every step came out short). Then the match is
judged (:mod:`evoslam.online.quality`):

- it agrees with the odometry prediction within the χ² gate: accepted, its
  covariance fused with odometry's (``degenerate`` when the scan constrains some
  direction less than odometry does — along a corridor — and counted);
- it disagrees: a wider search without the motion prior decides. If that finds a
  distinct match (a good score, and a clear margin over its runner-up — the best other
  explanation in a direction the scan constrains), the scan is trusted over odometry in
  the directions it constrains, odometry in the others (``rescued``: a slip, or
  odometry worse than its error model); otherwise the odometry prediction is kept with
  odometry's covariance (``fallback``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from evoslam.config import OnlineConfig
from evoslam.online.kernels import observed, score_poses
from evoslam.online.matcher import Found, Search, match, refine
from evoslam.online.quality import (
    MIN_POINTS,
    Quality,
    assess,
    fuse,
    keep_constrained,
    mahalanobis2,
    odometry_cov,
)
from evoslam.online.submap import Field, Submap

Array = NDArray[np.float64]
VERDICTS = ("ok", "degenerate", "rescued", "fallback")


@dataclass(frozen=True)
class FrontMatch:
    """A processed scan's pose in its submap's frame, that pose's covariance (same frame),
    the verdict (one of :data:`VERDICTS`), the candidates scored and, when the scan agreed
    with odometry, the scan's own covariance (what it says of odometry's errors)."""

    local: Array
    cov: Array
    verdict: str
    evaluations: int
    scan_cov: Array | None = None  # the scan's own covariance (before fusion), if it agreed


def front_search(
    method: str, step: Array, oc: OnlineConfig, scale: float = 1.0, prior: bool = True
) -> Search:
    """The search of one step: window (``scale`` × ``front.window`` σ) and prior from the
    odometry error model."""
    odo = odometry_cov(step, oc.motion.odom_noise)
    s_xy, s_th = float(np.sqrt(odo[0, 0])), float(np.sqrt(odo[2, 2]))
    window = scale * oc.front.window * np.array([s_xy, s_xy, s_th])
    w = oc.front.motion_prior if prior else 0.0
    return Search(
        method,
        oc.front.population,
        oc.front.generations * (2 if scale > 1 else 1),
        window,
        w / (2 * s_xy**2),
        w / (2 * s_th**2),
        oc.search,
    )


def match_scan(
    sm: Submap,
    pts: Array,
    pred: Array,
    step: Array,
    method: str,
    oc: OnlineConfig,
    rng: np.random.Generator,
) -> FrontMatch:
    """Match ``pts`` (robot frame) against active submap ``sm`` from the prediction ``pred``
    (submap frame) of an odometry ``step``; see the module docstring."""
    odo = odometry_cov(step, oc.motion.odom_noise)
    s = front_search(method, step, oc)
    local, used, found = _match(sm, pts, pred, s, oc, rng)
    evals = found.evaluations
    if not oc.front.check and oc.front.covariance == "constant":
        return FrontMatch(local, odo, "ok", evals)  # nothing would use the judgement
    q = judge(sm.fine, used, local, oc)
    if not oc.front.check or mahalanobis2(local - pred, odo + q.cov) <= oc.front.gate:
        weak = q.degenerate(float(np.sqrt(odo[0, 0])), float(np.sqrt(odo[2, 2])))
        verdict = "degenerate" if weak else "ok"
        return FrontMatch(local, fuse(q.cov, odo), verdict, evals, q.cov)
    # odometry and the scan disagree: which one is wrong?
    wide = front_search(method, step, oc, oc.front.retry_window, prior=False)
    local2, used2, found2 = _match(sm, pts, pred, wide, oc, rng)
    evals += found2.evaluations
    q2 = judge(sm.fine, used2, local2, oc)
    if (
        q2.points >= MIN_POINTS
        and _score(sm, used2, local2) >= oc.front.min_score
        and found2.margin(q2.cov, oc.match.distinct, _basin(oc)) >= oc.front.min_margin
    ):
        # the scan, where it constrains the pose; odometry along what it does not
        return FrontMatch(
            keep_constrained(local2, pred, q2, odo), fuse(q2.cov, odo), "rescued", evals
        )
    return FrontMatch(np.asarray(pred, dtype=np.float64).copy(), odo, "fallback", evals)


def _match(
    sm: Submap, pts: Array, pred: Array, s: Search, oc: OnlineConfig, rng: np.random.Generator
) -> tuple[Array, Array, Found]:
    """Search and refine; then refine again on the points in the submap's known area.
    Returns the pose, the points it rests on, and the search's result."""
    local, _, found = match(sm.fine, pts, pred, pred, s, rng, oc.match.refine_iterations)
    used = pts
    if oc.front.observed:
        f = sm.fine
        keep = observed(sm.hits, sm.misses, f.origin, f.res, local, pts, 1)
        if 8 <= int(keep.sum()) < len(pts):
            used = np.ascontiguousarray(pts[keep])
            local, _ = refine([f], used, local, pred, s.w_xy, s.w_th, oc.match.refine_iterations)
    return local, used, found


def _score(sm: Submap, pts: Array, pose: Array) -> float:
    f = sm.fine
    return float(score_poses(f.values, f.origin, f.res, f.sigma, pose[None], pts)[0])


def _basin(oc: OnlineConfig) -> tuple[float, float]:
    """The likelihood's basin around a match: 2 σ of the field, and the heading that moves
    a return at 4 m by as much."""
    return 2 * oc.submap.field_sigma, 2 * oc.submap.field_sigma / 4.0


def judge(fld: Field, pts: Array, pose: Array, oc: OnlineConfig) -> Quality:
    """:func:`~evoslam.online.quality.assess` with the settings of ``oc``."""
    return assess(
        fld,
        pts,
        pose,
        oc.match.sigma,
        oc.match.kappa,
        np.array([oc.match.floor_xy, oc.match.floor_xy, oc.match.floor_theta]),
        (oc.match.probe_xy, oc.match.probe_theta),
        oc.match.min_drop,
    )
