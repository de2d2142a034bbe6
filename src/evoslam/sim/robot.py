"""Robot motion along waypoints and its odometry (thesis ``robotmove``).

Motion. A unicycle robot follows the waypoint polyline at fixed time step
``dt``: if the heading error to the next waypoint exceeds ``turn_in_place``
it turns in place at up to ``turn_rate``; otherwise it drives at up to
``speed`` while steering with turn rate ``heading_gain · error`` (clipped to
``turn_rate``). Within ``approach_distance`` of a waypoint where it must stop
or turn sharply it slows down linearly (not below ``min_speed``), and it
never steps past a waypoint. A waypoint is reached within
``reach_tolerance``. Each step integrates the constant (v, ω) arc exactly.

Odometry (Thrun et al., *Probabilistic Robotics*, table 5.6). Each true step
from pose (x, y, θ) to (x', y', θ') is decomposed into

    rot1 = atan2(y' − y, x' − x) − θ      (0 when trans < 1e-9: turning in place)
    trans = hypot(x' − x, y' − y)
    rot2 = θ' − θ − rot1

and corrupted with zero-mean Gaussian noise whose *variances* are

    var(rot1) = α1·rot1² + α2·trans²
    var(trans) = α3·trans² + α4·(rot1² + rot2²)
    var(rot2) = α1·rot2² + α2·trans²

(the table's ``sample(b²)`` draws with variance b²). Systematic bias is
applied on top: trans is multiplied by (1 + scale_bias), and a heading drift
heading_bias·trans (rad per metre of true travel) is added, half to rot1 and
half to rot2, so the chord of a drifting arc points at the arc's middle. The
odometry path is integrated from the corrupted increments starting at the
true start pose: the odometry frame equals the world frame at t0.

All noise is drawn from the caller's ``numpy.random.Generator`` in one call
(shape (N-1, 3)), so a seed fixes the odometry bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from evoslam import geometry
from evoslam.errors import InputError
from evoslam.sim.config import SimConfig
from evoslam.sim.world import World

Array = NDArray[np.float64]


@dataclass
class Motion:
    """Result of :func:`robotmove`: times (N,), true poses (N, 3), odometry (N, 3)."""

    times: Array
    poses: Array
    odom: Array

    @property
    def length(self) -> float:
        return path_length(self.poses)


def path_length(poses: ArrayLike) -> float:
    """Length [m] of the polyline through poses or points (N, 2|3)."""
    d = np.diff(np.asarray(poses, dtype=np.float64)[:, :2], axis=0)
    return float(np.hypot(d[:, 0], d[:, 1]).sum())


def _turn_angle(wps: Array, i: int) -> float:
    """Heading change at waypoint i (pi at the last waypoint: the robot stops there)."""
    if i + 1 >= len(wps):
        return np.pi
    a, b = wps[i] - wps[i - 1], wps[i + 1] - wps[i]
    return abs(float(geometry.wrap(np.arctan2(b[1], b[0]) - np.arctan2(a[1], a[0]))))


def follow_path(
    waypoints: ArrayLike, start_heading: float, cfg: SimConfig, max_steps: int | None = None
) -> Array:
    """True poses (N, 3) of the robot driving through ``waypoints`` (K, 2), one per ``dt``."""
    wps = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
    if len(wps) == 0:
        raise InputError("a path needs at least one waypoint")
    dt, w_max = cfg.dt, cfg.turn_rate * cfg.dt
    if max_steps is None:
        # generous bound: every segment driven at min speed plus a full turn per waypoint
        max_steps = int(
            10 + path_length(wps) / (cfg.min_speed * dt) + len(wps) * (2 * np.pi / w_max + 10)
        )
    x, y, th = float(wps[0, 0]), float(wps[0, 1]), float(start_heading)
    out = [(x, y, th)]
    i = 1
    # skip waypoints that coincide with the start
    while i < len(wps) and np.hypot(wps[i, 0] - x, wps[i, 1] - y) < cfg.reach_tolerance:
        i += 1
    sharp = [False] + [_turn_angle(wps, k) > cfg.turn_in_place for k in range(1, len(wps))]
    while i < len(wps):
        if len(out) > max_steps:
            raise RuntimeError(f"robotmove: no progress towards waypoint {i} {wps[i]}")
        dx, dy = wps[i, 0] - x, wps[i, 1] - y
        d = np.hypot(dx, dy)
        err = float(geometry.wrap(np.arctan2(dy, dx) - th))
        if abs(err) > cfg.turn_in_place:
            v, w = 0.0, float(np.clip(err, -w_max, w_max))
        else:
            w = float(np.clip(cfg.heading_gain * err * dt, -w_max, w_max))
            v = cfg.speed
            if sharp[i] and cfg.approach_distance > 0:
                v = max(cfg.min_speed, cfg.speed * min(1.0, d / cfg.approach_distance))
            v = min(v, d / dt) * dt  # never step past the waypoint
        # exact constant (v, w) arc over one step: the chord 2(v/w)sin(w/2) at heading th + w/2
        # (written with sin(h)/h, which unlike sin(th + w) - sin(th) does not cancel for small w)
        h = 0.5 * w
        chord = v * (math.sin(h) / h if abs(h) > 1e-6 else 1.0 - h * h / 6.0)
        x += chord * math.cos(th + h)
        y += chord * math.sin(th + h)
        th = float(geometry.wrap(th + w))
        out.append((x, y, th))
        while i < len(wps) and np.hypot(wps[i, 0] - x, wps[i, 1] - y) < cfg.reach_tolerance:
            i += 1
    return np.array(out, dtype=np.float64)


def decompose(poses: ArrayLike) -> Array:
    """(rot1, trans, rot2) of each step of a path (N, 3) -> (N-1, 3), as in table 5.6."""
    p = np.asarray(poses, dtype=np.float64)
    dx, dy = np.diff(p[:, 0]), np.diff(p[:, 1])
    trans = np.hypot(dx, dy)
    dth = geometry.wrap(np.diff(p[:, 2]))
    # turning in place leaves atan2 undefined: book all rotation into rot2
    rot1 = np.where(trans < 1e-9, 0.0, geometry.wrap(np.arctan2(dy, dx) - p[:-1, 2]))
    rot2 = geometry.wrap(dth - rot1)
    return np.stack([rot1, trans, rot2], axis=-1)


def compose_steps(start: ArrayLike, steps: ArrayLike) -> Array:
    """Integrate (rot1, trans, rot2) steps (N-1, 3) from ``start`` (3,) -> poses (N, 3)."""
    s = np.asarray(steps, dtype=np.float64)
    p0 = np.asarray(start, dtype=np.float64)
    # heading before each step, then the direction of travel of each step
    th = p0[2] + np.concatenate([[0.0], np.cumsum(s[:, 0] + s[:, 2])])
    heading = th[:-1] + s[:, 0]
    x = p0[0] + np.concatenate([[0.0], np.cumsum(s[:, 1] * np.cos(heading))])
    y = p0[1] + np.concatenate([[0.0], np.cumsum(s[:, 1] * np.sin(heading))])
    return np.stack([x, y, geometry.wrap(th)], axis=-1)


def odometry(poses: ArrayLike, cfg: SimConfig, rng: np.random.Generator) -> Array:
    """Noisy, biased odometry (N, 3) for true poses (N, 3); see the module docstring."""
    p = np.asarray(poses, dtype=np.float64)
    if len(p) < 2:
        return p.copy()
    st = decompose(p)
    r1, t, r2 = st[:, 0], st[:, 1], st[:, 2]
    sd = np.sqrt(
        np.stack(
            [
                cfg.alpha1 * r1**2 + cfg.alpha2 * t**2,
                cfg.alpha3 * t**2 + cfg.alpha4 * (r1**2 + r2**2),
                cfg.alpha1 * r2**2 + cfg.alpha2 * t**2,
            ],
            axis=-1,
        )
    )
    noisy = st - sd * rng.standard_normal(st.shape)
    drift = 0.5 * cfg.heading_bias * t
    noisy[:, 0] += drift
    noisy[:, 2] += drift
    noisy[:, 1] *= 1.0 + cfg.scale_bias
    return compose_steps(p[0], noisy)


def check_clearance(world: World, poses: ArrayLike, radius: float) -> None:
    """Raise :class:`InputError` if any pose comes closer than ``radius`` to an occupied cell."""
    p = np.asarray(poses, dtype=np.float64)[:, :2]
    c = world.clearance(p)
    bad = np.flatnonzero(c < radius)
    if bad.size:
        x, y = p[bad[0]]
        raise InputError(
            f"the path of world '{world.name}' passes within {c[bad[0]]:.2f} m of "
            f"a wall at ({x:.2f}, {y:.2f}); expected a clearance of at least "
            f"{radius} m (robot_radius)"
        )


def robotmove(
    world: World, waypoints: ArrayLike, cfg: SimConfig, rng: np.random.Generator
) -> Motion:
    """Drive through ``waypoints`` in ``world``: times, true poses and odometry.

    The start pose is (waypoints[0], world.start_heading); times start at 0.
    Raises :class:`InputError` if the driven path comes within
    ``cfg.robot_radius`` of an occupied cell.
    """
    poses = follow_path(waypoints, world.start_heading, cfg)
    check_clearance(world, poses, cfg.robot_radius)
    times = np.arange(len(poses), dtype=np.float64) * cfg.dt
    return Motion(times=times, poses=poses, odom=odometry(poses, cfg, rng))
