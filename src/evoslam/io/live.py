"""A run served live over the Foxglove WebSocket protocol (``evoslam run LOG --live PORT``).

The channels of the recording (:mod:`evoslam.io.mcap_writer`), as the run makes them: every
scan the mapper takes (``/scan`` in ``base_link``, placed by ``/tf`` at the pose the mapper
gave it), each loop closure once the graph side has entered it (``/loop_closures``, a line
between the two scans' poses), and every :data:`EVERY` seconds the path so far
(``/trajectory``) and the map so far (``/map``); at the end the final path and map. Log
times are the scans' stamps. The server listens on localhost only; open
``ws://127.0.0.1:PORT`` in Foxglove (Open connection → Foxglove WebSocket).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evoslam.errors import ConfigError
from evoslam.io.mapfile import MapImage
from evoslam.io.mcap_writer import (
    _ns,
    _sdk,
    closure_line,
    grid,
    laser_scan,
    poses_in_frame,
    transform,
)

Array = NDArray[np.float64]
EVERY = 1.0  # [s of wall time] between two maps and paths sent during a run
BACKLOG = 8192  # messages a slow client may fall behind by (a scan is a few kB)


class LiveView:
    """A Foxglove WebSocket server on ``127.0.0.1:port`` (0: any free port, see
    :attr:`port`) fed by :meth:`scan` after each ``Mapper.add``; :meth:`close` stops it."""

    def __init__(self, port: int, every: float = EVERY) -> None:
        foxglove, ch, self.m = _sdk("--live")
        if not 0 <= port <= 65535:
            raise ConfigError(f"--live {port}: expected a port in 0..65535 (0: any free one)")
        self.ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                name="evoslam",
                host="127.0.0.1",
                port=port,
                context=self.ctx,
                message_backlog_size=BACKLOG,
            )
        except Exception as exc:  # the SDK's error for a port in use or not allowed
            raise ConfigError(f"--live {port}: cannot serve on that port ({exc})") from None
        try:
            self.scans = ch.LaserScanChannel("/scan", context=self.ctx)
            self.tf = ch.FrameTransformChannel("/tf", context=self.ctx)
            self.loops = ch.SceneUpdateChannel("/loop_closures", context=self.ctx)
            self.path = ch.PosesInFrameChannel("/trajectory", context=self.ctx)
            self.map = ch.GridChannel("/map", context=self.ctx)
        except BaseException:
            self.server.stop()
            raise
        self.every = every
        self.shown = 0  # closures sent
        self.last = -np.inf  # when the map and the path were last sent

    @property
    def port(self) -> int:
        return int(self.server.port)

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def scan(self, mapper: Any, stamp: float, ranges: Array, angles: Array | None) -> None:
        """Send what ``mapper`` (an :class:`evoslam.Mapper`) did with its latest scan."""
        m, t, ns = self.m, float(stamp), _ns(float(stamp))
        laser = mapper.laser
        self.tf.log(transform(m, t, mapper.pose), log_time=ns)
        a = laser.angles if angles is None else angles
        self.scans.log(laser_scan(m, t, ranges, a, laser.max_range, laser.pose), log_time=ns)
        front = mapper._m.front
        total, new = mapper._m.closures_since(self.shown)
        for n, (i, k, false) in enumerate(new, start=total - len(new)):
            ends = np.array([front[i][:2], front[k][:2]])
            self.loops.log(closure_line(m, t, ends, false, n), log_time=ns)
        self.shown = total
        if time.perf_counter() - self.last >= self.every:
            self.show(t, mapper.trajectory(), mapper.map())

    def show(self, t: float, poses: Array, image: MapImage | None) -> None:
        """Send a path and a map at log time ``t``."""
        self.last = time.perf_counter()
        if len(poses):
            self.path.log(poses_in_frame(self.m, t, poses), log_time=_ns(t))
        if image is not None:
            self.map.log(grid(self.m, t, image), log_time=_ns(t))

    def finish(self, result: Any) -> None:
        """The run's end (``result``: what ``Mapper.finish`` returned): the closures the
        graph side entered after the last scan, the final path and the final map."""
        t = float(result.log.times[-1])
        online = result.metrics.online
        for i, k, _, false in online.closures[self.shown :] if online is not None else []:
            ends = result.poses[[i, k], :2]
            self.loops.log(closure_line(self.m, t, ends, false, self.shown), log_time=_ns(t))
            self.shown += 1
        self.show(t, result.poses, result.map)

    def close(self) -> None:
        self.server.stop()
