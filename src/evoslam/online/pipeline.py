"""The online pipeline: filter, match, build submaps, close loops, optimise.

For each scan the motion filter lets through: predict its pose with odometry,
match it against the oldest active submap with the chosen evolutionary
optimiser (motion prior in the score) and Gauss–Newton, judge the match
(:mod:`evoslam.online.frontend`), insert it into the active submaps, add a node
with its front-end edge (the match's covariance) to the GTSAM pose graph, and
every few scans search older nearby submaps for a loop closure, verified
against the graph and other closures (:mod:`evoslam.online.verify`). At the end
the graph is optimised in batch, every processed scan is re-matched against one
global map, every scan gets a pose (the others interpolated with odometry
between processed scans, then matched against the final map), and every pose is
smoothed with ICP against its neighbours (:mod:`evoslam.online.smooth`).

Front-end poses live in their own frame (never moved by loop closures), so
submaps stay rigid; the graph moves whole submaps with their anchor nodes.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import psutil
from numpy.typing import NDArray

from evoslam import geometry
from evoslam.config import OnlineConfig, RunConfig
from evoslam.faults import FalseLoops, streams
from evoslam.lines import SCAN, X1, X2, Y1, Y2, extract_lines
from evoslam.log import Log
from evoslam.online.frontend import VERDICTS, judge, match_scan
from evoslam.online.graph import PoseGraph
from evoslam.online.loops import candidates
from evoslam.online.motion import (
    check_input,
    interpolate_poses,
    motion_filter,
    scan_points,
    single,
    thin,
)
from evoslam.online.quality import keep_constrained, odometry_cov, to_local
from evoslam.online.refine import Check, match_all, rematch
from evoslam.online.smooth import smooth
from evoslam.online.submap import Field, Submap
from evoslam.online.verify import Gate, LoopEdge
from evoslam.online.worker import Found, LoopJob, LoopWorker, loop_cov

Array = NDArray[np.float64]
Progress = Callable[[int, dict[str, Any]], None]
FREE_RANGE = 8.0  # no-returns mark free space this far [m]
TRACE_EVERY = 250  # processed scans between two rows of the time and memory trace
LOOP_STREAM = 3  # spawned child of the seed for loop searches (0-2: the faults')


def beam_ends(log: Log, i: int, min_range: float, max_range: float) -> tuple[Array, NDArray]:
    """Ends (K, 2, robot frame) of the valid beams of scan ``i`` and which are returns;
    no-returns (and returns beyond ``max_range``) end as free space at ``FREE_RANGE``."""
    r = single(log.ranges[i])
    ok = np.isfinite(r) & (r >= min_range)
    hit = (r < min(max_range, log.max_range))[ok]
    length = np.where(hit, r[ok], np.minimum(r[ok], FREE_RANGE))
    a = np.round(log.scan_angles(i), 6)[ok] + log.laser_pose[2]
    lp = log.laser_pose
    ends = np.stack([lp[0] + length * np.cos(a), lp[1] + length * np.sin(a)], -1)
    return np.ascontiguousarray(ends), hit


def line_points(log: Log, index: NDArray[np.intp], step: float) -> list[Array]:
    """LBGAOM's primitives: points every ``step`` along each processed scan's lines."""
    lines = extract_lines(log.subset(index))
    out: list[list[Array]] = [[] for _ in index]
    for row in lines.table:
        a, b = row[[X1, Y1]], row[[X2, Y2]]
        n = max(2, int(np.hypot(*(b - a)) / step) + 1)
        out[int(row[SCAN])].append(a + np.linspace(0, 1, n)[:, None] * (b - a))
    lp = log.laser_pose
    return [geometry.transform_points(lp, np.concatenate(p)) if p else np.zeros((0, 2))
            for p in out]


def run_online(log: Log, cfg: RunConfig, progress: Progress | None = None
               ) -> tuple[Array, dict[str, Any]]:
    """Poses for every scan of ``log`` and what the run did (counts, timings)."""
    oc = cfg.online
    t0 = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    chk = check_input(log, oc)
    index = motion_filter(chk.odom, log.times, chk.usable, oc)
    if len(index) == 0:
        return chk.odom.copy(), {"processed_scans": 0, "submaps": 0, **new_stats(),
                                 "loop_search_s": 0.0, "loop_wait_s": 0.0,
                                 "worker_memory_mb": 0.0, "trace": [],
                                 "input": chk.counts, "warnings": chk.warnings()}
    method = cfg.method
    prims = line_points(log, index, 2 * oc.field_resolution) if method == "lbgaom" else None
    N = oc.submap_scans
    submaps: list[Submap] = []
    front: list[Array] = []
    pts_hist: list[Array] = []
    ends_hist: list[Array] = []
    hit_hist: list[NDArray[np.bool_]] = []
    graph: PoseGraph | None = None
    stats = new_stats()
    gate = Gate(oc.loop_gate) if oc.loop_check else None
    fc = cfg.faults
    false_loops = (FalseLoops(fc.false_loops, fc.false_loop_distance, streams(cfg.seed)[2])
                   if fc.false_loops else None)
    t_match = t_loop = 0.0
    # the loop searches' generators: one each, from a stream of the seed's own (the
    # faults have theirs), so that where a search runs does not change what it draws
    loop_seeds = np.random.SeedSequence(cfg.seed).spawn(LOOP_STREAM + 1)[LOOP_STREAM]
    trace: list[list[float]] = []  # [scans of the log done, seconds, resident MB]
    searching = oc.loops and method != "odometry"  # a loop-closure worker is worth starting
    with LoopWorker(submaps, method, oc, searching) as worker:
        for k, i in enumerate(index):
            full = scan_points(log, int(i), oc)
            pts = thin(full, oc.max_points)
            if prims is not None and len(prims[k]) >= 8:
                pts = thin(prims[k], oc.max_points)
            cov = None  # the front-end edge's covariance (None: the constant odometry noise)
            if k == 0:
                F = chk.odom[i].copy()
            else:
                step = geometry.relative(chk.odom[index[k - 1]], chk.odom[i])
                F = geometry.compose(front[-1], step)
                if oc.edge_covariance == "match":
                    cov = odometry_cov(step, oc.odom_noise)  # unless a match says more
                active = [s for s in submaps if not s.finished]
                if method != "odometry" and active and len(pts) >= 3:
                    ta = time.perf_counter()
                    sm = active[0]
                    fm = match_scan(sm, pts, sm.to_local(F), step, method, oc, rng)
                    F = geometry.compose(sm.anchor_pose, fm.local)
                    if oc.edge_covariance == "match":
                        cov = to_local(fm.cov, float(fm.local[2]))
                    stats["evaluations"] += fm.evaluations
                    stats[f"front_{fm.verdict}"] += 1
                    t_match += time.perf_counter() - ta
            front.append(F)
            pts_hist.append(pts)
            if graph is None:
                graph = PoseGraph(F, np.array([oc.odom_sigma_xy] * 2 + [oc.odom_sigma_theta]),
                                  np.array([oc.loop_sigma_xy] * 2 + [oc.loop_sigma_theta]),
                                  oc.robust, oc.robust_k)
            else:
                rel = geometry.relative(front[-2], F)
                graph.add_node(rel, geometry.compose(graph.pose(k - 1), rel), cov)
            if k % N == 0:
                submaps.append(Submap.start(k, F, oc.submap_size, oc.field_resolution,
                                            oc.field_sigma, oc.field_refresh, oc.bridge_gap,
                                            oc.bridge_tol))
            ends, is_hit = beam_ends(log, int(i), oc.scan_min_range, oc.scan_max_range)
            ends_hist.append(ends)
            hit_hist.append(is_hit)
            for j, sm in enumerate(submaps):
                if not sm.finished:
                    sm.insert(k, F, ends, is_hit)
                    if len(sm.nodes) >= 2 * N:
                        sm.finish(oc.loop_sigma)
                        worker.finished(j)
            if searching and k % oc.loop_every == 0 and len(pts) >= 3:
                ta = time.perf_counter()
                # the previous search's closures enter first: this one starts from their graph
                got = worker.take()
                if got is not None and apply_loops(*got, submaps, graph, oc, stats, false_loops,
                                                   gate):
                    graph.update()
                    graph.refresh()
                worker.submit(prepare_loops(k, front, pts_hist, submaps, graph, oc,
                                            np.random.default_rng(loop_seeds.spawn(1)[0])))
                t_loop += time.perf_counter() - ta
            if k % 25 == 0:
                graph.update()
            if k % TRACE_EVERY == 0:
                trace.append([int(i) + 1, round(time.perf_counter() - t0, 3), rss_mb()])
            if progress is not None:
                progress(int(i) + 1, {"total": len(log), "processed": k + 1,
                                      "loops": stats["loops_accepted"],
                                      "scans_per_s": (int(i) + 1) / (time.perf_counter() - t0)})
        assert graph is not None
        ta = time.perf_counter()
        got = worker.take()
        if got is not None and apply_loops(*got, submaps, graph, oc, stats, false_loops,
                                           gate):
            graph.update()
        t_loop += time.perf_counter() - ta
    stats_s = {"loop_search_s": worker.search_s, "loop_wait_s": worker.wait_s,
               "worker_memory_mb": round(worker.memory_mb, 1)}
    tb = time.perf_counter()
    nodes = graph.optimise_batch()
    final: list[tuple[NDArray[np.float32], Array]] = []
    w = oc.final_prior
    w_xy, w_th = w / (2 * oc.odom_sigma_xy**2), w / (2 * oc.odom_sigma_theta**2)
    check = final_check(oc) if oc.final_check else None
    if oc.final_rounds and method != "odometry":
        nodes = rematch(nodes, ends_hist, hit_hist, oc.field_resolution, oc.final_sigma,
                        w_xy, w_th, oc.refine_iterations, oc.final_rounds,
                        (lambda f, o: final.append((f, o))) if oc.final_all else None,
                        oc.final_centroids, check)
    before = interpolate_poses(chk.odom, log.times, index, graph.poses())
    poses = interpolate_poses(chk.odom, log.times, index, nodes)
    if final:
        rest = np.setdiff1d(np.flatnonzero(chk.usable), index)
        pts = [scan_points(log, int(i), oc) for i in rest]
        poses[rest] = match_all(*final[0], oc.field_resolution, oc.final_sigma, poses[rest],
                                pts, w_xy, w_th, oc.refine_iterations, check)
    if oc.smooth and method != "odometry":
        use = np.flatnonzero(chk.usable)
        pts = [scan_points(log, int(i), oc) if chk.usable[i] else np.zeros((0, 2))
               for i in range(len(log))]
        poses, stats["smooth_edges"] = smooth(
            poses, before, pts, log.laser_pose, use, np.array([oc.smooth_sigma_xy] * 2
                                                      + [oc.smooth_sigma_theta]),
            kappa=oc.match_kappa)
    info = {"processed_scans": len(index), "submaps": len(submaps), **stats,
            "match_s": t_match, "loop_s": t_loop, **stats_s,
            "backend_s": time.perf_counter() - tb,
            "online_s": time.perf_counter() - t0, "input": chk.counts,
            "warnings": chk.warnings(), "trace": trace}
    if false_loops is not None:
        info["faults"] = false_loops.report()
    return poses, info


def rss_mb() -> float:
    """This process's resident memory now [MB]."""
    return round(psutil.Process().memory_info().rss / 2**20, 1)


def new_stats() -> dict[str, int]:
    """The counts a run reports in metrics.json, at zero."""
    return {"evaluations": 0, "loop_searches": 0, "wide_searches": 0, "loops_accepted": 0,
            "loops_rejected": 0, "loops_inconsistent": 0, "loops_by_consensus": 0,
            "smooth_edges": 0, **{f"front_{v}": 0 for v in VERDICTS}}


def final_check(oc: OnlineConfig) -> Check:
    """The final re-match keeps a scan's motion only along what the scan constrains: along
    a corridor's axis the scan stays at its pose from the graph."""
    start_cov = np.diag([oc.final_guess_sigma_xy] * 2 + [oc.final_guess_sigma_theta]) ** 2

    def check(moved: Array, start: Array, fld: Field, pts: Array) -> Array:
        return keep_constrained(moved, start, judge(fld, pts, moved, oc), start_cov)

    return check


def prepare_loops(k: int, front: list[Array], pts_hist: list[Array], submaps: list[Submap],
                  graph: PoseGraph, oc: OnlineConfig, rng: np.random.Generator) -> LoopJob:
    """The search of node ``k`` against the older submaps near it (their guesses from the
    graph as it is now); ``rng``: the search's own generator."""
    # submaps that share scans with the current ones are not loops
    recent = max(0, len(submaps) - 3)
    ids = candidates(submaps, graph.poses_of, graph.pose(k), recent, oc)
    cands = [submaps[j] for j in ids]
    query = np.zeros((0, 2))
    if cands:
        # the query: this scan and the previous few, in this scan's frame
        parts = [geometry.transform_points(geometry.relative(front[k], front[j]), pts_hist[j])
                 for j in range(max(0, k - oc.loop_history), k + 1)]
        query = thin(np.concatenate(parts), 2 * oc.max_points)
    guesses = [geometry.relative(graph.pose(sm.anchor), graph.pose(k)) for sm in cands]
    # a wide search that failed here a moment ago would fail again: the cheap test only
    wide = [k - sm.failed_at >= oc.loop_retry for sm in cands]
    return LoopJob(k, recent, ids, guesses, wide, query, rng)


def apply_loops(job: LoopJob, found: Found, submaps: list[Submap],
                graph: PoseGraph, oc: OnlineConfig, stats: dict[str, int],
                false_loops: FalseLoops | None = None, gate: Gate | None = None) -> bool:
    """Count the searches of ``job``; enter the closures that pass verification (and the
    false ones the faults owe, through the same verification) into the graph."""
    before = stats["loops_accepted"]
    entered = 0
    for j, wide, (cl, cov) in zip(job.cands, job.wide, found, strict=True):
        sm = submaps[j]
        stats["loop_searches"] += 1
        stats["wide_searches"] += int(wide and not cl.accepted)
        if not cl.accepted:
            if wide:
                sm.failed_at = job.k
            stats["loops_rejected"] += 1
            continue
        assert cov is not None
        entered += enter(graph, LoopEdge(sm.anchor, job.k, cl.local, cov), gate, stats,
                         false_loops)
    if false_loops is not None:
        entered += add_false_loops(job.k, submaps[:job.recent], graph, false_loops,
                                   stats["loops_accepted"] - before, oc, stats, gate)
    return entered > 0


def enter(graph: PoseGraph, edge: LoopEdge, gate: Gate | None, stats: dict[str, int],
          fl: FalseLoops | None) -> int:
    """Verify a closure and add what that lets in to the graph: the closure itself when it
    agrees with the graph (the calibrated χ² gate), or — when it does not — itself and the
    held-back closures, once enough agree with each other (a correction the graph did not
    expect, made by several matches; see :class:`~evoslam.online.verify.Gate`). Counts real
    closures in ``stats``, false ones in ``fl``; returns how many entered."""
    out = [edge] if gate is None else gate.admit(edge, graph)
    if not out and not edge.false:
        stats["loops_inconsistent"] += 1
    grouped = len(out) > 1
    for e in out:
        graph.add_loop(e.i, e.k, e.z, e.cov)
        if e.false:
            assert fl is not None
            fl.accepted += 1
            continue
        stats["loops_accepted"] += 1
        stats["loops_by_consensus"] += int(grouped)
        stats["loops_inconsistent"] -= int(e is not edge)  # held back before, in after all
    return len(out)


def add_false_loops(k: int, finished: list[Submap], graph: PoseGraph, fl: FalseLoops,
                    accepted: int, oc: OnlineConfig, stats: dict[str, int],
                    gate: Gate | None) -> int:
    """The false closures owed after ``accepted`` more real ones, through verification
    into the graph; returns how many entries that made."""
    anchors = [(sm.anchor, graph.pose(sm.anchor), sm.centre, 0.5 * oc.loop_radius)
               for sm in finished if sm.finished]
    owed = fl.owed(accepted)
    n = 0
    for j in range(owed):
        made = fl.draw(k, graph.pose(k), anchors)
        if made is None:
            fl.debt += owed - j  # no place far enough yet: owed later
            break
        n += enter(graph, LoopEdge(made[0], k, made[1], loop_cov(oc), false=True), gate,
                   stats, fl)
    return n
