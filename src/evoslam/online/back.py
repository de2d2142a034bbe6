"""The graph side of the online pipeline, beside the front-end on a second core.

The front-end (match each scan against its submap, insert it, finish submaps) never
reads the pose graph: front-end poses live in their own frame. Everything that reads
or changes the graph — its nodes and updates, the loop-closure searches against
finished submaps, their verification — is :class:`Back`, fed one :class:`Step` per
processed scan. With a spare core it runs in a process forked at the start of the
run (:class:`~evoslam.online.forked.GraphProcess`): the front-end sends its steps in batches
through a pipe and goes on, and the two halves, each about half of the main loop's work, overlap.
Otherwise the same object runs here (:class:`GraphInline`). Either way it sees the same
steps in the same order and every loop search draws from its own generator, so the
result does not depend on where it ran.

A loop search's closures enter the graph when the next search is prepared, as if
the search had run in the meantime (it once did, in a worker of its own). Closures from
other sources (:class:`ClosureSource`: the faults' false loops, :mod:`evoslam.faults`)
follow each search's, through the same verification.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from evoslam import geometry
from evoslam.config import RunConfig
from evoslam.online.graph import PoseGraph
from evoslam.online.loops import (
    Found,
    LoopJob,
    ScanIndex,
    candidates,
    finished,
    loop_cov,
    search_loops,
    untied,
)
from evoslam.online.motion import thin
from evoslam.online.quality import free_heading
from evoslam.online.reach import Reach
from evoslam.online.smooth import ICP_FLOOR, ICP_JUMP, ICP_SIGMA, by_bearing, icp_edge
from evoslam.online.store import SubmapStore
from evoslam.online.submap import Submap
from evoslam.online.verify import Gate, LoopEdge
from evoslam.streams import Streams

Array = NDArray[np.float64]
BATCH = 16  # steps sent to the forked graph side at once
# closures entered within this many processed scans of the last iSAM2 update wait for the
# next one (an update's cost grows with the graph: one per search after closures made
# time per scan grow along a long log)
UPDATE_GAP = 6
LOOP_STATS = (
    "loop_searches",
    "wide_searches",
    "loops_accepted",
    "loops_rejected",
    "loops_inconsistent",
    "loops_contradicted",
    "loops_by_consensus",
    "loops_ambiguous",
    "scan_edges",
)
ORIGIN = np.zeros(3)
SCAN_KAPPA = 5.0  # the scan edges' κ where backend.scan_icp "auto" turns them on
FREE_TURN = 1.0  # a scan edge's heading σ [rad]: no information beside the front-end's


def resolve_scan_edges(cfg: RunConfig, varying_beams: bool) -> RunConfig:
    """``cfg`` with ``backend.scan_icp`` "auto" made a number for the laser: SCAN_KAPPA for
    one whose beams change from scan to scan (``varying_beams``), else 0 (see that
    setting)."""
    b = cfg.online.backend
    if b.scan_icp != "auto":
        return cfg
    kappa = SCAN_KAPPA if varying_beams else 0.0
    online = cfg.online.model_copy(update={"backend": b.model_copy(update={"scan_icp": kappa})})
    return cfg.model_copy(update={"online": online})


@dataclass
class Step:
    """What the front-end hands over for processed scan ``k``."""

    k: int
    pose: Array  # the front-end pose
    cov: Array | None  # the front-end edge's covariance (None: the odometry noise)
    pts: Array  # the scan's points (robot frame): the loop queries are made of them
    started: bool = False  # a submap starts at this scan
    finished: list[tuple[int, Submap]] = field(default_factory=list)  # finished here


@dataclass
class Outcome:
    """What the graph side gives back at the end of the main loop."""

    nodes: Array  # every node after the final batch optimisation
    batch_s: float  # the final batch optimisation's time [s]
    stats: dict[str, int]  # the loop counts (LOOP_STATS)
    loop_s: float  # time spent on loops (preparing, searching, entering) [s]
    search_s: float  # of which searching [s]
    faults: dict[str, Any] | None  # the closure sources' reports (None: no source)
    memory_mb: float = 0.0  # what a forked graph side added to the run's memory [MB]
    wait_s: float = 0.0  # time the front-end waited for it [s]
    # every closure entered into the graph: (node i, node k, the node being processed when
    # it entered, made by a closure source: the faults)
    closures: list[tuple[int, int, int, bool]] = field(default_factory=list)
    recoveries: list[str] = field(default_factory=list)  # the graph's (PoseGraph.recoveries)


class ClosureSource(Protocol):
    """Closures from elsewhere than the loop searches, offered after each search's."""

    def after(self, back: Back, k: int, recent: int, accepted: int) -> Iterator[tuple[int, Array]]:
        """The closures to offer at node ``k`` after a search that accepted ``accepted``
        (``recent``: the submaps finished then), one at a time, as (node i, the pose of k
        in i's frame), each with a loop search's covariance: each is verified and entered
        before the next is asked for."""
        ...

    def entered(self, edge: LoopEdge) -> None:
        """``edge`` (one of this source's) passed verification into the graph."""
        ...

    def report(self) -> dict[str, Any]:
        """What the source did, for metrics.json."""
        ...


class Back:
    """The pose graph, the finished submaps (packed) and the loop closures; ``sources``:
    closures from elsewhere than the searches (the faults')."""

    def __init__(self, cfg: RunConfig, sources: Sequence[ClosureSource] = ()) -> None:
        oc = self.oc = cfg.online
        self.method = cfg.method
        # "auto" is made a number by resolve_scan_edges, which knows the laser; left
        # unresolved it is a laser whose beams stay put: no scan edges
        icp = oc.backend.scan_icp
        self.scan_kappa = 0.0 if icp == "auto" else float(icp)
        self.searching = searches_loops(cfg)
        self.graph: PoseGraph | None = None
        self.submaps: list[Submap | None] = []  # None: not finished yet
        self.store = SubmapStore()
        # the last few scans' front-end poses and points (a loop query is made of them)
        self.front: list[Array] = []
        self.pts: list[Array] = []
        self.stats = dict.fromkeys(LOOP_STATS, 0)
        self.closures: list[tuple[int, int, int, bool]] = []  # see Outcome.closures
        self.now = 0  # the node being processed
        self.gate = Gate(oc.loop.gate) if oc.loop.check else None
        self.sources = list(sources)
        # the loop searches' generators: one each, from a stream of the seed's own (the
        # faults have theirs)
        self.loop_seeds = Streams(cfg.seed).seeds("loops")
        self.reach = Reach()  # the submaps' links: how far a search must reach
        self.scan_index = ScanIndex()  # the finished submaps' scans, for the candidates
        self.pending: tuple[LoopJob, Found] | None = None
        self.dirty = False  # closures entered that iSAM2 has not had yet
        self.updated = 0  # the node of the last iSAM2 update
        self.cursor = 0  # where the next search's far anchors, brought up to date in turn, start
        self.loop_s = self.search_s = 0.0

    def step(self, s: Step) -> None:
        oc, k = self.oc, s.k
        self.now = k
        keep = max(0, len(self.pts) - oc.loop.history)
        self.reach.add_node(
            geometry.relative(self.front[-1], s.pose) if self.front else np.zeros(3)
        )
        self.front = [*self.front[keep:], s.pose]
        self.pts = [*self.pts[keep:], s.pts]
        if self.graph is None:
            self.graph = PoseGraph(
                s.pose,
                np.array([oc.backend.odom_sigma_xy] * 2 + [oc.backend.odom_sigma_theta]),
                np.array([oc.loop.sigma_xy] * 2 + [oc.loop.sigma_theta]),
                oc.backend.robust,
                oc.backend.robust_k,
            )
        else:
            rel = geometry.relative(self.front[-2], s.pose)
            self.graph.add_node(rel, geometry.compose(self.graph.pose(k - 1), rel), s.cov)
            if self.scan_kappa > 0 and self.method != "odometry" and len(self.pts) >= 2:
                self._scan_edge(k, rel, self.pts[-2], s.pts)
        if s.started:
            self.submaps.append(None)
            self.reach.add_submap(k)
        for j, sm in s.finished:
            sm.complete(oc.loop.field_sigma)  # closed by the front-end, its fields made here
            if self.searching:
                self.store.add(j, sm)
            light = copy.copy(sm)
            light.release()
            self.submaps[j] = light
        if self.searching and k % oc.loop.every == 0 and len(s.pts) >= 3:
            ta = time.perf_counter()
            self._enter_pending()
            job = self._prepare(k)
            tb = time.perf_counter()
            self.pending = job, search_loops(job, self.store, self.method, oc)
            self.search_s += time.perf_counter() - tb
            self.loop_s += time.perf_counter() - ta
        if k % 25 == 0 or (self.dirty and k - self.updated >= UPDATE_GAP):
            self._update(self.dirty)

    def _scan_edge(self, k: int, rel: Array, prev: Array, pts: Array) -> None:
        """Node k measured against node k−1 by point-to-line ICP of their scans, from the
        front-end's step ``rel``, as an edge beside the front-end's: the step a submap match
        makes comes out long where the scan sees what the submap did not (an interlaced
        laser: 1.3 %, and the loops closed around a map scaled so), the step between two
        scans does not. Bearings about the robot's origin (the laser's pose is not known
        here; it only orders the returns for the correspondence search). The edge
        measures the step's translation only: its heading errors are independent from step
        to step and add up along the chain, while the front-end's are bounded by the submap
        each scan was matched against (with the heading too, the infinite corridor's
        realisations went 0.32 → 0.89 and 0.69 m)."""
        assert self.graph is not None
        e = icp_edge(
            by_bearing(prev, ORIGIN),
            pts,
            ORIGIN,
            rel,
            self.scan_kappa,
            ICP_SIGMA,
            ICP_FLOOR,
            ICP_JUMP,
        )
        if e is not None and self.graph.add_scan(k - 1, k, e[0], free_heading(e[1], FREE_TURN)):
            self.stats["scan_edges"] += 1

    def end(self) -> Outcome:
        """The last closures in, the graph optimised in batch."""
        assert self.graph is not None
        ta = time.perf_counter()
        self._enter_pending(refresh=False)
        tb = time.perf_counter()
        self.loop_s += tb - ta
        nodes = self.graph.optimise_batch()
        reports = [s.report() for s in self.sources]
        return Outcome(
            nodes,
            time.perf_counter() - tb,
            self.stats,
            self.loop_s,
            self.search_s,
            {k: v for r in reports for k, v in r.items()} if reports else None,
            closures=self.closures,
            recoveries=self.graph.recoveries,
        )

    @property
    def loops(self) -> int:
        return self.stats["loops_accepted"]

    def _enter_pending(self, refresh: bool = True) -> None:
        """The previous search's closures enter first; the next search starts from their
        graph, unless iSAM2 was updated less than ``UPDATE_GAP`` scans ago: then they wait
        in its pending factors for the next update (``dirty``)."""
        got, self.pending = self.pending, None
        if got is not None and self._apply(*got):
            if not refresh or self.now - self.updated >= UPDATE_GAP:
                self._update(refresh)
            else:  # in at the next update, at most UPDATE_GAP scans on
                self.dirty = True

    def _update(self, refresh: bool) -> None:
        """iSAM2 takes what is pending; ``refresh``: closures were among it, so the nodes'
        estimates are pulled anew when next asked for."""
        assert self.graph is not None
        self.graph.update()
        if refresh:
            self.graph.refresh()
        self.dirty, self.updated = False, self.now

    def _prepare(self, k: int) -> LoopJob:
        """The search of node ``k`` against the older submaps near it (their guesses from
        the graph as it is now), with its own generator."""
        oc, graph = self.oc, self.graph
        assert graph is not None
        # submaps that share scans with the current ones are not loops
        recent = max(0, len(self.submaps) - 3)
        ids, windows, self.cursor = candidates(
            self.submaps,
            graph.poses_of,
            graph.pose(k),
            recent,
            oc,
            self.cursor,
            self.reach.distances(k),
            self.scan_index,
        )
        if oc.loop.tied:
            keep = untied(ids, self.reach.tied)
            ids, windows = [ids[n] for n in keep], [windows[n] for n in keep]
        query = np.zeros((0, 2))
        if ids:
            # the query: this scan and the previous few, in this scan's frame
            parts = [
                geometry.transform_points(geometry.relative(self.front[-1], f), p)
                for f, p in zip(self.front, self.pts, strict=True)
            ]
            query = thin(np.concatenate(parts), 2 * oc.scan.max_points)
        here = graph.pose(k)
        guesses = [
            geometry.relative(graph.pose(finished(self.submaps, j).anchor), here) for j in ids
        ]
        # a wide search that failed here a moment ago would fail again: the cheap test only
        wide = [k - finished(self.submaps, j).failed_at >= oc.loop.retry for j in ids]
        rng = np.random.default_rng(self.loop_seeds.spawn(1)[0])
        return LoopJob(k, recent, ids, guesses, wide, windows, query, rng)

    def _apply(self, job: LoopJob, found: Found) -> bool:
        """Count the searches of ``job``; enter the closures that pass verification (and
        then the sources' closures, through the same verification) into the graph."""
        stats, graph = self.stats, self.graph
        assert graph is not None
        before = stats["loops_accepted"]
        entered = 0
        edges: list[tuple[Submap, LoopEdge]] = []
        for j, wide, (cl, cov) in zip(job.cands, job.wide, found, strict=True):
            sm = finished(self.submaps, j)
            stats["loop_searches"] += 1
            stats["wide_searches"] += int(wide and not cl.accepted)
            if not cl.accepted:
                if wide:
                    sm.failed_at = job.k
                stats["loops_rejected"] += 1
                stats["loops_ambiguous"] += int(cl.ambiguous)
                continue
            assert cov is not None
            m, z = tie(sm, cl.local, self.oc.loop.tie_beyond)
            edges.append((sm, LoopEdge(m, job.k, z, cov)))
        for sm, e in edges:
            entered += self._enter(
                e, lambda limit, sm=sm, e=e: self._contradicted(sm, e, edges, limit)
            )
        accepted = stats["loops_accepted"] - before
        for source in self.sources:
            for i, z in source.after(self, job.k, job.recent, accepted):
                entered += self._enter(LoopEdge(i, job.k, z, loop_cov(self.oc), by=source))
        return entered > 0

    def _contradicted(
        self, sm: Submap, e: LoopEdge, edges: list[tuple[Submap, LoopEdge]], limit: float
    ) -> bool:
        """Whether the same search placed the same scan elsewhere against a submap that
        shares scans with ``sm`` (the two are one map there, so the scan cannot be in both
        places), and that placement agrees with the graph (at the gate's ``limit`` for
        ``e``, whatever became of that closure) and not with ``e``: then ``e`` is the alias (a
        corridor's doors one period further), and consensus must not let it in with the
        other closures its alias repeats for (one place, seen from successive scans). Asked
        only of a closure the graph disagrees with."""
        graph = self.graph
        assert graph is not None
        mine = set(sm.nodes)
        return any(
            o is not e
            and not mine.isdisjoint(other.nodes)
            and graph.consistency(o.i, o.k, o.z, o.cov) <= limit
            and Gate.pairwise(o, e, graph) > limit
            for other, o in edges
        )

    def _enter(self, edge: LoopEdge, contradicted: Callable[[float], bool] | None = None) -> int:
        """Verify a closure and add what that lets in to the graph: the closure itself when
        it agrees with the graph (the calibrated χ² gate), or — when it does not — itself
        and the held-back closures, once enough agree with each other (a correction the
        graph did not expect, made by several matches; see
        :class:`~evoslam.online.verify.Gate`), unless ``contradicted`` says the same scan
        lies elsewhere in the same map (:meth:`_contradicted`). Counts the searches'
        closures in the stats; a source's are told to it; returns how many entered."""
        stats, graph = self.stats, self.graph
        assert graph is not None
        out = [edge] if self.gate is None else self.gate.admit(edge, graph, contradicted)
        if not out and edge.by is None:
            stats["loops_inconsistent"] += 1
            stats["loops_contradicted"] += int(self.gate is not None and self.gate.refused)
        grouped = len(out) > 1
        entered = 0
        for e in out:
            if not graph.add_loop(e.i, e.k, e.z, e.cov):
                continue  # not a measurement: left out (the graph records it)
            entered += 1
            if e.by is None:  # a source's closures neither tie submaps nor shorten reach
                self.reach.add_closure(e.i, e.k)
            self.closures.append((e.i, e.k, self.now, e.by is not None))
            if e.by is not None:
                e.by.entered(e)
                continue
            stats["loops_accepted"] += 1
            stats["loops_by_consensus"] += int(grouped)
            stats["loops_inconsistent"] -= int(e is not edge)  # held back before, in after all
        return entered


def tie(sm: Submap, local: Array, beyond: float) -> tuple[int, Array]:
    """The node a closure of pose ``local`` (in submap ``sm``'s frame) is tied to and the
    closure relative to it: the submap's anchor, unless the submap's scan nearest the
    closure lies more than ``beyond`` metres of travel from the anchor — then that scan. A
    submap of a sparse log spans 40 m and its front-end bends it along the way: tied to
    the anchor, every closure carried the bend (the infinite corridor: 5.5 → 0.86 m ATE
    tied to the nearest scan). Within a few metres the submap held rigid is the better
    tie (Intel: 0.0173 against 0.0196 m tied to the nearest scan everywhere). The
    closure's covariance is in the query's own frame, which re-expressing it from another
    node of the submap does not change."""
    xy = sm.scan_xy
    j = int(np.argmin(np.hypot(*(xy - local[:2]).T)))
    travel = float(np.hypot(*np.diff(xy[: j + 1], axis=0).T).sum())
    if travel <= beyond:
        return sm.anchor, np.asarray(local, dtype=np.float64)
    return sm.nodes[j], geometry.relative(np.asarray(sm.local_poses[j], dtype=np.float64), local)


class GraphInline:
    """The graph side in this process (``sources``: see :class:`Back`)."""

    def __init__(self, cfg: RunConfig, sources: Sequence[ClosureSource] = ()) -> None:
        self.back: Back | None = Back(cfg, sources)
        self.loops = 0

    def __enter__(self) -> GraphInline:
        return self

    def __exit__(self, *exc: object) -> None:
        pass

    def send(self, s: Step) -> None:
        assert self.back is not None
        self.back.step(s)
        self.loops = self.back.loops

    @property
    def memory_mb(self) -> float:
        return 0.0

    def closures_since(self, n: int) -> tuple[int, list[tuple[int, int, bool]]]:
        """The closures entered so far, and those after the first ``n`` (node i, node k,
        injected)."""
        got = [] if self.back is None else self.back.closures
        return len(got), [(i, k, f) for i, k, _, f in got[n:]]

    def end(self) -> Outcome:
        """The outcome; the graph and the packed submaps are dropped (the final passes,
        where the run's memory peaks, do not need them)."""
        back, self.back = self.back, None
        assert back is not None
        return back.end()


def searches_loops(cfg: RunConfig) -> bool:
    """Whether a run searches loop closures (odometry alone does not)."""
    return cfg.online.loop.enabled and cfg.method != "odometry"
