"""Simulator: determinism, exact ray casting, the odometry model, the laser, simulate()."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evoslam import geometry
from evoslam.sim import (
    SimConfig,
    World,
    add_rectangle,
    add_segment,
    beam_angles,
    decompose,
    follow_path,
    lasserDirection,
    load_world,
    makegrid,
    odometry,
    path_length,
    simulate,
    true_ranges,
)

NO_NOISE = {
    "alpha1": 0.0,
    "alpha2": 0.0,
    "alpha3": 0.0,
    "alpha4": 0.0,
    "scale_bias": 0.0,
    "heading_bias": 0.0,
}


@pytest.fixture(scope="module")
def thesis() -> World:
    return load_world("thesis")


@pytest.fixture(scope="module")
def thesis_run(thesis):
    return simulate(thesis, SimConfig(), seed=11)


# --- determinism -------------------------------------------------------------------------------


def test_same_seed_gives_identical_arrays(thesis, thesis_run):
    again = simulate(thesis, SimConfig(), seed=11)
    for a, b in [
        (thesis_run.log.ranges, again.log.ranges),
        (thesis_run.log.odom, again.log.odom),
        (thesis_run.truth, again.truth),
        (thesis_run.log.times, again.log.times),
    ]:
        assert a.dtype == b.dtype and a.shape == b.shape
        assert np.array_equal(a, b)


def test_different_seed_gives_different_noise(thesis, thesis_run):
    other = simulate(thesis, SimConfig(), seed=12)
    # the true path does not depend on the seed; the noise does
    assert np.array_equal(thesis_run.truth, other.truth)
    assert not np.array_equal(thesis_run.log.odom, other.log.odom)
    assert not np.array_equal(thesis_run.log.ranges, other.log.ranges)


# --- ray casting -------------------------------------------------------------------------------


def _wall_world(origin=(-3.2, 1.7)) -> World:
    """No border; a wall with its face at x = ox + 7 and one with its face at y = oy + 8."""
    w = makegrid(10.0, 10.0, resolution=0.05, origin=origin, border=False)
    ox, oy = origin
    add_rectangle(w, ox + 7.0, oy + 0.0, ox + 7.5, oy + 6.0)  # vertical wall, face x = ox + 7
    add_rectangle(w, ox + 0.0, oy + 8.0, ox + 6.0, oy + 8.5)  # horizontal wall, face y = oy + 8
    return w


def test_ray_distance_to_vertical_wall_is_exact():
    w = _wall_world()
    ox, oy = w.origin
    x, y = ox + 2.3137, oy + 3.0411
    angles = np.radians([-25.0, -10.0, -3.7, 0.0, 1.0, 12.5, 29.0])
    for heading in (0.0, 0.4, -0.3):
        r = true_ranges(w, [[x, y, heading]], angles - heading, max_range=20.0)[0]
        expected = (ox + 7.0 - x) / np.cos(angles)
        assert np.all(np.abs(r - expected) < 1e-9), r - expected


def test_ray_distance_to_horizontal_wall_is_exact():
    w = _wall_world()
    ox, oy = w.origin
    x, y = ox + 2.71, oy + 5.133
    ang = np.radians([60.0, 75.0, 90.0, 100.0, 115.0])  # absolute beam directions, upwards
    r = true_ranges(w, [[x, y, 0.0]], ang, max_range=20.0)[0]
    expected = (oy + 8.0 - y) / np.sin(ang)
    assert np.all(np.abs(r - expected) < 1e-9), r - expected


def test_no_hit_reads_exactly_max_range():
    w = _wall_world()
    ox, oy = w.origin
    # pointing away from both walls, leaving the grid; and towards a wall beyond max range
    r = true_ranges(
        w, [[ox + 2.0, oy + 3.0, 0.0]], np.array([math.pi, -math.pi / 2, 0.0]), max_range=4.0
    )[0]
    assert np.array_equal(r, [4.0, 4.0, 4.0])
    assert true_ranges(w, [[ox + 2.0, oy + 3.0, 0.0]], np.array([0.0]), 6.0)[0, 0] == pytest.approx(
        5.0, abs=1e-12
    )


def test_diagonal_thin_segment_blocks_every_beam():
    w = makegrid(6.0, 6.0, resolution=0.05, border=False)
    add_segment(w, 1.0, 5.0, 5.0, 1.0)  # one cell thick, at 45°
    ang = np.linspace(0.05, math.pi / 2 - 0.05, 200)
    r = true_ranges(w, [[1.0, 1.0, 0.0]], ang, max_range=10.0)[0]
    # the line x + y = 6 is sqrt(8) from (1, 1) at its closest: every beam must stop near it
    assert np.all(r < 10.0)
    assert np.all(r * (np.cos(ang) + np.sin(ang)) < 4.0 + 0.1)


def _reference_range(w: World, pose, angle: float, max_range: float) -> float:
    """Slow reference: ray against every occupied cell square (slab test), nearest entry."""
    rows, cols = np.nonzero(w.occupied)
    x0 = w.origin[0] + cols * w.resolution
    y0 = w.origin[1] + rows * w.resolution
    x1, y1 = x0 + w.resolution, y0 + w.resolution
    ox, oy = pose[0], pose[1]
    dx, dy = math.cos(pose[2] + angle), math.sin(pose[2] + angle)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx0, tx1 = (x0 - ox) / dx, (x1 - ox) / dx
        ty0, ty1 = (y0 - oy) / dy, (y1 - oy) / dy
    t_in = np.maximum(np.minimum(tx0, tx1), np.minimum(ty0, ty1))
    t_out = np.minimum(np.maximum(tx0, tx1), np.maximum(ty0, ty1))
    hit = (t_in <= t_out) & (t_out >= 0)
    if not hit.any():
        return max_range
    t = max(float(t_in[hit].min()), 0.0)
    return min(t, max_range)


def test_numba_caster_matches_slow_reference(thesis):
    rng = np.random.default_rng(5)
    lo = thesis.origin
    hi = thesis.origin + np.array([thesis.width_m, thesis.height_m])
    poses = []
    while len(poses) < 15:
        p = np.r_[rng.uniform(lo, hi), rng.uniform(-math.pi, math.pi)]
        if thesis.clearance(p[:2]) > 0.05:
            poses.append(p)
    poses = np.array(poses)
    angles = beam_angles(math.pi, 181)[::6]
    fast = true_ranges(thesis, poses, angles, max_range=10.0)
    slow = np.array([[_reference_range(thesis, p, a, 10.0) for a in angles] for p in poses])
    assert np.any(fast < 10.0) and np.any(fast == 10.0)  # both hits and no-hits are exercised
    assert np.max(np.abs(fast - slow)) < 1e-9


def test_beam_angles_follow_carmen_flaser_convention():
    a = beam_angles(math.pi, 181)
    assert a.shape == (181,)
    assert a[0] == -math.pi / 2 and a[90] == 0.0
    assert np.allclose(np.degrees(a), np.arange(-90, 91), atol=1e-12)
    # exactly the formula a CARMEN reader uses: -fov/2 + i * fov/(n - 1)
    assert np.array_equal(a, np.array([-math.pi / 2 + i * (math.pi / 180) for i in range(181)]))


# --- laser noise -------------------------------------------------------------------------------


def test_laser_noise_and_dropouts_have_the_configured_statistics(thesis, thesis_run):
    poses = thesis_run.truth
    cfg = SimConfig(range_sigma=0.02, dropout=0.05)
    ranges, angles = lasserDirection(thesis, poses, cfg, np.random.default_rng(1))
    clean = true_ranges(thesis, poses, angles, cfg.max_range)
    hit = clean < cfg.max_range
    dropped = hit & (ranges == cfg.max_range)
    assert dropped.mean() / hit.mean() == pytest.approx(0.05, abs=0.005)
    err = (ranges - clean)[hit & ~dropped]
    assert abs(err.mean()) < 1e-3
    assert err.std() == pytest.approx(0.02, rel=0.03)
    # no-hit beams read exactly max range, whatever the noise
    assert np.all(ranges[~hit] == cfg.max_range)
    assert ranges.min() >= 0.0 and ranges.max() == cfg.max_range


# --- odometry ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def true_path(thesis):
    return follow_path(thesis.waypoints, thesis.start_heading, SimConfig())


def test_odometry_without_noise_or_bias_equals_truth(true_path):
    odom = odometry(true_path, SimConfig(**NO_NOISE), np.random.default_rng(0))
    assert np.max(np.abs(odom[:, :2] - true_path[:, :2])) < 1e-9
    assert np.max(np.abs(geometry.wrap(odom[:, 2] - true_path[:, 2]))) < 1e-9


def test_scale_bias_scales_path_length(true_path):
    b = 0.015
    odom = odometry(true_path, SimConfig(**{**NO_NOISE, "scale_bias": b}), np.random.default_rng(0))
    assert path_length(odom) == pytest.approx((1 + b) * path_length(true_path), rel=1e-9)
    # headings are untouched by a pure scale error
    assert np.max(np.abs(geometry.wrap(odom[:, 2] - true_path[:, 2]))) < 1e-9


def test_heading_bias_drifts_per_metre(true_path):
    h = math.radians(0.15)
    odom = odometry(
        true_path, SimConfig(**{**NO_NOISE, "heading_bias": h}), np.random.default_rng(0)
    )
    drift = np.unwrap(odom[:, 2]) - np.unwrap(true_path[:, 2])
    assert drift[-1] == pytest.approx(h * path_length(true_path), rel=1e-9)
    assert path_length(odom) == pytest.approx(path_length(true_path), rel=1e-9)


def test_odometry_noise_has_table_5_6_variances(true_path):
    """Translation noise only: (odom - true) / sqrt(α3 trans² + α4 (rot1² + rot2²)) ~ N(0, 1)."""
    a3, a4 = 0.02, 0.001
    cfg = SimConfig(**{**NO_NOISE, "alpha3": a3, "alpha4": a4})
    odom = odometry(true_path, cfg, np.random.default_rng(3))
    st, so = decompose(true_path), decompose(odom)
    sd = np.sqrt(a3 * st[:, 1] ** 2 + a4 * (st[:, 0] ** 2 + st[:, 2] ** 2))
    moving = st[:, 1] > 1e-3  # decompose books all rotation into rot2 when trans is 0
    z = (so[moving, 1] - st[moving, 1]) / sd[moving]
    assert abs(z.mean()) < 0.1
    assert z.std() == pytest.approx(1.0, rel=0.05)
    # rotation noise is off: headings agree
    assert np.max(np.abs(geometry.wrap(odom[:, 2] - true_path[:, 2]))) < 1e-9


def test_odometry_starts_at_the_true_start_pose(thesis_run):
    assert np.array_equal(thesis_run.log.odom[0], thesis_run.truth[0])


# --- motion ------------------------------------------------------------------------------------


def test_motion_respects_speed_and_turn_limits(true_path):
    cfg = SimConfig()
    st = decompose(true_path)
    assert st[:, 1].max() <= cfg.speed * cfg.dt + 1e-12
    turn = np.abs(geometry.wrap(np.diff(true_path[:, 2])))
    assert turn.max() <= cfg.turn_rate * cfg.dt + 1e-12


def test_motion_passes_every_waypoint(thesis, true_path):
    cfg = SimConfig()
    for wp in thesis.waypoints:
        assert np.hypot(*(true_path[:, :2] - wp).T).min() < cfg.reach_tolerance


# --- simulate ----------------------------------------------------------------------------------


def test_simulate_log_fields(thesis, thesis_run):
    log, cfg = thesis_run.log, thesis_run.config
    n = len(thesis_run.truth)
    assert log.source == "sim:thesis"
    assert log.ranges.shape == (n, 181) and log.odom.shape == (n, 3)
    assert log.max_range == cfg.max_range == 10.0
    assert np.allclose(np.diff(log.times), cfg.dt * cfg.scan_every)
    assert np.array_equal(log.odometry.times, log.times)
    assert np.array_equal(log.odometry.poses, log.odom)
    assert log.field_of_view == pytest.approx(math.pi)
    assert 800 <= n <= 1500  # thesis world: scan_every 3 from its plan header


def test_world_defaults_apply_unless_set_explicitly(thesis):
    assert thesis.sim_defaults == {"scan_every": 3}
    assert simulate(thesis, SimConfig(**NO_NOISE), seed=0).config.scan_every == 3
    explicit = simulate(thesis, SimConfig(scan_every=1, **NO_NOISE), seed=0)
    assert explicit.config.scan_every == 1
    # with no noise at all the log odometry is the truth
    assert np.max(np.abs(explicit.log.odom[:, :2] - explicit.truth[:, :2])) < 1e-9


def test_simulate_is_fast_after_compile(thesis):
    import time

    simulate(thesis, SimConfig(), seed=0)
    t = time.perf_counter()
    simulate(thesis, SimConfig(scan_every=1), seed=0)
    assert time.perf_counter() - t < 2.0


def test_config_rejects_unknown_and_invalid_fields():
    from pydantic import ValidationError

    with pytest.raises(ValidationError):
        SimConfig(sped=1.0)
    with pytest.raises(ValidationError):
        SimConfig(dropout=1.5)
