"""Run the simulator: a world and a configuration in, a laser log with ground truth out.

:func:`simulate` drives the robot along the world's path (:func:`robotmove`),
keeps every ``scan_every``-th motion step as a scan, and casts the laser from
the true poses (:func:`lasserDirection`). All randomness comes from one
``numpy.random.default_rng(seed)``, drawn in a fixed order (odometry noise,
then range noise, then dropouts), so the same seed gives bit-identical arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from evoslam.errors import InputError
from evoslam.log import Log, OdometryStream
from evoslam.sim.config import SimConfig, resolve
from evoslam.sim.laser import lasserDirection
from evoslam.sim.robot import robotmove
from evoslam.sim.world import World
from evoslam.streams import Streams


@dataclass
class SimResult:
    """A simulated run: the log, true poses at scan times (N, 3), the world, the config used."""

    log: Log
    truth: NDArray[np.float64]
    world: World
    config: SimConfig


def simulate(world: World, cfg: SimConfig | None = None, seed: int = 0) -> SimResult:
    """Simulate the robot in ``world``; see the module docstring.

    The configuration used is ``cfg``'s explicitly set fields over the world's
    ``sim_defaults`` over the :class:`SimConfig` defaults; it is returned in
    the result. The log's odometry frame is the world frame at t0 (the odometry
    starts at the true start pose).
    """
    cfg = resolve(cfg, world.sim_defaults)
    if len(world.waypoints) == 0:
        raise InputError(
            f"world '{world.name}' has no path: expected waypoints (a 'path:' or "
            "labels in its floor plan)"
        )
    rng = Streams(seed).main()
    motion = robotmove(world, world.waypoints, cfg, rng)
    idx = np.arange(0, len(motion.times), cfg.scan_every)
    truth = motion.poses[idx]
    ranges, angles = lasserDirection(world, truth, cfg, rng)
    times, odom = motion.times[idx], motion.odom[idx]
    log = Log(
        times=times,
        ranges=ranges,
        angles=angles,
        odom=odom,
        max_range=cfg.max_range,
        odometry=OdometryStream(times.copy(), odom.copy()),
        source=f"sim:{world.name}",
        fov=cfg.fov,
        notes=[f"seed={seed}"],
    )
    return SimResult(log=log, truth=truth, world=world, config=cfg)
