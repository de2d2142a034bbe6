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

from evoslam import beams, geometry
from evoslam.config import OnlineConfig, RunConfig
from evoslam.limits import give_back
from evoslam.lines import SCAN, X1, X2, Y1, Y2, extract_lines
from evoslam.log import Log
from evoslam.online.back import LOOP_STATS, Step, resolve_scan_edges
from evoslam.online.calibrate import OdometryCalibration
from evoslam.online.forked import open_back
from evoslam.online.frontend import VERDICTS, judge, match_scan
from evoslam.online.health import assess
from evoslam.online.kernels import score_poses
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
from evoslam.online.tiles import TiledField
from evoslam.outcome import OnlineRun

Array = NDArray[np.float64]
Progress = Callable[[int, dict[str, Any]], None]
TRACE_EVERY = 250  # processed scans between two rows of the time and memory trace
HEALTH_STREAM = 4  # spawned child of the seed for the health check's searches (3: loops')


def beam_ends(
    log: Log, i: int, min_range: float, max_range: float, free_range: float = beams.FREE_RANGE
) -> tuple[Array, NDArray]:
    """Ends (K, 2, robot frame) of the valid beams of scan ``i`` and which are returns;
    no-returns (and returns beyond ``max_range``) end as free space at ``free_range``."""
    r = single(log.ranges[i])
    ok = np.isfinite(r) & (r >= min_range)
    hit = (r < min(max_range, log.max_range))[ok]
    a = np.round(log.scan_angles(i), 6)[ok] + log.laser_pose[2]
    lp = log.laser_pose
    ends = beams.ends(lp[0], lp[1], a, beams.lengths(r[ok], hit, free_range))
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
    return [
        geometry.transform_points(lp, np.concatenate(p)) if p else np.zeros((0, 2)) for p in out
    ]


def run_online(
    log: Log, cfg: RunConfig, progress: Progress | None = None
) -> tuple[Array, OnlineRun]:
    """Poses for every scan of ``log`` and what the run did (counts, timings)."""
    oc = cfg.online
    t0 = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    chk = check_input(log, oc)
    index = motion_filter(chk.odom, log.times, chk.usable, oc)
    if len(index) == 0:
        return chk.odom.copy(), OnlineRun(
            0,
            0,
            new_stats(),
            online_s=time.perf_counter() - t0,
            input=chk.counts,
            warnings=chk.warnings(),
        )
    method = cfg.method
    prims = line_points(log, index, 2 * oc.submap.resolution) if method == "lbgaom" else None
    N = oc.submap.scans
    submaps: list[Submap] = []
    front: list[Array] = []
    ends_hist: list[Array] = []
    hit_hist: list[NDArray[np.bool_]] = []
    stats = {"evaluations": 0, **{f"front_{v}": 0 for v in VERDICTS}}
    t_match = 0.0
    calib = (
        OdometryCalibration(oc.motion.calibrate_length, oc.motion.odom_noise)
        if oc.motion.calibrate and method != "odometry"
        else None
    )
    trace: list[list[float]] = []  # [scans of the log done, seconds, resident MB]
    reach = max(oc.scan.max_range, cfg.grid.free_range)  # the farthest a beam's end lies
    with open_back(resolve_scan_edges(cfg, log)) as back:
        for k, i in enumerate(index):
            full = scan_points(log, int(i), oc)
            pts = thin(full, oc.scan.max_points)
            if prims is not None and len(prims[k]) >= 8:
                pts = thin(prims[k], oc.scan.max_points)
            cov = None  # the front-end edge's covariance (None: the constant odometry noise)
            if k == 0:
                F = chk.odom[i].copy()
            else:
                raw = geometry.relative(chk.odom[index[k - 1]], chk.odom[i])
                step = raw if calib is None else calib.correct(raw)
                F = geometry.compose(front[-1], step)
                if oc.front.covariance == "match":
                    cov = odometry_cov(step, oc.motion.odom_noise)  # unless a match says more
                active = [s for s in submaps if not s.finished]
                if method != "odometry" and active and len(pts) >= 3:
                    ta = time.perf_counter()
                    sm = choose_submap(active, pts, F, oc)
                    fm = match_scan(sm, pts, sm.to_local(F), step, method, oc, rng)
                    F = geometry.compose(sm.anchor_pose, fm.local)
                    if calib is not None and fm.scan_cov is not None:
                        calib.observe(
                            raw,
                            geometry.relative(front[-1], F),
                            to_local(fm.scan_cov, front[-1][2] - sm.anchor_pose[2]),
                        )
                    if oc.front.covariance == "match":
                        cov = to_local(fm.cov, float(fm.local[2]))
                    stats["evaluations"] += fm.evaluations
                    stats[f"front_{fm.verdict}"] += 1
                    t_match += time.perf_counter() - ta
            front.append(F)
            started = k % N == 0
            if started:
                submaps.append(Submap.start(k, F, oc.submap, reach))
            ends, is_hit = beam_ends(
                log, int(i), oc.scan.min_range, oc.scan.max_range, cfg.grid.free_range
            )
            ends_hist.append(ends)
            hit_hist.append(is_hit)
            finished = []
            for j, sm in enumerate(submaps):
                if not sm.finished:
                    sm.insert(k, F, ends, is_hit)
                    if len(sm.nodes) >= 2 * N:
                        sm.finish(oc.loop.field_sigma)
                        finished.append((j, sm))
            back.send(Step(k, F, cov, pts, started, finished))
            for _, sm in finished:  # the graph side has what it needs of their fields
                sm.release()
            if k % TRACE_EVERY == 0:
                give_back()
                trace.append(
                    [
                        int(i) + 1,
                        round(time.perf_counter() - t0, 3),
                        round(rss_mb() + back.memory_mb, 1),
                    ]
                )
            if progress is not None:
                progress(
                    int(i) + 1,
                    {
                        "total": len(log),
                        "processed": k + 1,
                        "loops": back.loops,
                        "scans_per_s": (int(i) + 1) / (time.perf_counter() - t0),
                    },
                )
        tb = time.perf_counter()
        out = back.end()
    stats.update(out.stats)
    stats["smooth_edges"] = 0
    t_loop = out.loop_s
    nodes = out.nodes
    final: list[TiledField] = []
    w = oc.final.prior
    w_xy, w_th = w / (2 * oc.backend.odom_sigma_xy**2), w / (2 * oc.backend.odom_sigma_theta**2)
    check = final_check(oc) if oc.final.check else None
    give_back()  # each final pass on what the main loop left, not on its freed leftovers
    if oc.final.rounds and method != "odometry":
        nodes = rematch(
            nodes,
            ends_hist,
            hit_hist,
            oc.submap.resolution,
            oc.final.sigma,
            w_xy,
            w_th,
            oc.match.refine_iterations,
            oc.final.rounds,
            final.append if oc.final.skipped else None,
            oc.final.centroids,
            check,
        )
    before = interpolate_poses(chk.odom, log.times, index, out.nodes)
    poses = interpolate_poses(chk.odom, log.times, index, nodes)
    if final:
        rest = np.setdiff1d(np.flatnonzero(chk.usable), index)
        pts = [scan_points(log, int(i), oc) for i in rest]
        poses[rest] = match_all(
            final[0],
            oc.final.sigma,
            poses[rest],
            pts,
            w_xy,
            w_th,
            oc.match.refine_iterations,
            check,
        )
    if oc.smooth.enabled and method != "odometry":
        give_back()
        use = np.flatnonzero(chk.usable)
        pts = [
            scan_points(log, int(i), oc) if chk.usable[i] else np.zeros((0, 2))
            for i in range(len(log))
        ]
        poses, stats["smooth_edges"] = smooth(
            poses,
            before,
            pts,
            log.laser_pose,
            use,
            np.array([oc.smooth.sigma_xy] * 2 + [oc.smooth.sigma_theta]),
            kappa=oc.match.kappa,
        )
    health = None
    if oc.health.enabled and method != "odometry":
        give_back()
        th = time.perf_counter()
        got = assess(
            poses[index],
            ends_hist,
            hit_hist,
            [scan_points(log, int(i), oc) for i in index],
            index,
            oc,
            method,
            np.random.default_rng(np.random.SeedSequence(cfg.seed).spawn(HEALTH_STREAM + 1)[-1]),
        )
        health = {**got.to_dict(), "seconds": round(time.perf_counter() - th, 3)}
    return poses, OnlineRun(
        len(index),
        len(submaps),
        stats,
        match_s=t_match,
        loop_s=t_loop,
        loop_search_s=out.search_s,
        loop_wait_s=out.wait_s,
        worker_memory_mb=round(out.memory_mb, 1),
        backend_s=time.perf_counter() - tb,
        batch_s=out.batch_s,
        online_s=time.perf_counter() - t0,
        input=chk.counts,
        warnings=chk.warnings()
        + _recoveries(out.recoveries)
        + (
            [f"the map is likely broken: {'; '.join(health['reasons'])}"]
            if health is not None and health["verdict"] == "broken"
            else []
        ),
        health=health,
        trace=trace,
        faults=out.faults,
        odometry_calibration=None if calib is None else calib.report(),
        backend_recoveries=out.recoveries,
        closures=[(int(index[i]), int(index[k]), int(index[n]), f) for i, k, n, f in out.closures],
    )


def choose_submap(active: list[Submap], pts: Array, pred: Array, oc: OnlineConfig) -> Submap:
    """The active submap a scan is matched against: the oldest (it holds the most), unless
    ``front.submap = "best"`` and a newer one explains the scan better at its predicted
    pose (after a turn or a long step the scan may see little of what the oldest saw)."""
    if oc.front.submap == "oldest" or len(active) == 1:
        return active[0]
    scores = []
    for sm in active:
        f = sm.fine
        local = sm.to_local(pred)
        scores.append(score_poses(f.values, f.origin, f.res, f.sigma, local[None], pts)[0])
    return active[int(np.argmax(scores))]


def rss_mb() -> float:
    """This process's resident memory now [MB]."""
    return round(psutil.Process().memory_info().rss / 2**20, 1)


def new_stats() -> dict[str, int]:
    """The counts a run reports in metrics.json, at zero."""
    return {
        "evaluations": 0,
        **dict.fromkeys(LOOP_STATS, 0),
        "smooth_edges": 0,
        **{f"front_{v}": 0 for v in VERDICTS},
    }


def final_check(oc: OnlineConfig) -> Check:
    """The final re-match keeps a scan's motion only along what the scan constrains: along
    a corridor's axis the scan stays at its pose from the graph."""
    start_cov = np.diag([oc.final.guess_sigma_xy] * 2 + [oc.final.guess_sigma_theta]) ** 2

    def check(moved: Array, start: Array, fld: Field, pts: Array) -> Array:
        return keep_constrained(moved, start, judge(fld, pts, moved, oc), start_cov)

    return check


def _recoveries(recoveries: list[str], shown: int = 3) -> list[str]:
    """The pose graph's recoveries as warnings: the first few, then how many more (all of
    them are in metrics.json's ``backend_recoveries``)."""
    lines = [f"pose graph: {r}" for r in recoveries[:shown]]
    if len(recoveries) > shown:
        lines.append(
            f"pose graph: {len(recoveries) - shown} more recoveries (metrics.json: "
            "backend_recoveries)"
        )
    return lines
