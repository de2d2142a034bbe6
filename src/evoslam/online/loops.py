"""Loop closure: a wide evolutionary search of a local map against older submaps, verified.

The query is the current scan with the previous few processed scans (a local
map in the current scan's frame). For each candidate (finished submaps whose
centre lies near the current estimate, nearest first) the chosen optimiser
searches a wide window on the submap's coarse field, Gauss–Newton refines on
the fine field, and the match is accepted only when

1. its mean fine likelihood is at least ``loop.min_score``, and
2. (a second, independent criterion) at most ``loop.max_free`` of the query's
   endpoints fall in cells that the submap's own rays saw as free.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from evoslam.config import OnlineConfig
from evoslam.online.frontend import judge
from evoslam.online.kernels import count_in, observed
from evoslam.online.matcher import Search, evolve, refine
from evoslam.online.motion import thin
from evoslam.online.quality import to_local
from evoslam.online.store import SubmapStore
from evoslam.online.submap import Submap

Array = NDArray[np.float64]
NO_MASK = np.zeros((0, 0), dtype=np.uint8)
SWEEP = 32  # far anchors brought up to date per search, in turn


@dataclass
class Closure:
    anchor: int  # the submap's anchor node
    local: Array  # the query scan's pose in the submap frame
    score: float
    free: float
    accepted: bool
    used: Array | None = None  # the points the pose rests on (for its covariance)


@dataclass
class LoopJob:
    """The loop-closure search of node ``k`` against some older submaps."""

    k: int
    recent: int  # submaps before this one are old enough to close loops with
    cands: list[int]  # candidate submaps (their numbers)
    guesses: list[Array]  # node k's pose in each candidate's frame, from the graph
    wide: list[bool]  # whether each may run the wide search
    query: Array
    rng: np.random.Generator


Found = list[tuple[Closure, Array | None]]  # each candidate's closure, its covariance


def loop_cov(oc: OnlineConfig) -> Array:
    """The constant covariance of a loop closure (loop.sigma_xy, loop.sigma_theta)."""
    return np.diag([oc.loop.sigma_xy] * 2 + [oc.loop.sigma_theta]) ** 2


def search_loops(job: LoopJob, submaps: SubmapStore, method: str, oc: OnlineConfig) -> Found:
    """Each candidate's closure and, when accepted, its covariance (node k's frame)."""
    out: Found = []
    for j, guess, wide in zip(job.cands, job.guesses, job.wide, strict=True):
        sm = submaps[j]
        cl = search_loop(sm, job.query, guess, method, oc, job.rng, wide)
        cov = None
        if cl.accepted:
            cov = loop_cov(oc)
            if oc.loop.covariance == "match":
                q = judge(sm.fine, cl.used, cl.local, oc)
                cov = to_local(q.cov, float(cl.local[2]))
        out.append((cl, cov))
    return out


def candidates(
    submaps: Sequence[Submap | None],
    poses_of: Callable[[NDArray[np.intp], NDArray[np.bool_]], Array],
    current: Array,
    exclude_from: int,
    cfg: OnlineConfig,
    cursor: int,
) -> tuple[list[int], int]:
    """The finished submaps older than ``exclude_from`` (None: not finished) whose centre is
    near ``current``, nearest first: their numbers, and the next ``cursor``.
    ``poses_of(keys, pull)``: the graph's estimate of some nodes, brought up to date only
    where ``pull`` says — bringing every anchor up to date after each closure cost time in
    proportion to the map. So only the anchors whose last-known estimate lies within twice
    the radius are, and ``SWEEP`` others in turn from ``cursor`` (a position in the list of
    finished anchors, wrapped at its current length, so that the list growing does not set
    it back): every anchor is brought up to date at least every ⌈n / SWEEP⌉ searches."""
    fin = [j for j, sm in enumerate(submaps[:exclude_from]) if sm is not None and sm.finished]
    if not fin:
        return [], cursor
    keys = np.array([finished(submaps, j).anchor for j in fin], dtype=np.intp)
    local = np.array([finished(submaps, j).centre for j in fin])
    pull = (
        _distance(poses_of(keys, np.zeros(len(keys), bool)), local, current) <= 2 * cfg.loop.radius
    )
    n = len(keys)
    start = cursor % n
    pull[(start + np.arange(min(SWEEP, n))) % n] = True
    d = _distance(poses_of(keys, pull), local, current)
    near = np.flatnonzero(d <= cfg.loop.radius)
    order = near[np.argsort(d[near], kind="stable")]
    return [fin[j] for j in order[: cfg.loop.candidates]], (start + SWEEP) % n


def finished(submaps: Sequence[Submap | None], j: int) -> Submap:
    """Submap ``j`` of a list whose unfinished entries are None (the graph side's)."""
    sm = submaps[j]
    assert sm is not None
    return sm


def _distance(anchors: Array, local: Array, current: Array) -> Array:
    """Distances from ``current`` to centres ``local`` (in their anchors' frames)."""
    c, s = np.cos(anchors[:, 2]), np.sin(anchors[:, 2])
    cx = anchors[:, 0] + c * local[:, 0] - s * local[:, 1]
    cy = anchors[:, 1] + s * local[:, 0] + c * local[:, 1]
    return np.hypot(cx - current[0], cy - current[1])


def search_loop(
    sm: Submap,
    query: Array,
    guess: Array,
    method: str,
    cfg: OnlineConfig,
    rng: np.random.Generator,
    wide: bool = True,
) -> Closure:
    """Match ``query`` (robot-frame points) against ``sm`` near ``guess`` (submap frame).

    First the cheap test: Gauss–Newton from the graph's guess (right whenever the
    graph already holds this place, e.g. after an earlier closure nearby); only
    if that match fails verification, the wide evolutionary search (on at most
    ``loop.points`` of the query) and Gauss–Newton with the whole query — unless
    ``wide`` is False.
    """
    assert sm.coarse is not None and sm.free is not None
    stages = [sm.coarse, sm.fine]
    pose, like = refine(stages, query, guess, guess, 0.0, 0.0, cfg.match.refine_iterations)
    pose, like, used = _on_known(sm, query, pose, guess, cfg)
    cl = verify(sm, query, pose, like, cfg, used)
    if cl.accepted or not wide:
        return cl
    s = Search(
        method,
        cfg.loop.population,
        cfg.loop.generations,
        np.array([cfg.loop.window_xy, cfg.loop.window_xy, cfg.loop.window_theta]),
        ops=cfg.search,
    )
    found = evolve(sm.coarse, thin(query, cfg.loop.points), guess, guess, s, rng)
    pose, like = refine(stages, query, found.pose, guess, 0.0, 0.0, cfg.match.refine_iterations)
    pose, like, used = _on_known(sm, query, pose, guess, cfg)
    return verify(sm, query, pose, like, cfg, used)


def _on_known(
    sm: Submap, query: Array, pose: Array, guess: Array, cfg: OnlineConfig
) -> tuple[Array, float, Array]:
    """Gauss–Newton once more on the query's points that fall where the submap saw
    anything (as the front-end's; points beyond it say nothing about the pose); returns
    the pose, the mean likelihood of the whole query there (what acceptance judges) and
    the points the pose rests on."""
    assert sm.known is not None
    f = sm.fine
    if cfg.front.observed:
        keep = observed(sm.known, NO_MASK, f.origin, f.res, pose, query, 1)
        if int(keep.sum()) >= 8:
            used = np.ascontiguousarray(query[keep])
            pose, _ = refine([f], used, pose, guess, 0.0, 0.0, cfg.match.refine_iterations)
            _, like = refine([f], query, pose, guess, 0.0, 0.0, 0)  # acceptance: all points
            return pose, like, used
    _, like = refine([f], query, pose, guess, 0.0, 0.0, 0)
    return pose, like, query


def verify(
    sm: Submap, query: Array, pose: Array, like: float, cfg: OnlineConfig, used: Array | None = None
) -> Closure:
    """The closure of ``query`` at ``pose``, accepted if its score and free-space test pass;
    ``used``: the points the pose rests on (for its covariance)."""
    assert sm.free is not None
    f = sm.fine
    free = count_in(sm.free, f.origin, f.res, pose, query) / max(len(query), 1)
    ok = like >= cfg.loop.min_score and free <= cfg.loop.max_free
    return Closure(sm.anchor, pose, like, free, ok, query if used is None else used)
