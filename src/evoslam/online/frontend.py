"""The front-end: one processed scan matched against its submap, judged, and its edge's covariance.

The evolutionary search runs around the odometry prediction (motion prior in the
score), Gauss–Newton refines it; then Gauss–Newton once more on the points that
fall where the submap has seen anything (points beyond its known area say
nothing about the pose, but scored as misses they pull the scan back into the
known area: along a corridor every step came out short). Then the match is
judged (:mod:`evoslam.online.quality`):

- it agrees with the odometry prediction within the χ² gate: accepted, its
  covariance fused with odometry's (``degenerate`` when the scan constrains some
  direction less than odometry does — along a corridor — and counted); one that lies
  farther from the prediction than ``front.doubt`` (a door seen through its frame: the
  scan fits two places and chose one) also carries the difference in its covariance, in
  the share of the scan the submap did not see (a scan the submap saw all of is not in
  doubt: odometry is), so that closures later can put the edge back;
- it disagrees: a wider search without the motion prior decides. If that finds a
  distinct match (a good score, and a clear margin over its runner-up — the best other
  explanation in a direction the scan constrains), the scan is trusted over odometry in
  the directions it constrains, odometry in the others (``rescued``: a slip, or
  odometry worse than its error model); otherwise the odometry prediction is kept with
  odometry's covariance (``fallback``).

With ``front.referee`` a match that agreed is also checked against ICP to the scan before
it (:func:`referee`; off by default: docs/decisions.md says what it costs where).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from evoslam import geometry
from evoslam.config import OnlineConfig
from evoslam.geometry import wrap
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
    to_local,
)
from evoslam.online.smooth import ICP_FLOOR, ICP_SIGMA, icp_edge
from evoslam.online.submap import Field, Submap

Array = NDArray[np.float64]
VERDICTS = ("ok", "degenerate", "rescued", "fallback", "icp")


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
    seen: float = 1.0  # the share of the scan in its submap's known area, if it agreed


def front_search(
    method: str, step: Array, oc: OnlineConfig, scale: float = 1.0, prior: bool = True
) -> Search:
    """The search of one step: window (``scale`` × ``front.window`` σ) and prior from the
    odometry error model."""
    _, s_xy, s_th = _odometry(step, oc)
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


def _odometry(step: Array, oc: OnlineConfig) -> tuple[Array, float, float]:
    """Odometry's covariance of ``step`` and its σ along x, y [m] and the heading [rad]."""
    odo = odometry_cov(step, oc.motion.odom_noise)
    return odo, float(np.sqrt(odo[0, 0])), float(np.sqrt(odo[2, 2]))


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
    local, used, found, seen = _match(sm, pts, pred, s, oc, rng)
    evals = found.evaluations
    if not oc.front.check and oc.front.covariance == "constant":
        return FrontMatch(local, odo, "ok", evals)  # nothing would use the judgement
    q = judge(sm.fine, used, local, oc)
    d2 = mahalanobis2(local - pred, odo + q.cov)
    if not oc.front.check or d2 <= oc.front.gate:
        weak = q.degenerate(float(np.sqrt(odo[0, 0])), float(np.sqrt(odo[2, 2])))
        verdict = "degenerate" if weak else "ok"
        cov = fuse(q.cov, odo)
        if oc.front.check and 0 < oc.front.doubt < d2:  # either may be right: the graph decides
            cov = cov + (1.0 - seen) * _spread(local - pred)
        return FrontMatch(local, cov, verdict, evals, q.cov, seen)
    # odometry and the scan disagree: which one is wrong?
    wide = front_search(method, step, oc, oc.front.retry_window, prior=False)
    local2, used2, found2, _ = _match(sm, pts, pred, wide, oc, rng)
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


def referee(
    fm: FrontMatch,
    pts: Array,
    prev: tuple[Array, Array],
    prev_local: Array,
    pred: Array,
    step: Array,
    lp: Array,
    oc: OnlineConfig,
) -> FrontMatch:
    """``fm`` checked against the step measured from the previous processed scan alone
    (point-to-line ICP of ``pts``, robot frame, against ``prev``, that scan's
    :func:`~evoslam.online.smooth.by_bearing` returns, started from the match's own step),
    when less than ``front.referee`` of the scan fell where its submap saw anything:
    when ICP moves it farther than ``front.doubt`` (under both covariances) and to a pose
    nearer the prediction ``pred`` (odometry's error model decides; all in the submap frame,
    the previous scan at ``prev_local``), the ICP's pose is kept (``icp``, its covariance
    fused with odometry's). A scan that sees little of its submap (a room entered through
    a door the submap saw only through its frame) can fit the submap's walls at a wrong
    turn that the scan just before it, seeing the same room, does not allow."""
    if fm.scan_cov is None or fm.seen >= oc.front.referee or oc.front.doubt <= 0:
        return fm  # a match that agreed with odometry, on a scan its submap saw little of
    odo, s_xy, s_th = _odometry(step, oc)
    reach = (oc.front.window * s_xy, oc.front.window * s_th)  # as far as the search looks
    # κ as the front-end's own covariances; from the match's own step: ICP from the
    # prediction stays in the prediction's basin when that is off, and would side with it
    # for that reason alone
    e = icp_edge(
        prev,
        pts,
        lp,
        geometry.relative(prev_local, fm.local),
        oc.match.kappa,
        ICP_SIGMA,
        ICP_FLOOR,
        reach,
    )
    if e is None:
        return fm
    rel, cov_own = e
    local = geometry.compose(prev_local, rel)
    cov = to_local(cov_own, -float(local[2]))  # back to additive, in the submap frame
    if mahalanobis2(fm.local - local, fm.scan_cov + cov) <= oc.front.doubt:
        return fm
    if mahalanobis2(local - pred, odo) >= mahalanobis2(fm.local - pred, odo):
        return fm
    return FrontMatch(local, fuse(cov, odo), "icp", fm.evaluations, cov, fm.seen)


def _match(
    sm: Submap, pts: Array, pred: Array, s: Search, oc: OnlineConfig, rng: np.random.Generator
) -> tuple[Array, Array, Found, float]:
    """Search and refine; then refine again on the points in the submap's known area.
    Returns the pose, the points it rests on, the search's result and the share of the
    points in the known area."""
    local, _, found = match(sm.fine, pts, pred, pred, s, rng, oc.match.refine_iterations)
    used = pts
    f = sm.fine
    keep = observed(sm.hits, sm.misses, f.origin, f.res, local, pts, 1)
    seen = int(keep.sum())
    if oc.front.observed and 8 <= seen < len(pts):
        used = np.ascontiguousarray(pts[keep])
        local, _ = refine([f], used, local, pred, s.w_xy, s.w_th, oc.match.refine_iterations)
    return local, used, found, seen / max(len(pts), 1)


def _spread(delta: Array) -> Array:
    """The spread of two poses ``delta`` (match − prediction) apart: added to an edge's
    covariance (weighted by the share of the scan its submap did not see: what the match
    may have fitted to the wrong place), it lets the graph move the edge between them."""
    d = np.array(delta, dtype=np.float64)
    d[2] = wrap(d[2])
    return np.outer(d, d)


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
