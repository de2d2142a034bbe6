"""The Python API: what ``evoslam run`` does, as three functions and a result, and the
same pipeline fed one scan at a time (:class:`Mapper`).

    import evoslam

    log = evoslam.load_log("intel.clf.gz")            # a CARMEN log or a ROS bag
    result = evoslam.slam(log, {"seed": 2, "online": {"loop": {"every": 2}}})
    result.poses                                        # (N, 3): x, y, θ of every scan
    result.map                                          # the occupancy map (MapImage)
    result.metrics.online.counts["loops_accepted"]      # typed: evoslam.outcome
    result.save("results/intel")                        # the results folder, whole or not at all

A robot's scans as they arrive (``laser``: an :class:`evoslam.Laser`; the adapters of
:mod:`evoslam.io.ros_msgs` make them from ROS messages):

    with evoslam.Mapper({"seed": 1}, laser=laser) as mapper:
        for stamp, ranges, odometry in scans:
            pose = mapper.add(stamp, ranges, odometry)  # x, y, θ of this scan, at once
        image = mapper.map()                              # the map so far (MapImage)
        result = mapper.finish()                          # what slam() returns

Settings are a :class:`~evoslam.config.RunConfig`, a dict of its sections, or a TOML file
(as ``--config``); the command line builds them the same way and runs the same steps:
:func:`evoslam.run.steps.check_ready`, :func:`evoslam.run.steps.run`,
:func:`evoslam.run.write.write_results`.
"""

from __future__ import annotations

import math
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evoslam import faults, parallel
from evoslam.config import RunConfig, deep_update, load_config, read_toml
from evoslam.config.base import drop_none
from evoslam.config.flags import overrides, unread
from evoslam.config.methods import refuse_unused, unused_settings
from evoslam.errors import ConfigError, InputError
from evoslam.io.mapfile import MapImage
from evoslam.limits import MAX_ANGLE, MAX_COORD, MAX_READING, MAX_TIME
from evoslam.log import Log, pad_rows
from evoslam.online.mapper import Laser, OnlineMapper
from evoslam.outcome import Replay, RunMetrics
from evoslam.run.steps import Progress, RunOutput, check_ready, measure, run
from evoslam.run.truth import Truth, find_truth

Settings = RunConfig | dict[str, Any] | str | Path | None


def settings(
    config: Settings = None,
    flags: dict[str, Any] | None = None,
    sections: dict[str, Any] | None = None,
) -> RunConfig:
    """A run's settings from a RunConfig (as it is), a dict of sections or a TOML file
    (defaults for whatever it leaves out), or the defaults (None); ``flags``: ``evoslam
    run``'s setting flags on top (name: value, None where not given; the table
    :data:`evoslam.config.flags.RUN_FLAGS`) and ``sections`` (settings every run reads,
    such as the command's ``log`` options). Settings the run would ignore are refused,
    naming each one: the flags, and a file's or a dict's that differ from their defaults
    (a results folder's own config.toml passes)."""
    given = {k: v for k, v in (flags or {}).items() if v is not None}
    over = deep_update(drop_none(sections or {}), overrides(given))
    if isinstance(config, RunConfig):
        if given or sections:
            raise ConfigError("flags go on a settings file, a dict or the defaults")
        return config
    if config is None:
        cfg, data, where = load_config(RunConfig, None, over), {}, ""
    elif isinstance(config, dict):
        cfg = load_config(RunConfig, None, deep_update(config, over))
        data, where = config, "settings"
    elif isinstance(config, str | Path):
        cfg = load_config(RunConfig, config, over)
        data, where = read_toml(config), str(config)
    else:
        raise ConfigError(
            f"settings must be a RunConfig, a dict or a TOML file's path, not "
            f"{type(config).__name__}"
        )
    refuse_unused(
        cfg, [*unread(cfg, given), *(f"{where}: {k}" for k in unused_settings(cfg, data))]
    )
    return cfg


def load_log(path: str | Path, config: Settings = None) -> Log:
    """A log file (CARMEN, plain or gzipped, or a ROS 1/2 bag), or a standard log's name
    once ``evoslam data get NAME`` cached it, with the ``[log]`` settings of ``config``
    (which laser, topics, beam convention, maximum range)."""
    from evoslam.datasets import resolve_log
    from evoslam.io import read_log

    return read_log(resolve_log(Path(path)), **settings(config).log.model_dump())


@dataclass
class Result:
    """A run's poses, map and metrics, with what it ran on; :meth:`save` writes the results
    folder ``evoslam run`` writes."""

    log: Log
    config: RunConfig
    output: RunOutput
    truth: Truth | None = None
    inputs: list[Path] = field(default_factory=list)  # files the folder must not hold

    @property
    def poses(self) -> NDArray[np.float64]:
        return self.output.poses

    @property
    def map(self) -> MapImage:
        return self.output.image

    @property
    def metrics(self) -> RunMetrics:
        return self.output.metrics

    @property
    def history(self) -> list[dict[str, Any]]:
        """The path search's best, mean and worst fitness per generation (path pipeline)."""
        return self.output.history

    def write(self, folder: str | Path) -> None:
        """Write the results' files into an existing ``folder``, as they are (see
        :meth:`save` for a folder that appears whole or not at all)."""
        from evoslam.run.write import write_results

        folder = Path(folder)
        if not folder.is_dir():  # checked before any file is written
            raise InputError(
                "is not an existing folder: Result.write writes into one "
                "(Result.save makes its folder)",
                folder,
            )
        write_results(folder, self.log, self.output, self.config, self.truth)

    def save(self, folder: str | Path | None = None) -> Path:
        """Write the results folder ``folder`` (default ``results/<UTC time>``) in one step:
        it appears whole, or an old one stays; returns its path."""
        from evoslam.results import default_out, results_folder

        final = Path(folder) if folder is not None else default_out()
        with results_folder(final, inputs=self.inputs) as tmp:
            self.write(tmp)
        return final


def slam(
    log: Log | str | Path,
    config: Settings = None,
    truth: Truth | None = None,
    progress: Progress | None = None,
) -> Result:
    """Estimate every scan's pose, map the log and measure the run (against ``truth``; for a
    log given by its path, the simulator's truth files beside it are found as the command
    line finds them). The log and the settings are checked before any work."""
    cfg = settings(config)
    inputs: list[Path] = []
    if isinstance(log, Log):
        if log.source and Path(log.source).exists():  # save() must not replace its folder
            inputs.append(Path(log.source))
    elif isinstance(log, str | Path):
        from evoslam.datasets import resolve_log

        path = resolve_log(Path(log))
        inputs.append(path)
        if truth is None:
            truth = find_truth(path)
        log = load_log(path, cfg)
    else:
        raise ConfigError(f"log must be a Log or a log file's path, not {type(log).__name__}")
    check_ready(log, cfg)
    out = run(log, cfg, truth if truth else None, progress)
    return Result(log, cfg, out, truth if truth else None, inputs)


MAX_BEAMS = 100_000  # readings of one scan: more is no laser's
MAX_LAG = 1.0  # [s of the log] a replayed scan waits at most this long for the mapper


def check_laser(laser: Laser) -> Laser:
    """``laser`` as float arrays, or a ConfigError saying what is wrong with it."""
    if not isinstance(laser, Laser):
        raise ConfigError(f"laser must be an evoslam.Laser, not {type(laser).__name__}")
    a = np.array(laser.angles, dtype=np.float64)  # copies: the caller may reuse its arrays
    pose = np.array(laser.pose, dtype=np.float64)
    if a.ndim != 1 or not 1 <= len(a) <= MAX_BEAMS:
        raise ConfigError(
            f"laser.angles has shape {a.shape}, expected one angle per beam, 1 to {MAX_BEAMS:,}"
        )
    if not np.all(np.isfinite(a)) or np.abs(a).max() > 2 * math.pi:
        raise ConfigError("laser.angles must be finite angles within ±2π rad")
    mr = float(laser.max_range)
    if not (0 < mr <= MAX_READING or mr == math.inf):
        raise ConfigError(
            f"laser.max_range is {mr}, expected a range in (0, {MAX_READING:g}] m "
            "(inf: the laser marks no reading as a no-return)"
        )
    if pose.shape != (3,) or not np.all(np.isfinite(pose)) or np.abs(pose[:2]).max() > 100:
        raise ConfigError(
            f"laser.pose is {pose.tolist()}, expected x, y [m] within 100 m of the robot, θ [rad]"
        )
    return Laser(a, mr, pose, bool(laser.varying_beams))


def check_scan(
    laser: Laser, where: str, stamp: Any, ranges: Any, odometry: Any, angles: Any = None
) -> tuple[float, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """One scan as a robot hands it over, checked: (time, ranges with +inf at the laser's
    range, the beams' angles, odometry), or an InputError naming ``where`` and what was
    expected. Copies: a robot may reuse its buffers."""
    t = float(stamp)
    if not (math.isfinite(t) and abs(t) <= MAX_TIME):
        raise InputError(f"{where}: the stamp is {t}, expected a time within {MAX_TIME:g} s")
    a = laser.angles if angles is None else np.array(angles, dtype=np.float64)
    if angles is not None and (a.ndim != 1 or not 1 <= len(a) <= MAX_BEAMS):
        raise InputError(f"{where}: angles of shape {a.shape}, expected 1 to {MAX_BEAMS:,}")
    if angles is not None and (not np.all(np.isfinite(a)) or np.abs(a).max() > 2 * math.pi):
        raise InputError(f"{where}: angles must be finite angles within ±2π rad")
    r = np.array(ranges, dtype=np.float64, copy=True)
    if r.shape != a.shape:
        raise InputError(
            f"{where}: {r.size} ranges of shape {r.shape}, expected one per beam: {a.shape}"
        )
    bad = ~np.isnan(r) & ((r < 0) | ((r > MAX_READING) & np.isfinite(r)) | (r == -np.inf))
    if bad.any():
        raise InputError(
            f"{where}: range {r[bad][0]} at beam {int(np.argmax(bad))}, expected NaN, +inf or "
            f"a range in [0, {MAX_READING:g}] m"
        )
    if math.isfinite(laser.max_range):
        r[r == np.inf] = laser.max_range
    o = np.array(odometry, dtype=np.float64)
    if o.shape != (3,):
        raise InputError(f"{where}: odometry of shape {o.shape}, expected x, y, θ")
    if np.isfinite(o).all() and (np.abs(o[:2]).max() > MAX_COORD or abs(o[2]) > MAX_ANGLE):
        raise InputError(
            f"{where}: odometry {o.tolist()} beyond {MAX_COORD:g} m / {MAX_ANGLE:g} rad"
        )
    return t, r, a, o


class Mapper:
    """The online pipeline fed one scan at a time, as a robot's scans arrive.

    ``add`` places each scan at once (the front-end's pose: the graph's loop corrections
    come with ``finish``), ``map`` draws the map so far, ``finish`` runs the final passes
    and returns what :func:`slam` returns for the same scans — the same poses, bit for
    bit. A context manager: leaving it without ``finish`` ends the graph process."""

    def __init__(
        self, config: Settings = None, laser: Laser | None = None, name: str = "mapper"
    ) -> None:
        cfg = settings(config)
        if cfg.pipeline != "online":
            raise ConfigError("a Mapper runs the online pipeline, not the path pipeline")
        if faults.active(cfg.faults):
            raise ConfigError(
                "[faults] are injected into a whole log: run it with evoslam.slam or "
                "evoslam run, not a Mapper"
            )
        if laser is None:
            raise ConfigError("a Mapper needs laser=evoslam.Laser(angles, max_range, pose)")
        self.laser = check_laser(laser)
        self.config = cfg
        self.name = name
        self._t0 = time.perf_counter()
        self._threads = parallel.set_threads(cfg.threads)
        self._m = OnlineMapper(cfg, self.laser)
        # the graph process ends with this object even when nobody closes it
        self._finalizer = weakref.finalize(self, self._m.close)
        try:
            self._m.warm_up()
        except BaseException:
            self._m.close()
            raise
        self._times: list[float] = []
        self._ranges: list[NDArray[np.float64]] = []
        self._angles: list[NDArray[np.float64] | None] = []
        self._odom: list[NDArray[np.float64]] = []
        self._poses: list[NDArray[np.float64]] = []
        self._done = False

    def __enter__(self) -> Mapper:
        return self

    def __exit__(self, kind: object, exc: BaseException | None, tb: object) -> None:
        if exc is None:
            self.close()
        else:
            self._close_under(exc)

    def _close_under(self, exc: BaseException) -> None:
        """Close while ``exc`` is raised: it stays the error."""
        self._m.close_under(exc)
        self._done = True

    def _check_open(self) -> None:
        if self._done:
            raise ConfigError(
                "this Mapper has finished (or was closed, or stopped at an error): start a new one"
            )

    def close(self) -> None:
        """End the graph side without finishing (``finish`` also ends it); raises what the
        last scan's inserts raised, if no call has raised it yet."""
        unseen = self._m.close()
        self._done = True
        if unseen is not None:
            raise unseen

    def add(
        self,
        stamp: float,
        ranges: Any,
        odometry: Any,
        angles: Any = None,
    ) -> NDArray[np.float64]:
        """Take one scan: its time [s], its ranges [m] (one per beam of the laser, or of
        ``angles`` when this scan has its own; NaN: no reading, +inf or at least
        ``max_range``: no return), the robot's odometry pose (x, y, θ) at that time.
        Returns the scan's pose (x, y, θ)."""
        self._check_open()
        t, r, a, o = check_scan(
            self.laser, f"{self.name}, scan {len(self._times)}", stamp, ranges, odometry, angles
        )
        one = Log(
            np.array([t]),
            r[None],
            a if angles is None else a[None],
            o[None],
            self.laser.max_range,
            self.laser.pose,
            source=self.name,
        )
        try:
            self._m.add(one, 0)
        except BaseException:  # the graph side is gone with it: nothing more can be added
            self._done = True
            raise
        self._times.append(t)
        self._ranges.append(r)
        self._angles.append(None if angles is None else a)
        self._odom.append(o)
        self._poses.append(self._m.pose.copy())
        return self._m.pose.copy()

    @property
    def pose(self) -> NDArray[np.float64]:
        """The latest scan's pose (x, y, θ)."""
        return self._m.pose.copy()

    @property
    def loops(self) -> int:
        """Loop closures accepted so far."""
        return self._m.loops

    def trajectory(self) -> NDArray[np.float64]:
        """Every scan's pose so far (N, 3), as ``add`` returned them."""
        return np.array(self._poses).reshape(-1, 3)

    def map(self) -> MapImage | None:
        """The map so far (scans at the poses ``add`` returned; None before the first scan
        is processed): each call casts only the scans since the last."""
        try:
            return self._m.map()
        except BaseException:  # a scan's inserts failed: the Mapper has ended
            self._done = True
            raise

    def log(self) -> Log:
        """The scans so far as one log."""
        if not self._times:
            raise InputError(f"{self.name}: no scans")
        if any(x is not None for x in self._angles):
            rows = [self.laser.angles if x is None else x for x in self._angles]
            ranges, angles = pad_rows(self._ranges), pad_rows(rows)
        else:
            ranges, angles = np.stack(self._ranges), self.laser.angles
        return Log(
            np.array(self._times),
            ranges,
            angles,
            np.stack(self._odom),
            self.laser.max_range,
            self.laser.pose,
            source=self.name,
        )

    def finish(self, truth: Truth | None = None) -> Result:
        """The final passes over every scan so far; the Result :func:`slam` returns."""
        self._check_open()
        try:
            log = self.log()
            check_ready(log, self.config)
            poses, info = self._m.finish(log)
        except BaseException as exc:
            self._close_under(exc)
            raise
        self.close()
        out = measure(log, self.config, poses, info, t0=self._t0, used=self._threads, truth=truth)
        return Result(log, self.config, out, truth)


Watch = Callable[["Mapper", float, NDArray[np.float64], NDArray[np.float64] | None], None]


def replay(
    log: Log,
    config: Settings = None,
    rate: float | None = 1.0,
    truth: Truth | None = None,
    watch: Watch | None = None,
) -> Result:
    """``log`` fed to a :class:`Mapper` at its own pace, ``rate`` times faster: each scan
    arrives at its stamp on the replay's clock and waits until the mapper is free (a log's
    scans may come in bursts); one that has waited longer than :data:`MAX_LAG` of the log's
    time by then is dropped: the mapper fell behind, and a robot's driver keeps the newest.
    The Result's ``metrics.realtime`` has the latencies (arrival to pose) and the drops.
    ``rate`` None: every scan as soon as the mapper takes it (no latencies). ``watch``
    (mapper, stamp, ranges, angles or None) is called after each scan the mapper took."""
    cfg = settings(config)
    if rate is not None and not (math.isfinite(rate) and 0 < rate <= 1e6):
        raise ConfigError(f"the replay rate is {rate}, expected a speed-up in (0, 1e6]")
    if not np.all(np.isfinite(log.times)):
        raise InputError("a replay needs finite stamps", log.source)
    if rate is not None and np.any(np.diff(log.times) < 0):
        raise InputError("a replay at the log's pace needs its stamps in time order", log.source)
    check_ready(log, cfg)
    laser = Laser.of(log)
    per_scan = log.per_scan_geometry
    lat: list[float] = []
    own: list[float] = []
    late = skipped = 0
    t_first = float(log.times[0]) if len(log) else 0.0
    with Mapper(cfg, laser, name=log.source or "replay") as mapper:
        start = time.perf_counter()
        for i in range(len(log)):
            due = time.perf_counter()
            if rate is not None:
                due = start + (float(log.times[i]) - t_first) / rate
                wait = due - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
                elif -wait > MAX_LAG / rate:
                    skipped += 1  # the mapper fell behind
                    continue
            angles = log.scan_angles(i) if per_scan else None
            ranges = log.ranges[i]
            if angles is not None:
                keep = ~np.isnan(angles)
                angles, ranges = angles[keep], ranges[keep]
            began = time.perf_counter()
            mapper.add(log.times[i], ranges, log.odom[i], angles)
            done = time.perf_counter()
            lat.append(done - due)
            own.append(done - began)
            if rate is not None and i + 1 < len(log):
                late += int(done > start + (float(log.times[i + 1]) - t_first) / rate)
            if watch is not None:
                watch(mapper, float(log.times[i]), ranges, angles)
        res = mapper.finish(truth)
    if rate is None:
        return res
    ms = np.array(lat) * 1000.0 if lat else np.zeros(1)
    add = np.array(own) * 1000.0 if own else np.zeros(1)
    res.output.metrics.realtime = Replay(
        rate=rate,
        scans=len(log),
        skipped=skipped,
        p50_ms=round(float(np.percentile(ms, 50)), 3),
        p99_ms=round(float(np.percentile(ms, 99)), 3),
        max_ms=round(float(ms.max()), 3),
        late=late,
        add_p50_ms=round(float(np.percentile(add, 50)), 3),
        add_p99_ms=round(float(np.percentile(add, 99)), 3),
        add_max_ms=round(float(add.max()), 3),
    )
    return res
