"""Fault injection: what a run survives, measured on purpose.

``[faults]`` settings (:class:`~evoslam.config.FaultConfig`) add, to any log:

- **dropout**: a share of the readings removed at random (NaN: neither a return nor
  free space), as a dirty or partly blocked laser would lose them;
- **slip**: odometry slip bursts — for a moment the wheels report travel and turning that
  did not happen, and every later odometry pose keeps the offset;

and, in the online pipeline's stream of loop closures (:class:`FalseLoops`, a closure
source of its graph side, :class:`~evoslam.online.back.ClosureSource`), **false loop
closures**: constraints between places far apart, as a matcher fooled by two similar places
would make them, sent through the same verification and back-end as the real ones.

The faults draw from their own generators, spawned from the run's seed
(:func:`streams`): the method's random choices stay the same with and without faults,
so a difference in the result is the fault's.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from evoslam import geometry
from evoslam.config import FaultConfig
from evoslam.log import Log, OdometryStream
from evoslam.streams import Streams

if TYPE_CHECKING:
    from evoslam.config import RunConfig

Array = NDArray[np.float64]


def active(cfg: FaultConfig) -> bool:
    return bool(cfg.false_loops or cfg.dropout or cfg.slip)


def inject(log: Log, cfg: FaultConfig, seed: int) -> tuple[Log, dict[str, Any]]:
    """``log`` with its dropout and slip faults, and what was injected."""
    s = Streams(seed)  # one stream per fault: turning one on does not move another's
    rng_drop, rng_slip = s.rng("dropout"), s.rng("slip")
    report: dict[str, Any] = {}
    ranges = log.ranges
    if cfg.dropout:
        drop = (rng_drop.random(ranges.shape) < cfg.dropout) & np.isfinite(ranges)
        ranges = np.where(drop, np.nan, ranges)
        report["dropout_readings"] = int(drop.sum())
    odom, stream = log.odom, log.odometry
    if cfg.slip and len(log) > 1:
        bursts = slip_bursts(log.times, cfg, rng_slip)
        odom = slipped(log.times, log.odom, bursts)
        if stream is not None:
            stream = OdometryStream(
                stream.times.copy(), slipped(stream.times, stream.poses, bursts)
            )
        report["slip_bursts"] = [
            {"time": float(b[0]), "distance": float(b[2]), "turn": float(b[3])} for b in bursts
        ]
    if not report:
        return log, report
    return (
        dataclasses.replace(log, ranges=ranges, odom=odom, odometry=stream, notes=list(log.notes)),
        report,
    )


def slip_bursts(times: Array, cfg: FaultConfig, rng: np.random.Generator) -> Array:
    """(N, 4) bursts: start time, duration, extra travel [m], extra turn [rad]."""
    t0, t1 = float(times[0]), float(times[-1])
    start = np.sort(rng.uniform(t0, max(t0, t1 - cfg.slip_duration), cfg.slip))
    size = rng.uniform(0.5, 1.0, (cfg.slip, 2)) * rng.choice([-1.0, 1.0], (cfg.slip, 2))
    return np.column_stack(
        [
            start,
            np.full(cfg.slip, cfg.slip_duration),
            size[:, 0] * cfg.slip_distance,
            size[:, 1] * cfg.slip_turn,
        ]
    )


def slipped(times: Array, poses: Array, bursts: Array) -> Array:
    """Odometry ``poses`` at ``times`` with the bursts' extra motion, spread over each
    burst's duration and carried by every later pose."""
    if len(poses) < 2:
        return poses.copy()
    inc = geometry.relative(poses[:-1], poses[1:])
    a, b = times[:-1], times[1:]
    for start, dur, dx, dth in bursts:
        share = (np.clip(b, start, start + dur) - np.clip(a, start, start + dur)) / dur
        inc[:, 0] += share * dx
        inc[:, 2] += share * dth
    return geometry.integrate(poses[0], inc)


@dataclass
class FalseLoops:
    """False loop closures at ``share`` of the accepted real ones (see FaultConfig)."""

    share: float
    distance: float
    rng: np.random.Generator
    debt: float = 0.0
    injected: int = 0
    accepted: int = 0

    def owed(self, accepted: int) -> int:
        """How many false closures are due after ``accepted`` more real ones."""
        self.debt += self.share * accepted
        n = int(self.debt)
        self.debt -= n
        return n

    def draw(
        self, k: int, here: Array, anchors: list[tuple[int, Array, Array, float]]
    ) -> tuple[int, Array] | None:
        """A false closure for node ``k`` at ``here``: (anchor node, pose of k in the
        anchor's frame) against a random submap whose centre lies at least ``distance``
        away; ``anchors``: (anchor node, its pose, the submap's centre in its frame, its
        radius). None when no submap is that far."""
        far = [
            a
            for a in anchors
            if np.hypot(*(geometry.transform_points(a[1], a[2][None])[0] - here[:2]))
            >= self.distance
        ]
        if not far:
            return None
        node, _, centre, radius = far[int(self.rng.integers(len(far)))]
        r = radius * np.sqrt(self.rng.random())
        a = self.rng.uniform(-np.pi, np.pi)
        pose = np.array(
            [centre[0] + r * np.cos(a), centre[1] + r * np.sin(a), self.rng.uniform(-np.pi, np.pi)]
        )
        self.injected += 1
        return node, pose

    def after(self, back: Any, k: int, recent: int, accepted: int) -> Iterator[tuple[int, Array]]:
        """The false closures owed after ``accepted`` more real ones, for node ``k``
        against the ``recent`` submaps finished then (``back``: the graph side,
        :class:`~evoslam.online.back.Back`, which this wraps the closures of); what cannot
        be placed yet (no submap far enough) stays owed."""
        graph, oc = back.graph, back.oc
        assert graph is not None
        anchors = [
            (sm.anchor, graph.pose(sm.anchor), sm.centre, 0.5 * oc.loop.radius)
            for sm in back.submaps[:recent]
            if sm is not None
        ]
        owed = self.owed(accepted)
        for j in range(owed):
            made = self.draw(k, graph.pose(k), anchors)
            if made is None:
                self.debt += owed - j  # no place far enough yet: owed later
                return
            yield made

    def entered(self, edge: Any) -> None:
        self.accepted += 1

    def report(self) -> dict[str, int]:
        return {"false_loops_injected": self.injected, "false_loops_accepted": self.accepted}


def closure_faults(cfg: RunConfig) -> list[FalseLoops]:
    """The closure sources the run's faults add to its graph side (none, or the false
    loops, drawing from their own stream)."""
    fc = cfg.faults
    if not fc.false_loops:
        return []
    return [FalseLoops(fc.false_loops, fc.false_loop_distance, Streams(cfg.seed).rng("false"))]
