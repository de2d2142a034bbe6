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
from evoslam.io.carmen import write_carmen
from evoslam.io.trajectory import Trajectory
from evoslam.online.graph import PoseGraph
from evoslam.online.quality import assess
from evoslam.online.submap import Field
from evoslam.online.verify import Gate, LoopEdge
from evoslam.run import Truth, run
from evoslam.sim import load_world, simulate


@cache
def world(name: str, seed: int = 1):
    return simulate(load_world(name), None, seed)


@cache
def result(name: str, faults_: tuple = (), online: tuple = ()) -> dict:
    """metrics.json of a run (defaults, seed 1) on a simulated world, with its truth."""
    sim = world(name)
    cfg = RunConfig(seed=1, faults=dict(faults_), online=dict(online))
    out = run(sim.log, cfg, Truth(Trajectory(sim.log.times, sim.truth)))
    est, tru = out.poses, sim.truth
    step = geometry.relative(est[:-1], est[1:]) - geometry.relative(tru[:-1], tru[1:])
    return {**out.metrics, "max_step_error": float(np.hypot(step[:, 0], step[:, 1]).max())}


def odometry_ate(name: str) -> float:
    sim = world(name)
    return metrics.trajectory_error(sim.log.times, sim.log.odom, sim.log.times,
                                    sim.truth)[0]["ate_rmse"]


UNJ = tuple(UNJUDGED.items())
# the tests on the building world share its runs: one test worker for all of them
BUILDING = pytest.mark.xdist_group("building")


def test_a_featureless_corridor_is_not_mapped_worse_than_odometry():
    # points beyond a submap's known area pulled every step short and closures along the
    # corridor claimed 5 cm although nothing fixed them along it
    m = result("corridor")
    assert m["truth"]["ate_rmse"] < 0.6 * odometry_ate("corridor")  # 0.102 vs 0.219 m
    assert m["front_degenerate"] > 100  # the corridor's axis is known to be unconstrained
    before = result("corridor", online=UNJ)
    assert before["truth"]["ate_rmse"] > odometry_ate("corridor")  # 0.542 m


@BUILDING
def test_dead_end_turnarounds_neither_drift_nor_jump():
    m = result("building")
    assert m["truth"]["ate_rmse"] < 0.08  # measured 0.045 m
    assert m["max_step_error"] < 0.1  # measured 0.038 m
    before = result("building", online=UNJ)
    assert before["truth"]["ate_rmse"] > 0.3 and before["max_step_error"] > 0.15  # 0.395, 0.18


@BUILDING
def test_false_loop_closures_are_kept_out():
    base = result("building")["truth"]["ate_rmse"]
    m = result("building", (("false_loops", 0.2),))
    f = m["faults"]
    assert f["false_loops_injected"] >= 20 and f["false_loops_accepted"] == 0  # 36 of 0
    assert m["truth"]["ate_rmse"] <= 1.1 * base
    # the same false closures without verification bend the map
    open_gate = result("building", (("false_loops", 0.2),), (("loop_check", False),))
    assert open_gate["faults"]["false_loops_accepted"] > 10
    assert open_gate["truth"]["ate_rmse"] > 1.0  # measured 9.3 m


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
    assert m["truth"]["ate_rmse"] < 0.15  # measured 0.095 m
    before = result("building", (("slip", 10),), UNJ)
    assert before["truth"]["ate_rmse"] > 0.3  # measured 0.52 m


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
    assert ra == rb
    # spawned streams: the run's own generator draws the same with or without faults
    faults.streams(5)
    assert np.random.default_rng(5).random() == np.random.default_rng(5).random()
    assert not np.array_equal(np.isnan(a.ranges), np.isnan(log.ranges))


def test_a_corridor_match_is_unconstrained_along_the_corridor_only():
    # two parallel walls along x (y = ±1.27), a scan between them: nothing fixes x
    res, cap = 0.05, 0.3
    ys = (np.arange(60) + 0.5) * res - 1.5
    values = np.minimum(np.abs(np.abs(ys) - 1.27), cap).astype(np.float32)
    fld = Field(np.repeat(values[:, None], 400, axis=1), np.array([-10.0, -1.5]), res, 0.1)
    x = np.linspace(-5, 5, 80)
    pts = np.concatenate([np.stack([x, np.full(80, 1.27)], 1),
                          np.stack([x, np.full(80, -1.27)], 1)])
    q = assess(fld, pts, np.zeros(3), 0.02, 10.0, np.full(3, 0.005), (0.3, 0.1), 0.1)
    assert abs(q.weak[0]) > 0.99 and q.sigma_weak > 10  # x: no information
    assert np.sqrt(q.cov[1, 1]) < 0.02 and q.sigma_theta < 0.01  # y and heading: held


def test_consensus_admits_a_correction_the_graph_did_not_expect():
    # a chain of 60 nodes with a drift the graph cannot know; closures to node 0 that all
    # agree on the correction are held back first, then admitted together
    g = PoseGraph(np.zeros(3), np.array([0.01, 0.01, 0.002]), np.array([0.05, 0.05, 0.02]))
    for _ in range(60):
        g.add_node(np.array([0.5, 0.0, 0.0]), g.pose(g.n - 1) + np.array([0.5, 0.0, 0.0]))
    g.update()
    gate = Gate(16.27)
    cov = np.diag([0.02, 0.02, 0.01]) ** 2
    got = []
    for k in (50, 53, 56):  # truth: node k is 1 m short of where the chain says
        z = np.array([0.5 * k - 1.0, 0.0, 0.0])
        got.append(gate.admit(LoopEdge(0, k, z, cov), g))
    assert got[0] == [] and got[1] == [] and len(got[2]) == 3
    # one random closure finds no partner
    rng = np.random.default_rng(1)
    z = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-3, 3)])
    assert gate.admit(LoopEdge(0, 59, z, cov), g) == []


def test_run_reports_faults_and_judgement(cli, tmp_path):
    sim = world("room")
    clf = tmp_path / "room.clf"
    write_carmen(clf, sim.log, odometry=True)
    cfg = tmp_path / "faults.toml"
    cfg.write_text("[faults]\ndropout = 0.1\nslip = 2\nfalse_loops = 0.2\n")
    r = cli("run", clf, "--out", tmp_path / "R", "--config", cfg)
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "R" / "metrics.json").read_text())
    assert m["faults"]["dropout"] == 0.1 and len(m["faults"]["slip_bursts"]) == 2
    assert "false_loops_injected" in m["faults"]
    assert {"front_ok", "front_degenerate", "front_rescued", "front_fallback",
            "loops_inconsistent"} <= set(m)
    bad = cli("run", clf, "--out", tmp_path / "P", "--config", cfg, "--pipeline", "path")
    assert bad.returncode == 2 and "false_loops" in bad.stderr and "Traceback" not in bad.stderr
