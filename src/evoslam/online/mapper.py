"""The online pipeline as a stateful object: one scan in, its pose out.

:class:`OnlineMapper` is what :func:`evoslam.online.pipeline.run_online` loops over and what
:class:`evoslam.Mapper` (a robot's scans as they arrive) wraps. Per scan (:meth:`add`) it does
what needs only the scans so far: the input checks of :func:`~evoslam.online.motion.check_input`
and the motion filter, made incremental with the same arithmetic (the same odometry to the
last bit), the front-end's match and the submaps' inserts, and the step handed to the graph
side (:mod:`evoslam.online.back`, in a process of its own when a core is free). With that
process, ``add`` returns a processed scan's pose once it is matched and the scan's inserts
and step run on a thread while the next scans come in (:meth:`OnlineMapper._insert`): the
next processed scan, ``map()`` and ``finish`` wait for them, and what they raise is raised
there (one processed scan later than the scan it came from). What needs
the whole log — the graph's batch optimisation, the final re-match, the smoothing and the
health check — runs in :meth:`finish`.

Poses during a run are the front-end's (its own frame: a submap's scans never move); the
graph's loop corrections arrive with :meth:`finish`.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import psutil
from numpy.typing import NDArray

from evoslam import beams, geometry
from evoslam.config import OnlineConfig, RunConfig
from evoslam.grid.occupancy import OccupancyGrid
from evoslam.grid.raycast import cast_scans, empty_counts
from evoslam.io.mapfile import UNKNOWN, MapImage
from evoslam.limits import give_back
from evoslam.lines import SCAN, X1, X2, Y1, Y2, extract_lines
from evoslam.log import Log
from evoslam.online.back import LOOP_STATS, GraphInline, Step, resolve_scan_edges
from evoslam.online.calibrate import OdometryCalibration
from evoslam.online.final import Check, match_all, rematch
from evoslam.online.forked import GraphProcess, open_back
from evoslam.online.frontend import VERDICTS, judge, match_scan, referee
from evoslam.online.health import assess, mend
from evoslam.online.kernels import score_poses
from evoslam.online.motion import (
    ScanPoints,
    check_input,
    interpolate_poses,
    scan_points,
    single,
    thin,
)
from evoslam.online.quality import keep_constrained, odometry_cov, to_local
from evoslam.online.smooth import along, by_bearing, smooth
from evoslam.online.submap import Field, Submap
from evoslam.online.tiles import TiledField
from evoslam.outcome import OnlineRun
from evoslam.streams import Streams

Array = NDArray[np.float64]
Progress = Callable[[int, dict[str, Any]], None]
TRACE_EVERY = 250  # processed scans between two rows of the time and memory trace
INSERTS_THREAD = "evoslam-inserts"  # the thread a processed scan's inserts run on
MAP_PAD = 20.0  # m the live map grows by beyond what a scan needs (fewer re-allocations)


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


@dataclass
class Laser:
    """The laser a mapper is fed from: its beams' angles in the laser frame [rad] (B,),
    the range at and beyond which a reading is a no-return [m], its pose on the robot
    (x, y, θ) and whether its beams move from scan to scan (an interlaced laser: the
    back-end then adds scan-to-scan edges, ``online.backend.scan_icp`` "auto"; a log's own
    is found from its angles, so give it for such a laser to match ``slam`` on the same
    scans)."""

    angles: Array
    max_range: float
    pose: Array
    varying_beams: bool = False

    @classmethod
    def of(cls, log: Log) -> Laser:
        """The laser of a log (its first scan's angles when each scan has its own)."""
        a = log.angles if log.angles.ndim == 1 else log.angles[0][~np.isnan(log.angles[0])]
        return cls(np.asarray(a), float(log.max_range), log.laser_pose, log.varying_beams)


class OnlineMapper:
    """The online pipeline's state between scans (see the module docstring).

    Scans arrive as (a log, its index): :meth:`add` reads ``src.ranges[j]``,
    ``src.scan_angles(j)``, ``src.times[j]`` and ``src.odom[j]``; ``i`` numbers the scans
    of the run (0, 1, … in the order they arrive). :meth:`finish` takes the whole run as
    one :class:`~evoslam.log.Log`.
    """

    def __init__(
        self, cfg: RunConfig, laser: Laser, progress: Progress | None = None, total: int = 0
    ) -> None:
        self.t0 = time.perf_counter()
        self.cfg = resolve_scan_edges(cfg, laser.varying_beams)
        self.laser = laser
        oc = self.oc = cfg.online
        self.progress, self.total = progress, total
        self.rng = Streams(cfg.seed).main()
        self.method = cfg.method
        self.N = oc.submap.scans
        self.reach = max(oc.scan.max_range, cfg.grid.free_range)  # farthest a beam ends
        self.calib = (
            OdometryCalibration(oc.motion.calibrate_length, oc.motion.odom_noise)
            if oc.motion.calibrate and cfg.method != "odometry"
            else None
        )
        # the input checks' running state (check_input's, scan by scan)
        self.n = 0  # scans added
        self.latest = -np.inf  # the latest stamp so far
        self.prev_raw: Array | None = None  # the previous scan's rounded odometry
        self.prev_finite = False
        self.prev_t = 0.0
        self.start: Array | None = None  # the first finite odometry: the path's start
        self.sum_th = self.sum_x = self.sum_y = 0.0  # the integration's running sums
        self.counts = dict.fromkeys(
            ("time_backwards", "odometry_jumps", "empty_scans", "bad_odometry"), 0
        )
        # the processed scans
        self.index: list[int] = []
        self.odom_kept: Array | None = None  # the last processed scan's cleaned odometry
        self.t_kept = 0.0  # ... and its stamp
        self.front: list[Array] = []
        self.prev_scan: tuple[Array, Array] | None = None  # its returns by bearing (referee)
        self.ends_hist: list[Array] = []
        self.hit_hist: list[NDArray[np.bool_]] = []
        self.submaps: list[Submap] = []
        self.active: list[int] = []  # the submaps not yet closed (a long log has thousands)
        self.stats = {"evaluations": 0, **{f"front_{v}": 0 for v in VERDICTS}}
        self.t_match = 0.0
        self.trace: list[list[float]] = []  # [scans of the log done, seconds, resident MB]
        self.back: GraphInline | GraphProcess | None = None  # opened at the first processed scan
        self.pose = np.zeros(3)  # the latest scan's pose
        # map(): the grid of the scans so far, how many it holds, its image, the image's
        # rows and columns to draw again (r0, r1, c0, c1) and those that are known
        self.live: OccupancyGrid | None = None
        self.live_scans = 0
        self.grown = 0  # times the live grid was made larger
        self.image = np.zeros((0, 0), np.uint8)
        self.dirty = self.known_box = np.zeros(4, np.intp)
        # a processed scan's inserts run on this thread while the next scans come in
        self.worker: ThreadPoolExecutor | None = None
        self.pending: Future[None] | None = None
        self.failed: BaseException | None = None  # what an insert raised: the mapper ended

    # ---- per scan ---------------------------------------------------------------------

    def warm_up(self) -> None:
        """Load the compiled kernels a scan needs (from numba's cache: a few hundred ms the
        first time) on a made-up room, then start the graph side (a process's fork, which
        shares the kernels the two sides have in common instead of loading its own), so
        that the first real scans wait for none of it; the run's state and random stream
        are not touched."""
        oc = self.oc
        a = np.linspace(-np.pi, np.pi, 180, endpoint=False)
        ends = np.stack([4.0 * np.cos(a), 3.0 * np.sin(a)], axis=1)
        hit = np.ones(len(a), dtype=np.bool_)
        sm = Submap.start(0, np.zeros(3), oc.submap, self.reach)
        for k in range(2):
            sm.insert(k, np.array([0.05 * k, 0.0, 0.0]), ends, hit)
        pred, step = np.array([0.1, 0.0, 0.0]), np.array([0.05, 0.0, 0.0])
        if self.method != "odometry":
            choose_submap([sm, sm], ends, pred, oc)
            match_scan(sm, ends, pred, step, self.method, oc, np.random.default_rng(0))
        sm.finish(oc.loop.field_sigma)
        self._open()

    def _open(self) -> GraphInline | GraphProcess:
        """The graph side, started the first time it is needed."""
        if self.back is None:
            self.back = open_back(self.cfg)
            self.back.__enter__()
        return self.back

    def add(self, src: Log, j: int) -> bool:
        """Take scan ``j`` of ``src`` as the run's next scan; whether it was processed (its
        pose is then the front-end's, else odometry carried from the last processed one)."""
        try:
            return self._add(src, j)
        except BaseException as exc:
            self.close_under(exc)
            raise

    def _add(self, src: Log, j: int) -> bool:
        if self.failed is not None:
            raise self.failed
        i = self.n
        self.n += 1
        usable, odom = self._check(src, j)
        keep = usable and self._moved(odom, float(src.times[j]))
        if not keep:
            if self.front:
                assert self.odom_kept is not None
                self.pose = geometry.compose(
                    self.front[-1], geometry.relative(self.odom_kept, odom)
                )
            else:
                self.pose = odom.copy()
            return False
        self._process(src, j, i, odom)
        return True

    def _check(self, src: Log, j: int) -> tuple[bool, Array]:
        """check_input for one scan: whether it may be processed, and its cleaned odometry
        (jumps and steps from or to bad odometry replaced by no motion), with the same
        operations in the same order as the whole log's (so the same bits)."""
        oc = self.oc
        o = np.asarray(src.odom[j], dtype=np.float64)
        finite = bool(np.all(np.isfinite(o)))
        raw = np.round(np.where(finite, o, 0.0), 9)
        t = float(src.times[j])
        step = np.zeros(3)
        if self.prev_raw is not None:
            bad = not (finite and self.prev_finite)
            d = geometry.relative(self.prev_raw, raw)
            dt = t - self.prev_t
            dt = max(dt, 0.0) if np.isfinite(dt) else 0.0
            dist = np.hypot(d[0], d[1])
            jump = bool(dist > oc.motion.max_jump and dist > oc.motion.max_speed * dt) and not bad
            self.counts["odometry_jumps"] += int(jump)
            if not (jump or bad):
                step = d
        if finite and self.start is None:
            self.start = raw
        if self.start is not None and self.prev_raw is not None:
            # integrate's cumulative sums, one term at a time
            heading = self.start[2] + self.sum_th
            c, s = np.cos(heading), np.sin(heading)
            self.sum_x += c * step[0] - s * step[1]
            self.sum_y += s * step[0] + c * step[1]
            self.sum_th += step[2]
        back = bool(t < self.latest)
        self.latest = float(np.maximum(self.latest, t))  # as maximum.accumulate: NaN stays
        self.prev_raw, self.prev_finite, self.prev_t = raw, finite, t
        r = src.ranges[j]
        lim = min(oc.scan.max_range, src.max_range)
        with np.errstate(invalid="ignore"):
            empty = int(np.count_nonzero(np.isfinite(r) & (r >= oc.scan.min_range) & (r < lim))) < 3
        self.counts["time_backwards"] += int(back)
        self.counts["empty_scans"] += int(empty)
        self.counts["bad_odometry"] += int(not finite)
        s0 = self.start if self.start is not None else np.zeros(3)
        odom = np.array(
            [s0[0] + self.sum_x, s0[1] + self.sum_y, float(geometry.wrap(s0[2] + self.sum_th))]
        )
        return (not back and not empty and finite), odom

    def _moved(self, odom: Array, t: float) -> bool:
        """The motion filter: the first usable scan, then each after enough motion."""
        if self.odom_kept is None:
            return True
        mc = self.oc.motion
        d = geometry.relative(self.odom_kept, odom)
        return bool(
            np.hypot(d[0], d[1]) >= mc.min_travel
            or abs(d[2]) >= mc.min_turn
            or t - self.t_kept >= mc.max_interval
        )

    def _process(self, src: Log, j: int, i: int, odom: Array) -> None:
        oc = self.oc
        k = len(self.index)
        back = self._open()
        full = scan_points(src, j, oc)
        pts = thin(full, oc.scan.max_points)
        if self.method == "lbgaom":
            prims = line_points(src, np.array([j], dtype=np.intp), 2 * oc.submap.resolution)[0]
            if len(prims) >= 8:
                pts = thin(prims, oc.scan.max_points)
        cov = None  # the front-end edge's covariance (None: the constant odometry noise)
        if k == 0:
            F = odom.copy()
        else:
            assert self.odom_kept is not None
            raw = geometry.relative(self.odom_kept, odom)
            step = raw if self.calib is None else self.calib.correct(raw)
            F = geometry.compose(self.front[-1], step)
            if oc.front.covariance == "match":
                cov = odometry_cov(step, oc.motion.odom_noise)  # unless a match says more
            self._settle()  # the last scan's inserts: the submaps are read from here on
            active = [self.submaps[n] for n in self.active]
            if self.method != "odometry" and active and len(pts) >= 3:
                ta = time.perf_counter()
                sm = choose_submap(active, pts, F, oc)
                pred = sm.to_local(F)
                fm = match_scan(sm, pts, pred, step, self.method, oc, self.rng)
                if oc.front.check and oc.front.referee and self.prev_scan is not None:
                    prev_local = sm.to_local(self.front[-1])
                    fm = referee(
                        fm, full, self.prev_scan, prev_local, pred, step, src.laser_pose, oc
                    )
                F = geometry.compose(sm.anchor_pose, fm.local)
                if self.calib is not None and fm.scan_cov is not None:
                    self.calib.observe(
                        raw,
                        geometry.relative(self.front[-1], F),
                        to_local(fm.scan_cov, self.front[-1][2] - sm.anchor_pose[2]),
                    )
                if oc.front.covariance == "match":
                    cov = to_local(fm.cov, float(fm.local[2]))
                self.stats["evaluations"] += fm.evaluations
                self.stats[f"front_{fm.verdict}"] += 1
                self.t_match += time.perf_counter() - ta
        self.index.append(i)
        if oc.front.referee:
            self.prev_scan = by_bearing(full, src.laser_pose)
        self.odom_kept, self.t_kept = odom, float(src.times[j])
        self.front.append(F)
        self.pose = F
        if isinstance(back, GraphProcess):  # the pose is out; the rest overlaps what comes next
            if self.worker is None:
                self.worker = ThreadPoolExecutor(1, thread_name_prefix=INSERTS_THREAD)
            self.pending = self.worker.submit(self._insert, src, j, i, k, F, cov, pts, back)
        else:  # one core: nothing to overlap with
            self._insert(src, j, i, k, F, cov, pts, back)
        if self.progress is not None:
            self.progress(
                i + 1,
                {
                    "total": self.total,
                    "processed": k + 1,
                    "loops": back.loops,
                    "scans_per_s": (i + 1) / (time.perf_counter() - self.t0),
                },
            )

    def _insert(
        self,
        src: Log,
        j: int,
        i: int,
        k: int,
        F: Array,
        cov: Array | None,
        pts: Array,
        back: GraphInline | GraphProcess,
    ) -> None:
        """What processed scan ``k`` (scan ``j`` of ``src``, the run's ``i``) does after its
        pose is known: the submaps (one started, the scan inserted, the full ones closed)
        and its step to the graph side. Nothing of it is read before the next scan's
        match, which waits for it (:meth:`_settle`)."""
        oc, cfg = self.oc, self.cfg
        started = k % self.N == 0
        if started:
            self.submaps.append(Submap.start(k, F, oc.submap, self.reach))
            self.active.append(len(self.submaps) - 1)
        ends, is_hit = beam_ends(src, j, oc.scan.min_range, oc.scan.max_range, cfg.grid.free_range)
        self.ends_hist.append(ends)
        self.hit_hist.append(is_hit)
        finished = []
        for n in self.active:
            sm = self.submaps[n]
            sm.insert(k, F, ends, is_hit)
            if len(sm.nodes) >= 2 * self.N:
                sm.close()  # its fields are the graph side's to make
                finished.append((n, sm))
        if finished:
            self.active = [n for n in self.active if not self.submaps[n].finished]
        back.send(Step(k, F, cov, pts, started, finished))
        for _, sm in finished:  # the graph side has what it needs of their fields
            sm.release()
        if k % TRACE_EVERY == 0:
            give_back()
            self.trace.append(
                [
                    i + 1,
                    round(time.perf_counter() - self.t0, 3),
                    round(rss_mb() + back.memory_mb, 1),
                ]
            )

    def _settle(self) -> None:
        """Wait for the last processed scan's :meth:`_insert`; what it raised ends the
        mapper (closed, and every later call raises it again)."""
        if self.failed is not None:
            raise self.failed
        f, self.pending = self.pending, None
        if f is not None and (exc := f.exception()) is not None:
            self.failed = exc
            self.close()
            raise exc

    # ---- during a run -----------------------------------------------------------------

    @property
    def loops(self) -> int:
        """Loop closures the graph side has accepted so far."""
        return 0 if self.back is None else self.back.loops

    def closures_since(self, n: int) -> tuple[int, list[tuple[int, int, bool]]]:
        """How many loop closures the graph side has entered, and those after its first
        ``n``: (processed scan i, processed scan k, injected by the faults)."""
        return (0, []) if self.back is None else self.back.closures_since(n)

    def map_grid(self) -> OccupancyGrid | None:
        """The occupancy counts of every processed scan at its front-end pose, brought up to
        date with the scans since the last call (None before the first processed scan)."""
        g = self.cfg.grid
        self._settle()
        for k in range(self.live_scans, len(self.front)):
            F = self.front[k]
            ends, hit = self.ends_hist[k][:: g.beam_stride], self.hit_hist[k][:: g.beam_stride]
            world = geometry.transform_points(F, ends)
            sensor = geometry.transform_points(F, self.laser.pose[None, :2])
            here = np.vstack([world, sensor])  # the scan's ends, then the laser
            self._hold(here)
            assert self.live is not None
            cells = self.live.to_cells(here)
            lo, hi = np.floor(cells.min(0)).astype(int), np.floor(cells.max(0)).astype(int)
            d = self.dirty
            self.dirty = np.array(
                [min(d[0], lo[1]), max(d[1], hi[1] + 1), min(d[2], lo[0]), max(d[3], hi[0] + 1)]
            )
            cast_scans(self.live.hits, self.live.misses, cells[-1:], cells[None, :-1], hit[None])
            self.live_scans = k + 1  # cast once, even when a later scan's grid fails
        return self.live

    def _hold(self, pts: Array) -> None:
        """Grow the live grid (by :data:`MAP_PAD` more than needed) to hold ``pts``."""
        res = self.cfg.grid.resolution
        lo, hi = pts.min(0), pts.max(0)
        g = self.live
        if g is not None:
            rows, cols = g.hits.shape
            top = g.origin + np.array([cols, rows]) * res
            if np.all(lo >= g.origin) and np.all(hi < top):
                return
            lo, hi = np.minimum(lo, g.origin), np.maximum(hi, top)
        lo = np.floor((lo - MAP_PAD) / res) * res
        shape = np.ceil((hi + MAP_PAD - lo) / res).astype(int)
        hits, misses = empty_counts((int(shape[1]), int(shape[0])))
        image = np.full(hits.shape, UNKNOWN, np.uint8)
        if g is None:
            self.dirty = np.array([hits.shape[0], 0, hits.shape[1], 0])
            self.known_box = self.dirty.copy()
        else:  # what is drawn moves with the counts
            r0, c0 = np.round((g.origin - lo) / res).astype(int)[::-1]
            rows, cols = g.hits.shape
            hits[r0 : r0 + rows, c0 : c0 + cols] = g.hits
            misses[r0 : r0 + rows, c0 : c0 + cols] = g.misses
            image[r0 : r0 + rows, c0 : c0 + cols] = self.image
            self.dirty = self.dirty + np.array([r0, r0, c0, c0])
            self.known_box = self.known_box + np.array([r0, r0, c0, c0])
        self.live = OccupancyGrid(hits, misses, res, lo)
        self.image = image
        self.grown += g is not None

    def map(self) -> MapImage | None:
        """The current map (front-end poses) as a map_server image cropped to what is known,
        None before any scan: each call casts only the scans since the last and draws only
        the rows and columns they touched."""
        grid = self.map_grid()
        if grid is None:
            return None
        r0, r1, c0, c1 = np.clip(self.dirty, 0, np.repeat(grid.hits.shape, 2))
        if r1 > r0 and c1 > c0:
            part = OccupancyGrid(
                grid.hits[r0:r1, c0:c1], grid.misses[r0:r1, c0:c1], grid.resolution, grid.origin
            )
            self.image[r0:r1, c0:c1] = part.to_image(self.cfg.grid).data
            known = part.known
            if known.any():
                rows, cols = np.flatnonzero(known.any(1)), np.flatnonzero(known.any(0))
                kb = self.known_box
                self.known_box = np.array(
                    [
                        min(kb[0], r0 + rows[0]),
                        max(kb[1], r0 + rows[-1] + 1),
                        min(kb[2], c0 + cols[0]),
                        max(kb[3], c0 + cols[-1] + 1),
                    ]
                )
        self.dirty = np.array([grid.hits.shape[0], 0, grid.hits.shape[1], 0])
        a, b, c, d = self.known_box
        if b <= a or d <= c:
            return None
        origin = grid.origin + np.array([c, a]) * grid.resolution
        return MapImage(self.image[a:b, c:d].copy(), float(grid.resolution), origin)

    def close(self) -> BaseException | None:
        """End the graph side (its process, if it has one) and the inserts' thread without
        finishing. Returns what the last scan's inserts raised if nobody has seen it yet
        (an error of theirs found before the closing began, not one the closing caused)."""
        f, self.pending = self.pending, None
        unseen = f.exception() if f is not None and f.done() else None
        back, self.back = self.back, None
        if back is not None:
            # first, so that inserts waiting on the pipe to the graph process stop waiting
            back.__exit__(None, None, None)
        on_it = threading.current_thread().name.startswith(INSERTS_THREAD)  # a finalizer
        if f is not None and not on_it:
            f.exception()  # the inserts ended (an error of the closing's own is no news)
        self._end_inserts(wait=not on_it)
        return unseen

    def close_under(self, exc: BaseException) -> None:
        """:meth:`close` while ``exc`` is raised: it stays the error, and an error of the
        last scan's inserts that nobody has seen goes with it as a note."""
        unseen = self.close()
        if unseen is not None and unseen is not exc:
            exc.add_note(f"and the last scan's inserts had raised: {unseen!r}")

    def _end_inserts(self, wait: bool = True) -> None:
        """The inserts' thread ended (a new run of scans would start another)."""
        worker, self.worker = self.worker, None
        if worker is not None:
            worker.shutdown(wait=wait)

    # ---- the end ----------------------------------------------------------------------

    def finish(self, log: Log) -> tuple[Array, OnlineRun]:
        """Poses for every scan of the run (``log``: all of them, in the order they came)
        and what the run did: the graph's batch optimisation, then the final passes."""
        if len(log) != self.n:
            raise ValueError(f"the run had {self.n} scans, the log {len(log)}")
        self._settle()  # what the last scan's inserts raised ends the run here
        self._end_inserts()
        oc = self.oc
        chk = check_input(log, oc)
        if not self.index:
            self.close()
            return chk.odom.copy(), OnlineRun(
                0,
                0,
                new_stats(),
                online_s=time.perf_counter() - self.t0,
                input=chk.counts,
                warnings=chk.warnings(),
            )
        index = np.asarray(self.index, dtype=np.intp)
        back, self.back = self.back, None
        assert back is not None
        tb = time.perf_counter()
        try:
            out = back.end()
        finally:
            back.__exit__(None, None, None)
        stats = {**self.stats, **out.stats, "smooth_edges": 0}
        # the submaps still open are read by nothing from here on: their grids (two of
        # 80 m at 5 cm, 60 MB) would otherwise stay through every final pass
        n_submaps = len(self.submaps)
        self.submaps, self.active = [], []
        poses, stats["smooth_edges"] = self._final_poses(log, chk, index, out.nodes)
        poses, health, repaired = self._health(log, poses, index)
        return poses, OnlineRun(
            len(index),
            n_submaps,
            stats,
            match_s=self.t_match,
            loop_s=out.loop_s,
            loop_search_s=out.search_s,
            loop_wait_s=out.wait_s,
            worker_memory_mb=round(out.memory_mb, 1),
            backend_s=time.perf_counter() - tb,
            batch_s=out.batch_s,
            online_s=time.perf_counter() - self.t0,
            input=chk.counts,
            warnings=chk.warnings()
            + _recoveries(out.recoveries)
            + repaired
            + (
                [f"the map is likely broken: {'; '.join(health['reasons'])}"]
                if health is not None and health["verdict"] == "broken"
                else []
            ),
            health=health,
            trace=self.trace,
            faults=out.faults,
            odometry_calibration=None if self.calib is None else self.calib.report(),
            backend_recoveries=out.recoveries,
            closures=[
                (int(index[i]), int(index[k]), int(index[n]), f) for i, k, n, f in out.closures
            ],
        )

    def _final_poses(
        self, log: Log, chk: Any, index: NDArray[np.intp], nodes: Array
    ) -> tuple[Array, int]:
        """Every scan's pose from the graph's ``nodes`` (the processed scans ``index``):
        the final re-match, the skipped scans matched on its field, the smoothing; with
        the number of the smoothing's ICP edges."""
        oc, method = self.oc, self.method
        ends_hist, hit_hist = self.ends_hist, self.hit_hist
        # the graph's poses, smooth along the scans: what the smoothing's ICP starts from
        before = interpolate_poses(chk.odom, log.times, index, nodes)
        final: list[TiledField] = []
        w = oc.final.prior
        w_xy = w / (2 * oc.backend.odom_sigma_xy**2)
        w_th = w / (2 * oc.backend.odom_sigma_theta**2)
        check = final_check(oc) if oc.final.check else None
        give_back()  # each final pass on what the main loop left, not on its freed leftovers
        if oc.final.rounds and method != "odometry":
            nodes = rematch(
                nodes,
                ends_hist,
                hit_hist,
                res=oc.submap.resolution,
                sigma=oc.final.sigma,
                w_xy=w_xy,
                w_th=w_th,
                iterations=oc.match.refine_iterations,
                rounds=oc.final.rounds,
                extra=final.append if oc.final.skipped else None,
                centroids=oc.final.centroids,
                check=check,
            )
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
        final.clear()  # each pass's arrays dropped before the next pass makes its own
        pts = []
        edges = 0
        if oc.smooth.enabled and method != "odometry":
            give_back()
            use = np.flatnonzero(chk.usable)
            pts = [
                scan_points(log, int(i), oc) if chk.usable[i] else np.zeros((0, 2))
                for i in range(len(log))
            ]
            found = along(before, pts, log.laser_pose, use, kappa=oc.match.kappa)
            pts = []  # not needed by the optimisation, which sets the phase's peak memory
            sigmas = np.array([oc.smooth.sigma_xy] * 2 + [oc.smooth.sigma_theta])
            poses, edges = smooth(poses, found, use, prior_sigmas=sigmas), len(found)
        return poses, edges

    def _health(
        self, log: Log, poses: Array, index: NDArray[np.intp]
    ) -> tuple[Array, dict[str, Any] | None, list[str]]:
        """The run's health from its final ``poses`` (None when not checked), the poses
        with a misplaced end moved back when that mends the map, and the warnings saying
        so."""
        oc, method = self.oc, self.method
        if not oc.health.enabled or method == "odometry":
            return poses, None, []
        ends_hist, hit_hist = self.ends_hist, self.hit_hist
        give_back()
        th = time.perf_counter()
        points = ScanPoints(log, index, oc)  # the few regions' scans the check reads
        rng = Streams(self.cfg.seed).rng("health")
        got = assess(poses[index], ends_hist, hit_hist, points, index, oc, method, rng)
        tried = None
        if oc.health.repair:
            # the repaired map judged again with the same stream's next draws
            poses, got, tried = mend(
                poses, index, ends_hist, hit_hist, points, oc=oc, method=method, rng=rng, health=got
            )
        repaired = []
        if tried is not None and tried["kept"]:
            lo, hi = tried["scans"]
            repaired.append(
                f"scans {lo}-{hi} moved as one piece {tried['offset_m']:.2f} m / "
                f"{tried['offset_deg']:.1f} deg, where the rest of the map has them "
                f"({'; '.join(tried['reasons_before'])})"
            )
        health = {
            **got.to_dict(),
            "repaired": [] if tried is None else [tried],
            "seconds": round(time.perf_counter() - th, 3),
        }
        return poses, health, repaired
