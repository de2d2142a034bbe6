"""Robustness of the online pipeline: the failure shapes of real logs and injected faults.

Each end-to-end test runs a simulated log of one failure shape (the built-in ``corridor``
and ``building`` worlds) or a fault (``[faults]``). Where a test guards against a failure,
it also shows the failure with the match judgement turned off (``UNJUDGED``: the pipeline
as it was before it), so that the test is known to fail without what it guards.
"""

from __future__ import annotations

import json
from functools import cache

import numpy as np
import pytest

from evoslam import faults, geometry, metrics
from evoslam.config import UNJUDGED, FaultConfig, RunConfig
from evoslam.config.base import flatten
from evoslam.io.carmen_writer import write_carmen
from evoslam.io.trajectory import Trajectory
from evoslam.online.graph import PoseGraph
from evoslam.online.quality import assess
from evoslam.online.submap import Field
from evoslam.online.verify import Gate, LoopEdge
from evoslam.run.steps import run
from evoslam.run.truth import Truth
from evoslam.sim import SimConfig, load_world, simulate
from evoslam.streams import Streams


@cache
def world(name: str, seed: int = 1):
    return simulate(load_world(name), None, seed)


@cache
def result(name: str, faults_: tuple = (), online: tuple = (), seed: int = 1) -> dict:
    """metrics.json of a run (defaults but ``online``'s (``section.key``, value) pairs, run
    seed ``seed``) on a simulated world (simulation seed 1), with its truth."""
    sim = world(name)
    sections: dict = {}  # the dotted online keys as tables (a tuple, to be cached)
    for key, value in online:
        sec, name = key.split(".")
        sections.setdefault(sec, {})[name] = value
    cfg = RunConfig(seed=seed, faults=dict(faults_), online=sections)
    out = run(sim.log, cfg, Truth(Trajectory(sim.log.times, sim.truth)))
    est, tru = out.poses, sim.truth
    step = geometry.relative(est[:-1], est[1:]) - geometry.relative(tru[:-1], tru[1:])
    return {
        **out.metrics.to_dict(),
        "max_step_error": float(np.hypot(step[:, 0], step[:, 1]).max()),
    }


def odometry_ate(name: str) -> float:
    sim = world(name)
    return metrics.trajectory_error(sim.log.times, sim.log.odom, sim.log.times, sim.truth)[0][
        "ate_rmse"
    ]


UNJ = tuple(flatten(UNJUDGED).items())
# the tests on the building world share its runs: one test worker for all of them
BUILDING = pytest.mark.xdist_group("building")


def test_a_featureless_corridor_is_not_mapped_worse_than_odometry():
    # points beyond a submap's known area pulled every step short and closures along the
    # corridor claimed 5 cm although nothing fixed them along it
    # along the axis the run is chaotic: one seed's error is a draw from a wide spread
    # (run seeds 1-18: 0.09-0.33 m), so the median of five seeds is what is checked
    runs = [result("corridor", seed=s) for s in range(1, 6)]
    ate = float(np.median([m["truth"]["ate_rmse"] for m in runs]))
    assert ate < 0.8 * odometry_ate("corridor")  # measured 0.157 vs 0.219 m
    # the corridor's axis is known to be unconstrained
    assert all(m["front_degenerate"] > 100 for m in runs)
    before = result("corridor", online=UNJ)
    assert before["truth"]["ate_rmse"] > odometry_ate("corridor")  # 0.542 m


@BUILDING
def test_dead_end_turnarounds_neither_drift_nor_jump():
    m = result("building")
    assert m["truth"]["ate_rmse"] < 0.08  # measured 0.045 m
    assert m["max_step_error"] < 0.1  # measured 0.038 m
    before = result("building", online=UNJ)
    # without the judgement both limits above fail (measured 0.441 m, 0.146 m)
    assert before["truth"]["ate_rmse"] > 0.3 and before["max_step_error"] > 0.1


@BUILDING
def test_false_loop_closures_are_kept_out():
    base = result("building")["truth"]["ate_rmse"]
    m = result("building", (("false_loops", 0.2),))
    f = m["faults"]
    assert f["false_loops_injected"] >= 20 and f["false_loops_accepted"] == 0  # 0 of 34
    assert m["truth"]["ate_rmse"] <= 1.1 * base
    # the same false closures without verification bend the map
    open_gate = result("building", (("false_loops", 0.2),), (("loop.check", False),))
    assert open_gate["faults"]["false_loops_accepted"] > 10
    assert open_gate["truth"]["ate_rmse"] > 1.0  # measured 10.3 m


@BUILDING
def test_as_many_false_closures_as_real_ones_are_kept_out_too():
    base = result("building")["truth"]["ate_rmse"]
    m = result("building", (("false_loops", 1.0),))
    assert m["faults"]["false_loops_injected"] >= 100 and m["faults"]["false_loops_accepted"] == 0
    assert m["truth"]["ate_rmse"] <= 1.1 * base


@BUILDING
def test_dropout_removes_its_share_and_costs_little():
    base = result("building")["truth"]["ate_rmse"]
    m = result("building", (("dropout", 0.2),))
    finite = np.isfinite(world("building").log.ranges).sum()
    assert m["faults"]["dropout_readings"] == pytest.approx(0.2 * finite, rel=0.02)
    assert m["truth"]["ate_rmse"] <= 1.5 * base  # measured 0.029 vs 0.045 m


@BUILDING
def test_slip_bursts_are_survived():
    m = result("building", (("slip", 10),))
    assert len(m["faults"]["slip_bursts"]) == 10
    assert m["truth"]["ate_rmse"] < 0.25  # measured 0.16 m (0.045 without the slips)
    before = result("building", (("slip", 10),), UNJ)
    assert before["truth"]["ate_rmse"] > 0.35  # measured 0.47 m


def test_a_slip_burst_shifts_every_later_odometry_pose():
    t = np.arange(50) * 0.1
    poses = geometry.integrate(np.zeros(3), np.tile([0.05, 0.0, 0.0], (49, 1)))
    out = faults.slipped(t, poses, np.array([[1.0, 1.0, 0.4, 0.2]]))
    np.testing.assert_allclose(out[:10], poses[:10])  # before the burst: unchanged
    step = geometry.relative(out[:-1], out[1:]) - geometry.relative(poses[:-1], poses[1:])
    assert step[:, 0].sum() == pytest.approx(0.4) and step[:, 2].sum() == pytest.approx(0.2)
    assert np.all(np.abs(step[25:]) < 1e-12)  # after it: the offset stays, no more motion


def test_faults_do_not_change_the_methods_random_choices():
    log = world("room").log
    a, ra = faults.inject(log, FaultConfig(dropout=0.1, slip=2), 5)
    b, rb = faults.inject(log, FaultConfig(dropout=0.1, slip=2), 5)
    np.testing.assert_array_equal(a.ranges, b.ranges)
    assert ra == rb and np.isnan(a.ranges).sum() > np.isnan(log.ranges).sum()
    # one stream per fault: slip bursts do not move when dropout is turned on
    _, rc = faults.inject(log, FaultConfig(slip=2), 5)
    assert rc["slip_bursts"] == ra["slip_bursts"]
    # and the faults' streams are not the run's: the room is too small for a false loop
    # to be drawn, so a run with false_loops makes every choice of a run without
    sim = world("room")
    plain = run(sim.log, RunConfig(seed=3))
    armed = run(sim.log, RunConfig(seed=3, faults={"false_loops": 0.5}))
    assert armed.metrics.faults is not None
    assert armed.metrics.faults["false_loops_injected"] == 0
    np.testing.assert_array_equal(plain.poses, armed.poses)
    assert Streams(5).rng("false").random() != np.random.default_rng(5).random()


def test_a_corridor_match_is_unconstrained_along_the_corridor_only():
    # two parallel walls along x (y = ±1.27), a scan between them: nothing fixes x
    res, cap = 0.05, 0.3
    ys = (np.arange(60) + 0.5) * res - 1.5
    values = np.minimum(np.abs(np.abs(ys) - 1.27), cap).astype(np.float32)
    fld = Field(np.repeat(values[:, None], 400, axis=1), np.array([-10.0, -1.5]), res, 0.1)
    x = np.linspace(-5, 5, 80)
    pts = np.concatenate(
        [np.stack([x, np.full(80, 1.27)], 1), np.stack([x, np.full(80, -1.27)], 1)]
    )
    q = assess(fld, pts, np.zeros(3), 0.02, 10.0, np.full(3, 0.005), (0.3, 0.1), 0.1)
    assert abs(q.weak[0]) > 0.99 and q.sigma_weak > 10  # x: no information
    assert np.sqrt(q.cov[1, 1]) < 0.02 and q.sigma_theta < 0.02  # y and heading: held


def chain(n: int = 60) -> PoseGraph:
    """A straight chain of n + 1 nodes 0.5 m apart, solved by iSAM2."""
    g = PoseGraph(np.zeros(3), np.array([0.01, 0.01, 0.002]), np.array([0.05, 0.05, 0.02]))
    for _ in range(n):
        g.add_node(np.array([0.5, 0.0, 0.0]), g.pose(g.n - 1) + np.array([0.5, 0.0, 0.0]))
    g.update()
    return g


def test_consensus_admits_a_correction_the_graph_did_not_expect():
    # closures to node 0 that all say node k lies 1 m short of where the chain puts it:
    # held back, then admitted together once three agree; a random one finds no partner
    g, gate = chain(), Gate(16.27)
    cov = np.diag([0.02, 0.02, 0.01]) ** 2

    def short(k: int, by: float = 1.0) -> LoopEdge:
        return LoopEdge(0, k, np.array([0.5 * k - by, 0.0, 0.0]), cov)

    assert gate.admit(short(50), g) == [] and gate.admit(short(53), g) == []
    rng = np.random.default_rng(1)
    odd = LoopEdge(0, 55, np.array([*rng.uniform(-5, 5, 2), rng.uniform(-3, 3)]), cov)
    assert gate.admit(odd, g) == []
    got = gate.admit(short(56), g)
    assert len(got) == 3 and all(e is not odd for e in got)
    assert len(gate.held) == 1 and gate.held[0] is odd


def test_consensus_needs_every_pair_to_agree():
    # three closures that all say node k lies 1 m short of the chain: a and b disagree with
    # each other across it (±0.2 m, σ 2 cm), c lies between them and is loose across it,
    # so c agrees with each; a group may not hold both a and b
    g, gate = chain(), Gate(16.27)
    tight = np.diag([0.02, 0.02, 0.01]) ** 2
    a = LoopEdge(0, 50, np.array([24.0, 0.2, 0.0]), tight)
    b = LoopEdge(0, 52, np.array([25.0, -0.2, 0.0]), tight)
    c = LoopEdge(0, 54, np.array([26.0, 0.0, 0.0]), np.diag([0.02, 0.15, 0.01]) ** 2)
    assert gate.admit(a, g) == [] and gate.admit(b, g) == []
    assert Gate.pairwise(a, c, g) < 16.27 and Gate.pairwise(b, c, g) < 16.27
    assert Gate.pairwise(a, b, g) > 16.27
    assert gate.admit(c, g) == []  # a star around c would have let all three in
    d = LoopEdge(0, 56, np.array([27.0, 0.2, 0.0]), tight)  # agrees with a and c
    got = gate.admit(d, g)
    assert len(got) == 3 and all(e is not b for e in got)


def test_a_contradicted_closure_is_not_held_for_consensus():
    # three closures that agree with each other 1 m short of the chain would enter
    # together; when the same scans were placed, where the graph agrees, against a submap
    # that shares scans with theirs, they are aliases and none is held back
    g, gate = chain(), Gate(16.27)
    cov = np.diag([0.02, 0.02, 0.01]) ** 2
    short = [LoopEdge(0, k, np.array([0.5 * k - 1.0, 0.0, 0.0]), cov) for k in (50, 53, 56)]
    assert all(gate.admit(e, g, lambda limit: True) == [] and gate.refused for e in short)
    assert gate.held == []
    asked: list[bool] = []
    right = LoopEdge(0, 57, np.array([28.5, 0.0, 0.0]), cov)
    assert gate.admit(right, g, lambda limit: asked.append(True) or True) == [right]  # in
    assert asked == [] and not gate.refused  # asked only of a closure the graph disagrees with


@BUILDING
def test_a_wide_laser_in_a_corridor_of_doors_keeps_its_aliases_out():
    # a 270° laser (1081 beams, 30 m) sees so much of the corridor that a match one door
    # period (4 m) along it fits without ambiguity along its weakest direction; the same
    # scans placed against the neighbouring submap (which shares scans) where the graph
    # agrees contradict it. Consensus let three such closures in: 0.49 m instead of 0.04
    sim = simulate(load_world("building"), SimConfig(fov=1.5 * np.pi, n_beams=1081), 1)
    out = run(sim.log, RunConfig(seed=1), Truth(Trajectory(sim.log.times, sim.truth)))
    m = out.metrics.to_dict()
    assert m["loops_by_consensus"] == 0 and m["loops_contradicted"] >= 1
    assert m["truth"]["ate_rmse"] < 0.1  # measured 0.036 (0.49 before)


def test_the_gates_calibration_is_bounded():
    gate = Gate(16.27)
    gate.recent = [1e6] * 50  # a window full of wrong closures
    assert gate.scale() == pytest.approx(4.0)
    gate.recent = [2.366 * 2] * 5  # too few to calibrate on
    assert gate.scale() == 1.0


def test_marginals_of_unsolved_nodes_follow_the_edges():
    g = chain(10)
    step = np.array([0.5, 0.0, 0.1])
    for _ in range(5):  # five nodes iSAM2 does not hold yet
        g.add_node(step, geometry.compose(g.pose(g.n - 1), step), np.diag([0.02, 0.02, 0.01]) ** 2)
    carried = g.marginal(g.n - 1)
    g.update()
    np.testing.assert_allclose(carried, g.isam.marginalCovariance(g.n - 1), rtol=1e-6, atol=1e-12)


def test_point_to_line_icp_recovers_a_known_motion():
    from evoslam.online.smooth import by_bearing, pl_icp

    sim = world("room")
    i = 100
    pts = [
        np.stack([r * np.cos(a), r * np.sin(a)], 1)
        for r, a in ((sim.log.ranges[j], sim.log.scan_angles(j)) for j in (i, i + 2))
    ]
    pts = [p[np.isfinite(p).all(1) & (np.hypot(*p.T) < 9.9)] for p in pts]
    truth = geometry.relative(sim.truth[i], sim.truth[i + 2])
    ref, th = by_bearing(pts[0], np.zeros(3))
    init = truth + np.array([0.05, -0.04, 0.03])
    pose, _, _, m = pl_icp(
        ref, th, np.zeros(3), np.ascontiguousarray(pts[1]), init, 15, 0.3, 0.1, 0.5, 6, 0.03
    )
    assert m > 50
    assert np.hypot(*(pose - truth)[:2]) < 0.01 and abs(pose[2] - truth[2]) < 0.003


def test_run_reports_faults_and_judgement(cli, tmp_path):
    sim = world("loops")  # the first 700 scans: far enough apart for false closures
    clf = tmp_path / "loops.clf"
    write_carmen(clf, sim.log.subset(np.arange(700)), odometry=True)
    cfg = tmp_path / "faults.toml"
    cfg.write_text("[faults]\ndropout = 0.1\nslip = 2\nfalse_loops = 0.2\n")
    r = cli("run", clf, "--out", tmp_path / "R", "--config", cfg)
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "R" / "metrics.json").read_text())
    assert m["faults"]["dropout"] == 0.1 and len(m["faults"]["slip_bursts"]) == 2
    assert m["faults"]["false_loops_injected"] >= 1 and m["faults"]["false_loops_accepted"] == 0
    assert {
        "front_ok",
        "front_degenerate",
        "front_rescued",
        "front_fallback",
        "loops_inconsistent",
    } <= set(m)
    bad = cli("run", clf, "--out", tmp_path / "P", "--config", cfg, "--pipeline", "path")
    assert bad.returncode == 2 and "false_loops" in bad.stderr and "Traceback" not in bad.stderr
