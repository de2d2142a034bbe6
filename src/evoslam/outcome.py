"""What a run reports, as typed objects: :class:`RunMetrics` (the run as a whole) with what
its pipeline did (:class:`OnlineRun` or :class:`PathSearch`) and, when a truth is known,
:class:`TruthMetrics`. ``to_dict()`` gives each as the results folder's ``metrics.json``
holds it (one flat table of the run, the pipeline's figures among it; see docs/usage.md)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any


@dataclass(frozen=True)
class TrajectoryError:
    """An estimate against the true trajectory, after the best rigid alignment [m, °]."""

    ate_rmse: float
    ate_mean: float
    ate_max: float
    rpe_trans_mean: float
    rpe_rot_mean: float
    matched: int  # poses matched to the truth by time


@dataclass(frozen=True)
class MapQuality:
    """The map's occupied cells against the true map's surface cells."""

    map_precision: float
    map_recall: float
    map_iou: float


@dataclass
class TruthMetrics:
    """An estimate against the truth: its trajectory, its map, the truth files used."""

    trajectory: TrajectoryError | None = None
    map: MapQuality | None = None
    files: dict[str, str] | None = None

    @property
    def ate_rmse(self) -> float | None:
        return None if self.trajectory is None else self.trajectory.ate_rmse

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.trajectory is not None:
            out.update(asdict(self.trajectory))
        if self.map is not None:
            out.update(asdict(self.map))
        if self.files is not None:
            out["files"] = dict(self.files)
        return out


@dataclass
class PathSearch:
    """What the path pipeline's optimiser did."""

    fitness: dict[str, float]  # the best path's fitness and its terms
    fitness_odometry: dict[str, float]  # raw odometry's
    layer: int | None  # the grid fitness' layer (None: LBGAOM's lines)
    evaluations: int
    segments: int
    genes: int
    optimise_s: float
    ms_per_evaluation: float
    primitives_per_evaluation: float  # cells or line primitives one evaluation scores
    line_segments: int | None = None  # LBGAOM: the segments the log's scans gave ...
    scans_without_lines: int | None = None  # ... and the scans that gave none

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if v is not None}


@dataclass
class OnlineRun:
    """What the online pipeline did: counts, times, what the input held."""

    processed_scans: int
    submaps: int
    counts: dict[str, int]  # evaluations, loop searches and closures, front-end verdicts, ...
    match_s: float = 0.0  # front-end matching [s]
    loop_s: float = 0.0  # loop closure: preparing, searching, entering [s] ...
    loop_search_s: float = 0.0  # ... of which searching [s]
    loop_wait_s: float = 0.0  # the front-end waiting for a forked graph side [s]
    worker_memory_mb: float = 0.0  # what a forked graph side added to the memory [MB]
    backend_s: float = 0.0  # from the last scan to the end: batch, final passes, smoothing [s]
    batch_s: float = 0.0  # the final batch optimisation [s]
    online_s: float = 0.0  # the whole pipeline [s]
    input: dict[str, int] = field(default_factory=dict)  # what the input check counted
    warnings: list[str] = field(default_factory=list)  # about the input, for the user
    trace: list[list[float]] = field(default_factory=list)  # [scans done, s, resident MB]
    faults: dict[str, Any] | None = None  # what the injected false loops met
    backend_recoveries: list[str] = field(default_factory=list)  # what the graph recovered from
    health: dict[str, Any] | None = None  # the run's own verdict on its map (online.health)
    # odometry's systematic errors as the matches measured them (None: not calibrated)
    odometry_calibration: dict[str, float] | None = None
    # the closures the graph took: (scan i, scan k, the scan being processed when it entered,
    # injected by the faults); for a replay (evoslam.io.mcap_writer), not in metrics.json
    closures: list[tuple[int, int, int, bool]] = field(default_factory=list)

    @property
    def loops_accepted(self) -> int:
        return self.counts.get("loops_accepted", 0)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        counts, _, _ = d.pop("counts"), d.pop("faults"), d.pop("closures")
        for k in ("odometry_calibration", "health"):
            if d[k] is None:
                del d[k]
        head = {k: d.pop(k) for k in ("processed_scans", "submaps")}
        return {**head, **counts, **d}


@dataclass
class Replay:
    """A replay at the log's own pace (``rate`` times faster): each scan's latency, from
    its arrival (its stamp on the replay's clock) to its pose, and the scans dropped
    because a newer one had arrived before the mapper was free for them."""

    rate: float
    scans: int  # the scans that arrived
    skipped: int  # of which dropped
    p50_ms: float  # arrival to pose, waits behind earlier scans included
    p99_ms: float
    max_ms: float
    late: int  # scans whose pose came after the next scan's arrival
    add_p50_ms: float  # the mapper's own time per scan (Mapper.add)
    add_p99_ms: float
    add_max_ms: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class RunMetrics:
    """One run of one log: what it ran on, what it cost, what its pipeline did and, with a
    truth, how close it came."""

    method: str
    pipeline: str
    log: str
    scans: int
    beams: int
    poses: int
    log_duration_s: float
    estimate_s: float
    threads: int
    wall_s: float
    map_cells: list[int]
    map_occupied_cells: int
    peak_memory_mb: float
    search: OnlineRun | PathSearch | None = None  # None: raw odometry on the path pipeline
    faults: dict[str, Any] | None = None  # the faults injected, and what they met
    truth: TruthMetrics | None = None
    truth_odometry: TruthMetrics | None = None  # raw odometry's, for comparison
    realtime: Replay | None = None  # a replay at the log's pace (evoslam run --realtime)

    @property
    def online(self) -> OnlineRun | None:
        return self.search if isinstance(self.search, OnlineRun) else None

    @property
    def path(self) -> PathSearch | None:
        return self.search if isinstance(self.search, PathSearch) else None

    @property
    def warnings(self) -> list[str]:
        return self.online.warnings if self.online is not None else []

    def to_dict(self) -> dict[str, Any]:
        """The ``metrics.json`` layout."""
        # the run's own figures as they are (asdict would deep-copy the search's trace and
        # the truths only for them to be dropped); the parts write their own
        parts = ("search", "faults", "truth", "truth_odometry", "realtime", "peak_memory_mb")
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in parts}
        d["map_cells"] = list(self.map_cells)
        if self.search is not None:
            d.update(self.search.to_dict())
        if self.faults is not None:
            d["faults"] = self.faults
        if self.truth is not None:
            d["truth"] = self.truth.to_dict()
        if self.truth_odometry is not None:
            d["truth_odometry"] = self.truth_odometry.to_dict()
        if self.realtime is not None:
            d["realtime"] = self.realtime.to_dict()
        d["peak_memory_mb"] = self.peak_memory_mb
        return d
