"""The thesis simulator: worlds, robot motion with odometry noise, a laser, a log.

Thesis chapter 3 names four functions; here they are :func:`makegrid` and the
obstacle functions (:func:`add_rectangle`, :func:`add_circle`,
:func:`add_segment`, :func:`add_points`), :func:`robotmove` and
:func:`lasserDirection`. :func:`simulate` runs them all and returns a
:class:`~evoslam.log.Log` with the true poses.

Examples
--------
>>> from evoslam.sim import SimConfig, load_world, simulate
>>> result = simulate(load_world("thesis"), SimConfig(), seed=1)  # doctest: +SKIP
>>> result.log.ranges.shape  # doctest: +SKIP
(..., 181)
"""

from evoslam.sim.config import SimConfig, resolve
from evoslam.sim.laser import (
    beam_angles,
    cast_rays,
    interlaced_angles,
    lasserDirection,
    true_ranges,
)
from evoslam.sim.load import builtin_worlds, load_image, load_world
from evoslam.sim.paths import default_path
from evoslam.sim.plan import load_plan, parse_plan
from evoslam.sim.robot import Motion, decompose, follow_path, odometry, path_length, robotmove
from evoslam.sim.simulate import SimResult, simulate
from evoslam.sim.world import (
    Obstacle,
    World,
    add_circle,
    add_points,
    add_rectangle,
    add_segment,
    makegrid,
)

__all__ = [
    "Motion",
    "Obstacle",
    "SimConfig",
    "SimResult",
    "World",
    "add_circle",
    "add_points",
    "add_rectangle",
    "add_segment",
    "beam_angles",
    "builtin_worlds",
    "cast_rays",
    "decompose",
    "default_path",
    "follow_path",
    "interlaced_angles",
    "lasserDirection",
    "load_image",
    "load_plan",
    "load_world",
    "makegrid",
    "odometry",
    "parse_plan",
    "path_length",
    "resolve",
    "robotmove",
    "simulate",
    "true_ranges",
]
