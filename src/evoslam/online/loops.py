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
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from evoslam.config import OnlineConfig
from evoslam.online.frontend import judge
from evoslam.online.kernels import count_in, observed
from evoslam.online.matcher import Search, evolve, refine
from evoslam.online.motion import thin
from evoslam.online.quality import UNKNOWN, to_local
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
    aliased: bool = False  # it fits as well elsewhere along the corridor (no information there)
    ambiguous: bool = False  # it fits better elsewhere along the corridor: rejected


@dataclass
class LoopJob:
    """The loop-closure search of node ``k`` against some older submaps."""

    k: int
    recent: int  # submaps before this one are old enough to close loops with
    cands: list[int]  # candidate submaps (their numbers)
    guesses: list[Array]  # node k's pose in each candidate's frame, from the graph
    wide: list[bool]  # whether each may run the wide search
    windows: list[Array]  # each one's wide search window (m, m, rad)
    query: Array
    rng: np.random.Generator


Found = list[tuple[Closure, Array | None]]  # each candidate's closure, its covariance


def loop_cov(oc: OnlineConfig) -> Array:
    """The constant covariance of a loop closure (loop.sigma_xy, loop.sigma_theta)."""
    return np.diag([oc.loop.sigma_xy] * 2 + [oc.loop.sigma_theta]) ** 2


def search_loops(job: LoopJob, submaps: SubmapStore, method: str, oc: OnlineConfig) -> Found:
    """Each candidate's closure and, when accepted, its covariance (node k's frame)."""
    out: Found = []
    for j, guess, wide, window in zip(job.cands, job.guesses, job.wide, job.windows, strict=True):
        sm = submaps[j]
        cl = search_loop(sm, job.query, guess, method, oc, job.rng, wide, window)
        cov = None
        if cl.accepted:
            cov = loop_cov(oc)
            if oc.loop.covariance == "match":
                q = judge(sm.fine, cl.used, cl.local, oc)
                c = q.cov
                if oc.loop.alias_margin > 0:
                    gap = alias_gap(sm, job.query, cl, q.weak, window[0], oc)
                    if gap < oc.loop.alias_reject:  # it is not even the best fit there
                        cl.accepted, cl.ambiguous = False, True
                        out.append((cl, None))
                        continue
                    cl.aliased = gap < oc.loop.alias_margin
                    if cl.aliased:  # along the corridor it says nothing
                        u = np.array([q.weak[0], q.weak[1], 0.0])
                        c = c + UNKNOWN[0, 0] * np.outer(u, u)
                cov = to_local(c, float(cl.local[2]))
        out.append((cl, cov))
    return out


def alias_gap(
    sm: Submap, query: Array, cl: Closure, weak: Array, reach: float, cfg: OnlineConfig
) -> float:
    """How much better the query fits the submap at the match than anywhere else along the
    match's weakest direction (``weak``, a unit vector in the submap frame): shifted along
    it by every ``loop.alias_step`` up to ``reach`` each way and refined there, the match's
    score minus the best score reached at a place of its own (farther than
    ``loop.alias_step`` from the match; inf if none). Doors along a corridor repeat: a
    closure there may have slid by one door's spacing, and its score cannot tell; a
    closure that a shift along the corridor improves was not the best fit there at all
    (on the infinite corridor such closures were metres wrong)."""
    f, lc = sm.fine, cfg.loop
    steps = np.arange(lc.alias_step, reach + 1e-9, lc.alias_step)
    best = -np.inf
    for shift in np.concatenate([steps, -steps]):
        start = cl.local + shift * np.array([weak[0], weak[1], 0.0])
        pose, like = refine([f], query, start, start, 0.0, 0.0, cfg.match.refine_iterations)
        if np.hypot(*(pose[:2] - cl.local[:2])) > lc.alias_step:
            best = max(best, like)
    return float(cl.score - best)


def candidates(
    submaps: Sequence[Submap | None],
    poses_of: Callable[[NDArray[np.intp], NDArray[np.bool_]], Array],
    current: Array,
    exclude_from: int,
    cfg: OnlineConfig,
    cursor: int,
    travel: Array | None = None,
    index: ScanIndex | None = None,
) -> tuple[list[int], list[Array], int]:
    """The finished submaps older than ``exclude_from`` (None: not finished) that the robot
    at ``current`` may see again, nearest first: their numbers, each one's search window
    (m, m, rad) and the next ``cursor``.

    A submap is near when one of its scans lies within its reach of ``current`` — not its
    centre: a submap of a sparse log spans tens of metres — and its reach is
    ``loop.radius`` widened by the drift its ``travel`` (m, the least travel to it through
    the map's links: :class:`~evoslam.online.reach.Reach`; None: none) allows, as is its
    window (:func:`reach_window`).

    ``poses_of(keys, pull)``: the graph's estimate of some nodes, brought up to date only
    where ``pull`` says — bringing every anchor up to date after each closure cost time in
    proportion to the map. So only the anchors whose last-known estimate lies within twice
    their reach are, and ``SWEEP`` others in turn from ``cursor`` (a position in the list of
    finished anchors, wrapped at its current length, so that the list growing does not set
    it back): every anchor is brought up to date at least every ⌈n / SWEEP⌉ searches.
    ``index``: the submaps' scan positions kept from one search to the next."""
    fin = [j for j, sm in enumerate(submaps[:exclude_from]) if sm is not None and sm.finished]
    if not fin:
        return [], [], cursor
    pts, owner, keys = (index or ScanIndex()).of(fin, submaps)
    windows = reach_windows(cfg, np.zeros(len(fin)) if travel is None else travel[fin])
    reach = cfg.loop.radius + (windows[:, 0] - cfg.loop.window_xy)
    d = _distance(poses_of(keys, np.zeros(len(keys), bool)), pts, owner, current)
    pull = d <= 2 * reach
    n = len(keys)
    start = cursor % n
    pull[(start + np.arange(min(SWEEP, n))) % n] = True
    anchors = poses_of(keys, pull)
    sel = pull[owner]  # the others' estimates, and so their distances, stay as they were
    d[pull] = _distance(anchors, pts[sel], owner[sel], current)
    near = np.flatnonzero(d <= reach)
    order = near[np.argsort(d[near] / reach[near], kind="stable")][: cfg.loop.candidates]
    return [fin[j] for j in order], [windows[j] for j in order], (start + SWEEP) % n


def untied(ids: list[int], tied: set[tuple[int, int]]) -> list[int]:
    """The positions in ``ids`` (candidate submaps, nearest first) of those to search:
    each one unless a closure tied it (a pair ``(lower, higher)`` in ``tied``) to a nearer
    candidate that is searched."""
    kept: list[int] = []
    for n, j in enumerate(ids):
        if all((min(j, ids[m]), max(j, ids[m])) not in tied for m in kept):
            kept.append(n)
    return kept


def reach_window(cfg: OnlineConfig, travel: float) -> Array:
    """The loop search's window (m, m, rad) towards a submap ``travel`` metres away through
    the map's links: 3σ of the front-end's drift over that travel (``loop.drift``,
    ``loop.drift_theta`` per metre), at least ``loop.window_xy`` / ``window_theta``, at
    most ``loop.max_window_xy`` / ``max_window_theta``."""
    return reach_windows(cfg, np.array([travel]))[0]


def reach_windows(cfg: OnlineConfig, travel: Array) -> Array:
    """:func:`reach_window` of each of ``travel`` (n,): (n, 3)."""
    lc = cfg.loop
    xy = np.minimum(
        np.maximum(3 * lc.drift * travel, lc.window_xy), max(lc.max_window_xy, lc.window_xy)
    )
    th = np.minimum(
        np.maximum(3 * lc.drift_theta * travel, lc.window_theta),
        max(lc.max_window_theta, lc.window_theta),
    )
    return np.stack([xy, xy, th], axis=1)


class ScanIndex:
    """The finished submaps' scan positions (each in its anchor's frame), one array kept
    from search to search: submaps finish in order, so a search adds the newly finished
    ones instead of gathering every submap's again (a cost growing with the map)."""

    def __init__(self) -> None:
        self._reset()

    def _reset(self) -> None:
        self.fin: list[int] = []
        self.parts: list[Array] = []
        self.counts: list[int] = []
        self.keys: list[int] = []
        self.pts = np.zeros((0, 2))
        self.owner = np.zeros(0, dtype=np.intp)

    def of(
        self, fin: list[int], submaps: Sequence[Submap | None]
    ) -> tuple[Array, NDArray[np.intp], NDArray[np.intp]]:
        """The scans of submaps ``fin`` (K, 2), each one's position in ``fin`` (K,), and
        the submaps' anchors."""
        n = len(self.fin)
        if fin[:n] != self.fin:  # not a continuation: start again
            self._reset()
            n = 0
        if len(fin) > n:
            new = [finished(submaps, j) for j in fin[n:]]
            self.fin = list(fin)
            self.parts.extend(sm.scan_xy for sm in new)
            self.counts.extend(len(sm.scan_xy) for sm in new)
            self.keys.extend(sm.anchor for sm in new)
            self.pts = np.concatenate(self.parts)
            self.owner = np.repeat(np.arange(len(fin)), self.counts)
        return self.pts, self.owner, np.array(self.keys, dtype=np.intp)


def finished(submaps: Sequence[Submap | None], j: int) -> Submap:
    """Submap ``j`` of a list whose unfinished entries are None (the graph side's)."""
    sm = submaps[j]
    assert sm is not None
    return sm


def _distance(anchors: Array, local: Array, owner: NDArray[np.intp], current: Array) -> Array:
    """Per submap, the least distance from ``current`` to its scans ``local`` (in their
    anchors' frames; ``owner``: each scan's submap, in order)."""
    a = anchors[owner]
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    cx = a[:, 0] + c * local[:, 0] - s * local[:, 1]
    cy = a[:, 1] + s * local[:, 0] + c * local[:, 1]
    d = np.hypot(cx - current[0], cy - current[1])
    starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
    return np.minimum.reduceat(d, starts)


def search_loop(
    sm: Submap,
    query: Array,
    guess: Array,
    method: str,
    cfg: OnlineConfig,
    rng: np.random.Generator,
    wide: bool = True,
    window: Array | None = None,
) -> Closure:
    """Match ``query`` (robot-frame points) against ``sm`` near ``guess`` (submap frame).

    First the cheap test: Gauss–Newton from the graph's guess (right whenever the
    graph already holds this place, e.g. after an earlier closure nearby); only
    if that match fails verification, the wide evolutionary search (on at most
    ``loop.points`` of the query) and Gauss–Newton with the whole query — unless
    ``wide`` is False. The wide search's ``window`` (m, m, rad; default ``loop.window_xy``,
    ``window_theta``) sets the scale it starts at: on a window wider than the default, the
    coarse field's σ grows with it (a basin the search can find among that many poses) and
    Gauss–Newton descends from there through σ / 3, σ / 9, ... to the coarse field's own.
    """
    assert sm.coarse is not None and sm.free is not None
    stages = [sm.coarse, sm.fine]
    pose, like = refine(stages, query, guess, guess, 0.0, 0.0, cfg.match.refine_iterations)
    pose, like, used = _on_known(sm, query, pose, guess, cfg)
    cl = verify(sm, query, pose, like, cfg, used)
    if cl.accepted or not wide:
        return cl
    lc = cfg.loop
    if window is None:
        window = np.array([lc.window_xy, lc.window_xy, lc.window_theta])
    s = Search(method, lc.population, lc.generations, window, ops=cfg.search)
    pyramid = [sm.coarse]
    sigma = sm.coarse.sigma * max(1.0, float(window[0]) / lc.window_xy)
    while sigma > sm.coarse.sigma * 1.5:
        pyramid.insert(-1, replace(sm.coarse, sigma=sigma))
        sigma /= 3.0
    found = evolve(pyramid[0], thin(query, lc.points), guess, guess, s, rng)
    stages = [*pyramid, sm.fine]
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
