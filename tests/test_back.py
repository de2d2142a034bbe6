"""The graph side's bookkeeping (which anchors a loop search brings up to date) and the pose
graph's recovery from what GTSAM cannot solve."""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import gtsam
import numpy as np
import pytest

from evoslam.config import OnlineConfig
from evoslam.online.graph import MAX_VAR, MIN_VAR, PoseGraph, _Factor, checked_cov
from evoslam.online.loops import SWEEP, candidates


@dataclass
class Light:
    anchor: int
    centre: np.ndarray
    finished: bool = True

    @property
    def local_poses(self) -> list[np.ndarray]:  # one scan, at the centre
        return [np.array([*self.centre, 0.0])]

    @property
    def scan_xy(self) -> np.ndarray:
        return np.asarray(self.centre, dtype=np.float64).reshape(1, 2)


class Estimates:
    """A graph's estimates as :func:`candidates` sees them: ``true`` (up to date) and
    ``known`` (what was last pulled); records which keys each call pulls."""

    def __init__(self, true: np.ndarray) -> None:
        self.true = true.copy()
        self.known = true.copy()
        self.pulled: list[set[int]] = []

    def __call__(self, keys: np.ndarray, pull: np.ndarray) -> np.ndarray:
        got = {int(k) for k in keys[pull]}
        self.pulled.append(got)
        self.known[list(got)] = self.true[list(got)]
        return self.known[keys]


def test_near_anchors_are_brought_up_to_date_and_far_ones_in_turn():
    oc = OnlineConfig()
    n = 3 * SWEEP + 5
    # anchors on a line 1 m apart, centres at the anchors
    poses = np.zeros((n, 3))
    poses[:, 0] = np.arange(n, dtype=float)
    subs = [Light(j, np.zeros(2)) for j in range(n)]
    est = Estimates(poses)
    # the far anchor 100 moved (a closure): it now lies where the robot is, at x = 0.5
    est.true[100] = [0.5, 0.0, 0.0]
    here = np.array([0.5, 0.0, 0.0])
    found_at = None
    cursor = 0
    for turn in range((n + SWEEP - 1) // SWEEP):
        ids, _, cursor = candidates(subs, est, here, n, oc, cursor)
        pulls = est.pulled[-1]
        # every anchor whose known estimate lies within twice the radius is pulled
        near = {j for j in range(n) if abs(est.known[j, 0] - 0.5) <= 2 * oc.loop.radius}
        assert near <= pulls | {100}
        assert len(pulls - near) <= SWEEP  # and at most SWEEP others
        if 100 in ids and found_at is None:
            found_at = turn
    # within one sweep over all anchors the moved one is found, nearest first
    assert found_at is not None
    assert candidates(subs, est, here, n, oc, cursor)[0][0] == 100


def test_every_anchor_is_brought_up_to_date_in_turn_while_the_map_grows():
    oc = OnlineConfig()
    far = np.array([1e4, 0.0, 0.0])  # the robot far from every anchor: only the sweep pulls
    n0, total = 300, 900
    poses = np.zeros((total, 3))
    poses[:, 0] = np.arange(total, dtype=float)
    est = Estimates(poses)
    subs = [Light(j, np.zeros(2)) for j in range(n0)]
    last = dict.fromkeys(range(n0), 0)  # the call that last pulled each anchor
    worst = 0
    cursor = 0
    for call in range(1, 1400):
        if call % 7 == 0 and len(subs) < total:  # a submap finished every few searches
            last[len(subs)] = call
            subs.append(Light(len(subs), np.zeros(2)))
        _, _, cursor = candidates(subs, est, far, len(subs), oc, cursor)
        for j in est.pulled[-1]:
            worst = max(worst, call - last[j])
            last[j] = call
    n = len(subs)
    assert worst <= -(-n // SWEEP) + 1  # at most ⌈n / SWEEP⌉ searches between two pulls
    assert max(1399 - c for c in last.values()) <= -(-n // SWEEP) + 1


def test_unfinished_and_recent_submaps_are_no_candidates():
    oc = OnlineConfig()
    subs = [
        Light(0, np.zeros(2)),
        None,
        Light(2, np.zeros(2), finished=False),
        Light(3, np.zeros(2)),
    ]
    est = Estimates(np.zeros((4, 3)))
    assert candidates(subs, est, np.zeros(3), 4, oc, 0)[0] == [0, 3]
    assert candidates(subs, est, np.zeros(3), 3, oc, 0)[0] == [0]  # 3 is too recent


def _chain(n: int = 12) -> tuple[PoseGraph, np.ndarray]:
    """A pose graph of ``n`` nodes 1 m apart along x (the front-end's chain)."""
    g = PoseGraph(np.zeros(3), np.array([0.02, 0.02, 0.01]), np.array([0.05, 0.05, 0.02]))
    truth = np.zeros((n, 3))
    truth[:, 0] = np.arange(n, dtype=float)
    for k in range(1, n):
        g.add_node(np.array([1.0, 0.0, 0.0]), truth[k])
    g.update()
    return g, truth


def test_an_indeterminate_system_is_recovered_from_and_recorded():
    g, truth = _chain()
    # a factor GTSAM cannot eliminate (NaN measurement), entered past the checks of
    # add_loop: iSAM2 raises "Indeterminate linear system" on this update
    bad = gtsam.BetweenFactorPose2(2, 9, gtsam.Pose2(np.nan, 0.0, 0.0), g.loop_noise)
    g._add(_Factor("loop", bad, 2, 9))
    g.add_loop(3, 8, np.array([5.0, 0.0, 0.0]))  # a good closure in the same update
    g.update()
    assert len(g.recoveries) == 1 and "Indeterminate" in g.recoveries[0]
    assert "new loop closures left out" in g.recoveries[0]
    assert np.allclose(g.poses(), truth, atol=1e-6)
    g.add_node(np.array([1.0, 0.0, 0.0]), np.array([12.0, 0.0, 0.0]))  # it goes on
    g.update()
    assert np.allclose(g.optimise_batch()[-1], [12.0, 0.0, 0.0], atol=1e-6)


def test_a_front_end_edge_gtsam_cannot_solve_falls_back_to_the_odometry_noise():
    g, _truth = _chain()
    # a covariance so certain that elimination fails, entered past gaussian()'s clamp
    noise = gtsam.noiseModel.Gaussian.Covariance(np.diag([1e-24, 1e-24, 1e-4]))
    bad = gtsam.BetweenFactorPose2(11, 12, gtsam.Pose2(1.0, 0.0, 0.0), noise)
    g._add(_Factor("edge", bad, 11, 12, np.array([1.0, 0.0, 0.0])))
    g._values.insert(12, gtsam.Pose2(12.0, 0.0, 0.0))
    g._estimate[12] = [12.0, 0.0, 0.0]
    g.n += 1
    g.update()
    assert any("odometry noise" in r for r in g.recoveries)
    assert np.allclose(g.poses()[-1], [12.0, 0.0, 0.0], atol=1e-6)


def test_measurements_that_are_not_measurements_are_left_out_or_made_safe():
    g, truth = _chain()
    g.add_loop(2, 9, np.array([np.inf, 0.0, 0.0]))  # not finite
    g.add_loop(4, 4, np.array([0.0, 0.0, 0.0]))  # a node with itself
    g.add_loop(2, 40, np.array([1.0, 0.0, 0.0]))  # a node the graph does not hold
    # a covariance that is not finite: left out (a zero-sigma noise would be a hard constraint)
    assert not g.add_loop(2, 9, np.array([7.0, 0.0, 0.0]), np.full((3, 3), np.nan))
    # a covariance far too certain for GTSAM's elimination is clamped, not fatal
    assert g.add_loop(3, 8, np.array([5.0, 0.0, 0.0]), np.diag([1e-30, 1e-30, 1e-30]))
    g.add_node(np.array([np.nan, 0.0, 0.0]), np.array([np.nan, 0.0, 0.0]))
    g.update()
    assert len(g.recoveries) == 5  # four closures left out, one edge entered as unknown
    assert g.loops == 1
    est = g.optimise_batch()
    assert np.all(np.isfinite(est)) and np.allclose(est[:12], truth, atol=1e-6)
    assert np.allclose(checked_cov(np.diag([1e-30, 1.0, 1e30])), np.diag([MIN_VAR, 1.0, MAX_VAR]))
    assert checked_cov(np.full((3, 3), np.nan)) is None


def test_a_batch_optimisation_with_a_factor_it_cannot_use_gives_a_finite_estimate():
    g, truth = _chain()
    g.graph.add(gtsam.BetweenFactorPose2(1, 6, gtsam.Pose2(np.nan, 0.0, 0.0), g.loop_noise))
    est = g.optimise_batch()  # LM itself gives up on the step (its error is NaN)
    assert np.all(np.isfinite(est)) and np.allclose(est, truth, atol=1e-6)
    assert g.recoveries == []
    # a factor LM cannot evaluate at all (a node the estimate lacks): iSAM2's estimate kept
    g.graph.add(gtsam.BetweenFactorPose2(1, 99, gtsam.Pose2(1.0, 0.0, 0.0), g.loop_noise))
    est = g.optimise_batch()
    assert np.all(np.isfinite(est)) and np.allclose(est, truth, atol=1e-6)
    assert len(g.recoveries) == 1 and "iSAM2's estimate kept" in g.recoveries[0]


def test_a_closure_the_graph_leaves_out_is_not_counted_linked_or_replayed():
    from evoslam.config import RunConfig
    from evoslam.online.back import Back, Step
    from evoslam.online.verify import LoopEdge

    cfg = RunConfig.model_validate({"online": {"loop": {"check": False}}})
    back = Back(cfg)
    for k in range(30):
        back.step(Step(k, np.array([float(k), 0.0, 0.0]), None, np.zeros((0, 2)), k % 10 == 0))
    bad = LoopEdge(0, 27, np.array([27.0, 0.0, 0.0]), np.full((3, 3), np.nan))
    assert back._enter(bad) == 0
    assert (
        back.stats["loops_accepted"] == 0
        and back.closures == []
        and back.reach.links
        == {
            (0, 1): 10.0,
            (1, 2): 10.0,
        }
    )
    assert any("not a measurement" in r for r in back.graph.recoveries)
    assert back.reach.tied == set()  # left out: it ties nothing
    good = LoopEdge(0, 27, np.array([27.0, 0.0, 0.0]), np.eye(3) * 1e-4)
    assert back._enter(good) == 1
    assert back.stats["loops_accepted"] == 1 and len(back.closures) == 1
    assert back.reach.links[(0, 2)] == 7.0
    assert back.reach.tied == {(0, 2)}  # submap 0 (its anchor, node 0) and node 27's submap, 2
    told: list[LoopEdge] = []  # a closure source (the faults') is told what entered
    source = SimpleNamespace(entered=told.append)
    false = LoopEdge(10, 28, np.array([18.0, 0.0, 0.0]), np.eye(3) * 1e-4, by=source)
    assert back._enter(false) == 1
    assert told == [false] and back.stats["loops_accepted"] == 1  # not the searches'
    assert back.reach.tied == {(0, 2)}  # an injected closure ties nothing
    assert back.closures[-1] == (10, 28, back.now, True)


def test_a_closure_is_contradicted_by_the_same_scan_where_the_graph_agrees():
    from evoslam.config import RunConfig
    from evoslam.online.back import Back, Step
    from evoslam.online.verify import LoopEdge

    back = Back(RunConfig())
    for k in range(30):
        back.step(Step(k, np.array([float(k), 0.0, 0.0]), None, np.zeros((0, 2)), k % 10 == 0))
    tight = np.eye(3) * 1e-4
    agrees = LoopEdge(0, 27, np.array([27.0, 0.0, 0.0]), tight)  # where the chain has it
    alias = LoopEdge(0, 27, np.array([23.0, 0.0, 0.0]), tight)  # 4 m along: a door on
    a, b = SimpleNamespace(nodes=[0, 1, 2, 3]), SimpleNamespace(nodes=[2, 3, 4, 5])
    far = SimpleNamespace(nodes=[8, 9])
    limit = back.gate.limit()
    assert back._contradicted(a, alias, [(a, alias), (b, agrees)], limit)  # one map there
    assert not back._contradicted(a, alias, [(a, alias), (far, agrees)], limit)  # two maps
    assert not back._contradicted(b, agrees, [(a, alias), (b, agrees)], limit)  # the graph's
    other = LoopEdge(0, 27, np.array([31.0, 0.0, 0.0]), tight)  # the graph disagrees with it
    assert not back._contradicted(a, alias, [(a, alias), (b, other)], limit)
    # loose: the graph agrees with it, and so does the alias (no contradiction between them)
    loose = LoopEdge(0, 27, np.array([25.0, 0.0, 0.0]), np.eye(3) * 4.0)
    g = back.graph
    assert g.consistency(0, 27, loose.z, loose.cov) <= limit
    assert not back._contradicted(a, alias, [(a, alias), (b, loose)], limit)


def test_a_candidate_tied_to_a_nearer_searched_one_is_not_searched():
    from evoslam.online.loops import untied

    assert untied([5, 2, 9], set()) == [0, 1, 2]
    assert untied([5, 2, 9], {(2, 5)}) == [0, 2]  # 2 is tied to the nearer 5
    assert untied([5, 2, 9], {(5, 9)}) == [0, 1]
    # 9 is tied only to 2, which is not searched (tied to 5): 9 is searched
    assert untied([5, 2, 9], {(2, 5), (2, 9)}) == [0, 2]
    assert untied([5, 2, 9], {(2, 9)}) == [0, 1]  # 9 tied to the nearer, searched 2


def _room_scan(x: float) -> np.ndarray:
    """The returns (robot frame, by bearing) of a robot at (x, 0) facing +x in a room
    whose walls are x = 10 and y = ±2: 181 beams over the half plane ahead."""
    a = np.linspace(-np.pi / 2, np.pi / 2, 181)
    c, s = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore"):
        t = np.minimum(
            np.where(c > 1e-9, (10.0 - x) / c, np.inf), np.where(s != 0, 2.0 / np.abs(s), np.inf)
        )
    return np.stack([t * c, t * s], axis=1)


def test_scan_to_scan_edges_take_a_stretch_out_of_the_front_end_steps():
    """The front-end's steps 5 % too long (as a submap match makes them where the scan sees
    what the submap did not): with the scan-to-scan ICP edges the graph's steps follow the
    scans (the true 0.2 m), without them the front-end; never with the odometry method."""
    from evoslam.config import RunConfig
    from evoslam.online.back import Back, Step

    steps = {}
    for name, icp, method in (("on", 5.0, "hom"), ("off", 0.0, "hom"), ("odo", 5.0, "odometry")):
        cfg = RunConfig.model_validate({"method": method, "online": {"backend": {"scan_icp": icp}}})
        back = Back(cfg)
        for k in range(31):
            pose = np.array([0.2 * k * 1.05, 0.0, 0.0])
            cov = np.diag([0.01, 0.01, 0.005]) ** 2 if k else None
            back.step(Step(k, pose, cov, _room_scan(0.2 * k), k % 20 == 0))
        out = back.end()
        steps[name] = np.diff(out.nodes[:, 0])
        assert out.stats["scan_edges"] == (30 if name == "on" else 0)
    assert abs(steps["on"].mean() - 0.2) < 0.003  # most of the 0.01 m stretch gone
    assert abs(steps["off"].mean() - 0.21) < 1e-6 and abs(steps["odo"].mean() - 0.21) < 1e-6


def test_free_heading_keeps_the_translation_and_frees_the_turn():
    from evoslam.online.quality import free_heading

    a = np.array([[4.0, 1.0, 0.5], [1.0, 3.0, -0.2], [0.5, -0.2, 2.0]]) * 1e-4
    f = free_heading(a, 0.7)
    np.testing.assert_array_equal(f[:2, :2], a[:2, :2])
    assert (f[2, :2] == 0).all() and (f[:2, 2] == 0).all() and f[2, 2] == pytest.approx(0.49)
    assert a[2, 2] == 2e-4  # the input is left alone


def test_scan_edges_leave_the_heading_to_the_front_end():
    """The scans say the robot drives straight; the front-end says it turns 0.002 rad a
    step (as a submap bounds it). The scan edge measures the step's translation only, so
    the graph's headings are the front-end's."""
    from evoslam.config import RunConfig
    from evoslam.online.back import Back, Step

    cfg = RunConfig.model_validate({"online": {"backend": {"scan_icp": 5.0}}})
    back = Back(cfg)
    for k in range(31):
        pose = np.array([0.2 * k, 0.0, 0.002 * k])
        cov = np.diag([0.01, 0.01, 0.005]) ** 2 if k else None
        back.step(Step(k, pose, cov, _room_scan(0.2 * k), k % 20 == 0))
    out = back.end()
    assert out.stats["scan_edges"] == 30
    np.testing.assert_allclose(np.diff(out.nodes[:, 2]), 0.002, atol=2e-5)


def test_scan_edges_auto_turn_on_for_a_laser_whose_beams_move():
    """ "auto" (the default): the scan edges' κ for an interlaced laser, none for one whose
    beams stay put; a number is kept."""
    from evoslam.config import RunConfig
    from evoslam.online.back import SCAN_KAPPA, resolve_scan_edges
    from evoslam.sim import SimConfig, load_world, simulate

    plain = simulate(load_world("room"), SimConfig(), 1).log.subset(np.arange(20))
    inter = simulate(load_world("room"), SimConfig(interlace=4), 1).log.subset(np.arange(20))
    auto = RunConfig()
    assert auto.online.backend.scan_icp == "auto"
    assert resolve_scan_edges(auto, inter.varying_beams).online.backend.scan_icp == SCAN_KAPPA > 0
    assert resolve_scan_edges(auto, plain.varying_beams).online.backend.scan_icp == 0.0
    fixed = RunConfig.model_validate({"online": {"backend": {"scan_icp": 2.0}}})
    assert resolve_scan_edges(fixed, plain.varying_beams).online.backend.scan_icp == 2.0
    on = resolve_scan_edges(auto, inter.varying_beams).model_dump()
    off = auto.model_dump()
    assert on["online"]["backend"].pop("scan_icp") == SCAN_KAPPA
    off["online"]["backend"].pop("scan_icp")
    assert on == off  # nothing else changed
