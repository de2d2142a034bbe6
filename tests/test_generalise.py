"""What a building nobody tuned on needs: odometry calibrated from the matches, long steps that
are travel and not jumps, loop searches that reach as far as the drift, closures tied to the
scan they saw, and aliased corridors that say nothing along themselves."""

from __future__ import annotations

import numpy as np
import pytest

from evoslam import geometry
from evoslam.config import OnlineConfig
from evoslam.log import Log
from evoslam.online.back import tie
from evoslam.online.calibrate import OdometryCalibration
from evoslam.online.loops import reach_window
from evoslam.online.motion import check_input
from evoslam.online.reach import Reach


def _steps(n: int, rng: np.random.Generator) -> np.ndarray:
    """True steps of a robot in a building: about a metre, turning now and then."""
    d = rng.uniform(0.6, 1.2, n)
    turn = np.where(rng.random(n) < 0.3, rng.normal(0, 0.6, n), rng.normal(0, 0.02, n))
    return np.stack([d, rng.normal(0, 0.02, n), turn], axis=1)


def _calibrated(b: float, k: float, c: float, noise: float, n: int = 400) -> OdometryCalibration:
    """A calibration fed ``n`` steps of odometry with heading drift ``b`` per metre, turn
    scale error ``k``, travel scale ``c`` and random heading noise ``noise`` [rad]; the
    matches measure the true steps to 2 mm and 0.5 mrad."""
    rng = np.random.default_rng(7)
    cal = OdometryCalibration(1e6, OnlineConfig().motion.odom_noise)
    cov = np.diag([0.002**2, 0.002**2, 0.0005**2])
    for true in _steps(n, rng):
        d = np.hypot(true[0], true[1])
        odo = np.array([c * true[0], c * true[1], true[2] * (1 + k) + b * d + rng.normal(0, noise)])
        measured = true + rng.normal(0, [0.002, 0.002, 0.0005])
        cal.observe(odo, measured, cov)
    return cal


def test_odometry_calibration_recovers_drift_turn_and_travel_scale():
    cal = _calibrated(b=0.035, k=0.02, c=1.02, noise=0.005)
    assert abs(cal.b - 0.035) < 0.002 and abs(cal.k - 0.02) < 0.005 and abs(cal.c - 1.02) < 0.003
    # a corrected odometry step is the true one
    true = np.array([1.0, 0.0, 0.5])
    odo = np.array([1.02, 0.0, 0.5 * 1.02 + 0.035])
    assert np.allclose(cal.correct(odo), true, atol=[0.01, 0.02, 0.003])


def test_odometry_noise_does_not_make_a_turn_scale_error():
    # odometry's own heading noise: regressed on odometry's turn instead of the measured one,
    # the fit reads it as a turn scale of several per cent
    cal = _calibrated(b=0.0, k=0.0, c=1.0, noise=0.05, n=2000)
    assert abs(cal.k) < 0.01 and abs(cal.b) < 0.003


def test_calibration_without_evidence_stays_at_none():
    cal = OdometryCalibration(30.0, OnlineConfig().motion.odom_noise)
    step = np.array([1.0, 0.1, 0.3])
    assert np.allclose(cal.correct(step), step)
    assert cal.report() == {"heading_per_metre": 0.0, "turn_scale": 0.0, "travel_scale": 0.0}


def _log(times: np.ndarray, odom: np.ndarray) -> Log:
    angles = np.linspace(-np.pi / 2, np.pi / 2, 31)
    return Log(times, np.full((len(times), 31), 2.0), angles, odom, 10.0)


def test_a_long_step_over_a_long_time_is_travel_not_a_jump():
    odom = np.zeros((4, 3))
    odom[:, 0] = [0.0, 1.0, 4.2, 5.2]  # a 3.2 m step between scans 1 and 2
    slow = check_input(_log(np.array([0.0, 2.5, 10.5, 13.0]), odom), OnlineConfig())
    assert slow.counts["odometry_jumps"] == 0 and np.allclose(slow.odom, odom)
    fast = check_input(_log(np.array([0.0, 2.5, 2.6, 5.0]), odom), OnlineConfig())
    assert fast.counts["odometry_jumps"] == 1  # 32 m/s: a reset, not travel
    assert np.allclose(fast.odom[2:, 0], [1.0, 2.0])


def test_reach_is_the_least_travel_through_the_links():
    r = Reach()
    for k in range(100):  # a robot driving 1 m a node, a submap every 10 nodes
        r.add_node(np.array([1.0, 0.0, 0.0]))
        if k % 10 == 0:
            r.add_submap(k)
    assert np.allclose(r.distances(95)[[0, 5, 9]], [95.0, 45.0, 5.0])
    r.add_closure(0, 92)  # node 92 saw submap 0 again: the two are tied
    d = r.distances(95)
    # through submap 9's anchor (node 90): 5 m back to it, 2 m on to node 92, then tied
    assert d[0] == 7.0 and d[1] == 17.0 and d[5] == 45.0
    assert r.submap_of(0) == 0 and r.submap_of(99) == 9
    links = r.graph
    assert links is not None
    # ties the same two submaps by a longer travel: nothing changes
    r.add_closure(0, 95)
    assert r.graph is links and r.links[(0, 9)] == 2.0 and r.tied == {(0, 9)}
    assert np.array_equal(r.distances(95), d)
    r.add_closure(0, 90)  # a shorter tie: the links are made anew
    assert r.graph is None and r.links[(0, 9)] == 0.0
    assert np.isclose(r.distances(95)[0], 5.0)  # a tie of no travel still links: 1e-9


def test_the_loop_window_grows_with_reach_between_its_bounds():
    lc = OnlineConfig().loop
    assert np.allclose(reach_window(OnlineConfig(), 0.0), [lc.window_xy, lc.window_xy, 0.4])
    mid = reach_window(OnlineConfig(), 200.0)
    assert np.isclose(mid[0], 3 * lc.drift * 200.0) and mid[0] > lc.window_xy
    far = reach_window(OnlineConfig(), 1e5)
    assert np.allclose(far, [lc.max_window_xy, lc.max_window_xy, lc.max_window_theta])


class _Sub:
    def __init__(self) -> None:
        self.anchor = 40
        self.nodes = [40, 41, 42, 43]
        self.local_poses = [np.array([x, 0.0, 0.1 * x]) for x in (0.0, 10.0, 20.0, 30.0)]

    @property
    def scan_xy(self) -> np.ndarray:  # as a finished Submap's
        return np.asarray(self.local_poses)[:, :2]


def test_a_closure_is_tied_to_the_scan_nearest_where_it_matched_far_from_the_anchor():
    z = np.array([21.0, 0.5, 2.1])  # the query matched near the submap's third scan, 20 m on
    m, rel = tie(_Sub(), z, 10.0)
    assert m == 42
    assert np.allclose(geometry.compose(_Sub().local_poses[2], rel), z)
    near = np.array([9.0, 0.5, 1.1])  # near the second scan, 10 m on: the anchor still holds
    assert tie(_Sub(), near, 10.0)[0] == 40 and np.allclose(tie(_Sub(), near, 10.0)[1], near)
    assert tie(_Sub(), near, 0.0)[0] == 41


def test_a_submap_grows_to_hold_what_its_scans_see():
    from evoslam.config import SubmapConfig
    from evoslam.online.kernels import score_poses
    from evoslam.online.submap import Submap

    # a wall 2 m ahead, seen from the anchor and again 30 m on: the second scan lies
    # beyond the start grid of 20 m
    wall = np.stack([np.full(41, 2.0), np.linspace(-2.0, 2.0, 41)], axis=1)
    sm = Submap.start(0, np.zeros(3), SubmapConfig(size=20.0, refresh=100), reach=30.0)
    sm.insert(0, np.zeros(3), wall, np.ones(41, bool))
    before = sm.fine.values.copy()
    far = np.array([30.0, 0.0, 0.0])
    sm.insert(1, far, wall, np.ones(41, bool))
    f = sm.fine
    assert f.values.shape[0] > before.shape[0] and f.origin[0] < -10.0
    for pose in (np.zeros(3), far):  # both views of the wall are in the field
        assert score_poses(f.values, f.origin, f.res, f.sigma, pose[None], wall)[0] > 0.9
    # what the grid held is where it was
    pad = (f.values.shape[0] - before.shape[0]) // 2
    n = before.shape[0]
    assert np.array_equal(f.values[pad : pad + n, pad : pad + n][:, : n // 2], before[:, : n // 2])


def test_a_submap_grows_no_further_than_its_size_and_the_laser_s_reach():
    from evoslam.config import SubmapConfig
    from evoslam.online.submap import Submap

    wall = np.stack([np.full(41, 2.0), np.linspace(-2.0, 2.0, 41)], axis=1)
    cfg = SubmapConfig(size=20.0, refresh=100)
    sm = Submap.start(0, np.zeros(3), cfg, reach=10.0)
    sm.insert(0, np.zeros(3), wall, np.ones(41, bool))
    # a scan placed 500 m away (a bad pose): the grid stops at 2 · (20 + 10) m
    sm.insert(1, np.array([500.0, 0.0, 0.0]), wall, np.ones(41, bool))
    side = sm.fine.values.shape[0] * sm.fine.res
    assert sm.hits.shape == sm.fine.values.shape
    assert 59.0 <= side <= 60.0 + 2 * sm.fine.res
    # without a reach (a grid sized for its scans, as the health check's) it never grows
    fixed = Submap.start(0, np.zeros(3), cfg)
    fixed.insert(0, np.array([30.0, 0.0, 0.0]), wall, np.ones(41, bool))
    assert fixed.fine.values.shape[0] * fixed.fine.res == pytest.approx(20.0)
