"""The online pipeline: motion filter, interpolation, matcher, robust graph, bad input, e2e."""

from __future__ import annotations

import json
import tomllib
from functools import cache

import numpy as np
import pytest

from evoslam import geometry, metrics
from evoslam.config import OnlineConfig, RunConfig, SubmapConfig
from evoslam.io import read_log
from evoslam.io.carmen_writer import write_carmen
from evoslam.io.trajectory import read_tum
from evoslam.log import Log
from evoslam.online.final import global_field, match_all, rematch
from evoslam.online.graph import PoseGraph
from evoslam.online.mapper import beam_ends
from evoslam.online.matcher import Search, evolve, match
from evoslam.online.motion import check_input, interpolate_poses, motion_filter, scan_points
from evoslam.online.pipeline import run_online
from evoslam.online.submap import Submap
from evoslam.sim import load_world, simulate


@cache
def loops_world():
    res = simulate(load_world("loops"), None, 1)
    return res.log, res.truth


# the final passes' settings in these tests: 5 cm cells and field, no prior, one round
FINAL = {"res": 0.05, "sigma": 0.05, "w_xy": 0.0, "w_th": 0.0, "iterations": 10, "rounds": 1}


def straight_log(n: int, step: float, turn: float = 0.0, dt: float = 0.1) -> Log:
    odom = geometry.integrate(np.zeros(3), np.tile([step, 0.0, turn], (n - 1, 1)))
    angles = np.linspace(-np.pi / 2, np.pi / 2, 31)
    return Log(np.arange(n) * dt, np.full((n, 31), 2.0), angles, odom, 10.0)


def test_motion_filter_travel_turn_and_time():
    cfg = OnlineConfig(motion={"min_travel": 0.2, "min_turn": 0.1, "max_interval": 10.0})
    lg = straight_log(41, 0.0501)
    idx = motion_filter(lg.odom, lg.times, np.ones(41, bool), cfg)
    assert list(idx) == list(range(0, 41, 4))  # every 0.2 m
    lg = straight_log(21, 0.0, turn=0.0501)
    idx = motion_filter(lg.odom, lg.times, np.ones(21, bool), cfg)
    assert list(idx) == list(range(0, 21, 2))  # every 0.1 rad
    lg = straight_log(30, 0.0, dt=1.0)
    idx = motion_filter(lg.odom, lg.times, np.ones(30, bool), cfg)
    assert list(idx) == [0, 10, 20]  # standing still: every 10 s
    usable = np.ones(41, bool)
    usable[4] = False
    idx = motion_filter(straight_log(41, 0.0501).odom, np.arange(41) * 0.1, usable, cfg)
    assert 4 not in idx and 5 in idx


def test_interpolation_gives_a_pose_per_scan():
    lg = straight_log(9, 0.1)
    index = np.array([0, 4, 8])
    corrected = lg.odom[index] + [0.0, 0.3, 0.0]  # the processed scans moved sideways
    poses = interpolate_poses(lg.odom, lg.times, index, corrected)
    assert poses.shape == (9, 3) and np.isfinite(poses).all()
    np.testing.assert_allclose(poses[index], corrected)
    np.testing.assert_allclose(poses[:, 1], 0.3, atol=1e-12)  # carried by odometry
    np.testing.assert_allclose(poses[:, 0], lg.odom[:, 0], atol=1e-12)


def test_matcher_recovers_a_known_offset():
    log, truth = loops_world()
    oc = OnlineConfig()
    sm = Submap.start(0, truth[0], SubmapConfig(size=40.0, resolution=0.05, field_sigma=0.1))
    for i in range(0, 10):  # a few scans at their true poses
        ends, hit = beam_ends(log, i, 0.1, 30.0)
        sm.insert(i, truth[i], ends, hit)
    pts = scan_points(log, 12, oc)
    true_local = sm.to_local(truth[12])
    guess = true_local + np.array([0.12, -0.1, 0.06])
    s = Search("hom", 32, 8, np.array([0.3, 0.3, 0.15]))
    pose, like, _ = match(sm.fine, pts, guess, guess, s, np.random.default_rng(0), 10)
    err = geometry.relative(true_local, pose)
    assert np.hypot(err[0], err[1]) < 0.03 and abs(err[2]) < 0.01
    assert like > 0.8


def test_a_match_far_from_its_prediction_carries_the_difference_in_its_covariance():
    """A scan that fits 2.7 σ from odometry's prediction (inside the gate, beyond
    ``front.doubt``) keeps its pose; its edge may be moved back towards the prediction in
    the measure its submap did not see the scan: the covariance grows by the two poses'
    spread times the unseen share — by half of it against a submap of half the beams, by
    next to nothing against one that saw everything (then odometry is what is wrong)."""
    from evoslam.online.frontend import FrontMatch, match_scan
    from evoslam.online.quality import mahalanobis2, odometry_cov

    log, truth = loops_world()
    step = np.array([2.0, 0.0, 0.0])  # odometry's σ: 0.02 m + 10 % of the step
    odo = odometry_cov(step, OnlineConfig().motion.odom_noise)

    # the submap's frame turned against the scans' (a spread in another frame would show)
    anchor = truth[0] + np.array([0.0, 0.0, 0.5])
    across = geometry.transform_points(np.array([0.0, 0.0, -0.5]), np.array([[0.0, 0.6]]))[0]

    def matched(beams: slice, doubt: float) -> tuple[FrontMatch, np.ndarray, np.ndarray]:
        sm = Submap.start(0, anchor, SubmapConfig(size=40.0, resolution=0.05, field_sigma=0.1))
        for i in range(0, 10):
            ends, hit = beam_ends(log, i, 0.1, 30.0)
            sm.insert(i, truth[i], ends[beams], hit[beams])
        true_local = sm.to_local(truth[12])
        pred = true_local + np.array([*across, 0.0])  # across the corridor: the scan says
        oc = OnlineConfig.model_validate({"front": {"doubt": doubt}})
        fm = match_scan(
            sm, scan_points(log, 12, oc), pred, step, "hom", oc, np.random.default_rng(3)
        )
        return fm, true_local, pred

    weights = {}
    for name, beams in (("half", slice(0, 90)), ("all", slice(None))):
        fm, true_local, pred = matched(beams, 4.0)
        off, _, _ = matched(beams, 0.0)
        far, _, _ = matched(beams, 30.0)
        err = geometry.relative(true_local, fm.local)
        assert np.hypot(err[0], err[1]) < 0.06 and fm.verdict in ("ok", "degenerate")
        d = fm.local - pred
        assert 4.0 < mahalanobis2(d, odo + fm.scan_cov) < OnlineConfig().front.gate
        np.testing.assert_array_equal(fm.local, off.local)
        np.testing.assert_array_equal(far.cov, off.cov)  # within doubt: as before
        extra = fm.cov - off.cov
        weights[name] = float(d @ extra @ d) / float(d @ d) ** 2
        np.testing.assert_allclose(extra, weights[name] * np.outer(d, d), atol=1e-12)
    assert 0.3 < weights["half"] < 0.7 and weights["all"] < 0.05


def test_the_compiled_hom_search_finds_what_the_generic_core_finds():
    """The pose search's HOM, compiled, against the evolutionary core's loop running the
    same operators: over 40 predictions off by up to 0.2 m and 0.1 rad, both find the pose
    the scan fits (the searches alone, no refinement) as often and as well."""
    log, truth = loops_world()
    oc = OnlineConfig()
    sm = Submap.start(0, truth[0], SubmapConfig(size=40.0, resolution=0.05, field_sigma=0.1))
    for i in range(0, 10):
        ends, hit = beam_ends(log, i, 0.1, 30.0)
        sm.insert(i, truth[i], ends, hit)
    pts = scan_points(log, 12, oc)
    true_local = sm.to_local(truth[12])
    s = Search("hom", 32, 8, np.array([0.3, 0.3, 0.15]), 0.0, 0.0, oc.search)
    rng = np.random.default_rng(5)
    got: dict[bool, list[tuple[float, float]]] = {True: [], False: []}
    for n in range(40):
        guess = true_local + rng.uniform(-1, 1, 3) * [0.2, 0.2, 0.1]
        for compiled in (True, False):
            f = evolve(sm.fine, pts, guess, guess, s, np.random.default_rng(n), compiled)
            assert f.evaluations == len(f.scores) == 32 + 8 * 31 * oc.search.n_mutation
            assert f.score in f.scores  # a candidate scored (HOM may draw past the best)
            err = geometry.relative(true_local, f.pose)
            got[compiled].append((float(np.hypot(err[0], err[1])), f.score))
    fast, ref = np.array(got[True]), np.array(got[False])
    assert np.mean(fast[:, 0] < 0.05) >= np.mean(ref[:, 0] < 0.05) - 0.1
    assert np.mean(fast[:, 0] < 0.05) >= 0.8
    assert abs(fast[:, 1].mean() - ref[:, 1].mean()) < 0.02
    # the same generator, the same search
    a = evolve(sm.fine, pts, guess, guess, s, np.random.default_rng(9))
    b = evolve(sm.fine, pts, guess, guess, s, np.random.default_rng(9))
    assert np.array_equal(a.poses, b.poses) and a.score == b.score


def square(n_side: int = 10) -> np.ndarray:
    """True poses on a 4 m square, counter-clockwise."""
    steps = np.tile([0.4, 0.0, 0.0], (4 * n_side, 1))
    steps[n_side - 1 :: n_side, 2] = np.pi / 2
    return geometry.integrate(np.zeros(3), steps[:-1])


@pytest.mark.parametrize(("robust", "k"), [("huber", 1.0), ("cauchy", 3.0)])
def test_robust_loop_closure_survives_a_wrong_constraint(robust, k):
    truth = square()
    n = len(truth)
    rng = np.random.default_rng(0)
    rel = geometry.increments(truth)
    drift = rel + np.array([0.0, 0.0, 0.003])  # heading drift: the loop does not close
    right = [(0, n - 1), (1, n - 2), (2, n - 3)]
    wrong = (5, 25)  # a closure between opposite sides of the square

    def solve(kind: str, k: float, with_wrong: bool) -> float:
        g = PoseGraph(
            truth[0], np.array([0.02, 0.02, 0.005]), np.array([0.05, 0.05, 0.02]), kind, k
        )
        for r in drift:
            g.add_node(r, geometry.compose(g.pose(g.n - 1), r))
        for i, j in right:
            g.add_loop(i, j, geometry.relative(truth[i], truth[j]) + rng.normal(0, 1e-3, 3))
        if with_wrong:
            g.add_loop(*wrong, np.array([0.3, 0.2, 0.1]))
        est = g.optimise_batch()
        return float(np.abs(est[:, :2] - truth[:, :2]).max())

    odom_err = float(np.abs(geometry.integrate(truth[0], drift)[:, :2] - truth[:, :2]).max())
    assert solve(robust, k, False) < 0.25 * odom_err  # the right closures fix the drift
    assert solve(robust, k, True) < 0.1  # the wrong closure is down-weighted
    assert solve(robust, 1e6, True) > 1.0  # as a Gaussian edge it bends the map


def test_bad_input_is_counted_and_every_scan_gets_a_pose():
    log, _ = loops_world()
    lg = log.subset(np.arange(300))
    lg.times = lg.times.copy()
    lg.times[50] = lg.times[40]  # backwards
    lg.odom = lg.odom.copy()
    lg.odom[100:] += [5.0, 0.0, 0.0]  # an odometry jump
    lg.ranges = lg.ranges.copy()
    lg.ranges[150] = 0.0  # no valid reading
    chk = check_input(lg, OnlineConfig())
    assert chk.counts == {
        "time_backwards": 1,
        "odometry_jumps": 1,
        "empty_scans": 1,
        "bad_odometry": 0,
    }
    poses, info = run_online(lg, RunConfig())
    assert poses.shape == (300, 3) and np.isfinite(poses).all()
    assert len(info.warnings) == 3
    step = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    assert step.max() < 1.0  # the jump is not in the result


def test_final_rematch_pulls_a_displaced_scan_back_onto_the_map():
    log, truth = loops_world()
    idx = np.arange(0, 60, 2)
    ends, hits = zip(*(beam_ends(log, int(i), 0.1, 30.0) for i in idx), strict=True)
    poses = truth[idx].copy()
    poses[15] += [0.06, -0.05, 0.02]  # one scan off by 8 cm and 1.1 deg

    def step_error(p):  # error of each step between consecutive scans (gauge-free)
        d = geometry.relative(p[:-1], p[1:]) - geometry.relative(truth[idx][:-1], truth[idx][1:])
        return np.hypot(d[:, 0], d[:, 1]), np.abs(d[:, 2])

    assert step_error(poses)[0][14] > 0.07
    t, th = step_error(rematch(poses, list(ends), list(hits), **FINAL))
    assert t[14] < 0.015 and t[15] < 0.015 and th[14] < 0.003 and th[15] < 0.003  # 3, 7 mm
    assert np.delete(t, [14, 15]).max() < 0.03  # the rest stays in place (measured 2 cm)


def test_final_map_places_a_wall_between_cell_centres():
    x = np.arange(-1.0, 1.0, 0.01)
    wall = np.stack([x, np.full_like(x, 1.013)], -1)  # 1.3 cm above a cell's lower edge
    poses = np.zeros((2, 3))
    ends, hits = [wall, wall], [np.ones(len(x), bool)] * 2
    plain, origin = global_field(poses, ends, hits, 0.05).crop([-1.5, -0.5], [1.5, 2.0])
    sub, origin2 = global_field(poses, ends, hits, 0.05, centroids=True).crop(
        [-1.5, -0.5], [1.5, 2.0]
    )
    assert np.allclose(origin, origin2)
    col = int((0.0 - origin[0]) / 0.05)
    row = int((1.125 - origin[1]) / 0.05)  # the cell centre two cells above the wall's
    assert abs(plain[row, col] - 0.1) < 1e-6  # to the wall cell's centre (1.025)
    assert abs(sub[row, col] - 0.112) < 1e-3  # to the wall itself


def test_skipped_scans_are_matched_to_the_final_map():
    log, truth = loops_world()
    idx = np.arange(0, 60, 2)  # the processed scans; the odd ones were skipped
    ends, hits = zip(*(beam_ends(log, int(i), 0.1, 30.0) for i in idx), strict=True)
    fields = []
    done = rematch(truth[idx], list(ends), list(hits), **FINAL, extra=fields.append)
    assert len(fields) == 1
    odd = idx + 1
    guess = truth[odd] + [0.05, -0.04, 0.015]  # interpolation off by 6 cm and 0.9 deg
    pts = [scan_points(log, int(i), OnlineConfig()) for i in odd]
    out = match_all(fields[0], 0.05, guess, pts, 0.0, 0.0, 10)

    def step_error(p):  # the step from each processed scan to the skipped one after it
        d = geometry.relative(done, p) - geometry.relative(truth[idx], truth[odd])
        return np.hypot(d[:, 0], d[:, 1]), np.abs(geometry.wrap(d[:, 2]))

    assert np.median(step_error(guess)[0]) > 0.06
    t, th = step_error(out)
    assert np.median(t) < 0.025 and th.max() < 0.006  # measured 1.8 cm, 0.004 rad


def test_online_end_to_end_on_the_loops_world():
    log, truth = loops_world()
    poses, info = run_online(log, RunConfig(seed=1))
    m, _ = metrics.trajectory_error(log.times, poses, log.times, truth)
    raw, _ = metrics.trajectory_error(log.times, log.odom, log.times, truth)
    assert info.loops_accepted >= 1
    assert m["ate_rmse"] < 0.1 * raw["ate_rmse"]
    assert m["ate_rmse"] < 0.25  # measured 0.08 (raw odometry 5.5)


def test_same_result_from_carmen_and_a_converted_bag(cli, tmp_path):
    log, truth = loops_world()
    n = 400
    clf = tmp_path / "small.clf"
    write_carmen(clf, log.subset(np.arange(n)), odometry=True)
    bag = tmp_path / "small.bag"
    assert cli("convert", clf, bag).returncode == 0
    # the bag holds what the CARMEN file holds, to the float32 of its fields
    a, b = read_log(clf), read_log(bag)
    np.testing.assert_allclose(a.times, b.times, atol=1e-6)
    np.testing.assert_allclose(a.odom, b.odom, atol=1e-6)
    np.testing.assert_allclose(a.ranges, b.ranges, rtol=1e-6, atol=1e-6)
    assert b.n_beams == log.n_beams
    # ... and the runs are equally good: a last-bit difference may flip one decision of the
    # search early (the run is chaotic in that sense), never the quality of the map
    settings = tmp_path / "settings.toml"
    settings.write_text("[online.final]\nrounds = 0\n[online.smooth]\nenabled = false\n")
    errors = {}
    for method in ("odometry", "hom"):
        outs = []
        for src, name in ((clf, "A"), (bag, "B")):
            out = tmp_path / f"{name}-{method}"
            r = cli("run", src, "--out", out, "--config", settings, "--method", method)
            assert r.returncode == 0, r.stderr
            outs.append(read_tum(out / "trajectory.tum"))
        assert len(outs[0]) == len(outs[1]) == n
        if method == "odometry":  # nothing searched: the same poses to the fields' precision
            np.testing.assert_allclose(outs[0].poses, outs[1].poses, atol=1e-5)
        errors[method] = [
            metrics.trajectory_error(o.times, o.poses, log.times[:n], truth[:n])[0]["ate_rmse"]
            for o in outs
        ]
    hom = errors["hom"]
    assert max(hom) < 0.2 * min(errors["odometry"])  # both runs correct the drift ...
    assert abs(hom[0] - hom[1]) < 0.25 * min(hom) + 0.005  # ... equally well
    m = json.loads((tmp_path / "A-hom" / "metrics.json").read_text())
    assert m["pipeline"] == "online" and m["method"] == "hom" and m["processed_scans"] > 0
    assert m["scan_edges"] == 0  # "auto": none for a laser whose beams stay put
    used = tomllib.loads((tmp_path / "A-hom" / "config.toml").read_text())
    assert used["online"]["final"]["rounds"] == 0  # the settings file took effect


def _room_returns(pose: np.ndarray) -> np.ndarray:
    """Robot-frame returns (by bearing) of a robot at ``pose`` in the 8 m × 5 m room
    [-2, 6] × [-2.5, 2.5]: 361 beams all round."""
    a = np.linspace(-np.pi, np.pi, 361, endpoint=False) + pose[2]
    c, s = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(
            c > 1e-9, (6.0 - pose[0]) / c, np.where(c < -1e-9, (-2.0 - pose[0]) / c, np.inf)
        )
        ty = np.where(
            s > 1e-9, (2.5 - pose[1]) / s, np.where(s < -1e-9, (-2.5 - pose[1]) / s, np.inf)
        )
    t = np.minimum(tx, ty)
    world = np.stack([pose[0] + t * c, pose[1] + t * s], axis=1)
    return geometry.transform_points(geometry.inverse(pose), world)


def test_the_scan_before_overrules_a_match_that_turned_where_it_does_not_fit():
    """A match 3° off the true step (as a scan that sees little of its submap can fit its
    walls turned) that the previous scan's ICP moves back, nearer the prediction: the ICP's
    step is kept (``icp``). A right match, a referee that is off, a scan its submap saw
    enough of, or a prediction on the match's side keep the match as it was."""
    from evoslam.online.frontend import FrontMatch, referee
    from evoslam.online.quality import odometry_cov
    from evoslam.online.smooth import by_bearing

    lp = np.zeros(3)
    prev_pose, pose = np.array([0.0, 0.0, 0.0]), np.array([1.5, 0.2, 0.3])
    prev = by_bearing(_room_returns(prev_pose), lp)
    pts = _room_returns(pose)
    step = geometry.relative(prev_pose, pose)
    scan_cov = np.diag([0.01, 0.01, 0.005]) ** 2
    on = OnlineConfig.model_validate({"front": {"referee": 0.9}})

    def judged(
        local: np.ndarray, pred: np.ndarray, oc: OnlineConfig = on, seen: float = 0.6
    ) -> FrontMatch:
        odo = odometry_cov(step, oc.motion.odom_noise)
        fm = FrontMatch(local, odo, "ok", 7, scan_cov, seen)
        return referee(fm, pts, prev, prev_pose, pred, step, lp, oc)

    wrong = pose + np.array([0.05, -0.04, np.radians(3.0)])
    near = pose + np.array([0.01, 0.0, np.radians(0.5)])  # odometry: a little off
    out = judged(wrong, near)
    assert out.verdict == "icp" and out.evaluations == 7
    err = geometry.relative(pose, out.local)
    assert np.hypot(err[0], err[1]) < 0.01 and abs(err[2]) < np.radians(0.1)
    assert out.scan_cov is not None and np.all(np.linalg.eigvalsh(out.cov) > 0)
    right = judged(pose, near)
    assert right.verdict == "ok" and right.local is pose
    off = judged(wrong, near, OnlineConfig())  # referee off (the default)
    assert off.verdict == "ok" and off.local is wrong
    enough = judged(wrong, near, seen=0.95)  # the submap saw the scan: its match stands
    assert enough.verdict == "ok" and enough.local is wrong
    beyond = wrong + np.array([0.0, 0.0, np.radians(1.0)])  # odometry on the match's side
    kept = judged(wrong, beyond)
    assert kept.verdict == "ok" and kept.local is wrong


def test_a_closed_submap_travels_as_its_counts_and_completes_to_the_same_fields():
    """A submap the front-end closed goes to the graph process pickled: it travels without
    its field (the graph side makes it anew from the counts) and with its counts in the
    fewest bytes that hold them, and completes there to the fields, bit for bit, that a
    submap finished in one process has, also one whose scans lie off its grid; copied or
    pickled elsewhere a submap keeps everything."""
    import copy
    import pickle

    from evoslam.online.forked import _dumps

    log, truth = loops_world()
    cfg = SubmapConfig(size=40.0, resolution=0.05, field_sigma=0.1)

    def made(off: float) -> Submap:
        sm = Submap.start(0, truth[0], cfg)
        for i in range(0, 12):
            ends, hit = beam_ends(log, i, 0.1, 30.0)
            sm.insert(i, truth[i] + [off, 0.0, 0.0], ends, hit)
        return sm

    for off in (0.0, 100.0):  # 100 m: nothing on the grid, which close() leaves uncut
        here, sent = made(off), made(off)
        here.finish(0.3)
        sent.close()
        whole = sent.fine.values.nbytes + sent.hits.nbytes + sent.misses.nbytes
        data = _dumps([sent])
        if off == 0.0:
            assert len(data) < 0.4 * whole  # uint16 counts, no field: a third of the bytes
            kept = copy.copy(sent)  # elsewhere the whole submap
            assert np.array_equal(kept.fine.values, sent.fine.values)
            assert len(pickle.dumps(sent)) > whole
        (there,) = pickle.loads(data)
        assert there.hits.dtype == np.int32 and there.fine.values.shape == sent.hits.shape
        there.complete(0.3)
        for name in ("fine", "coarse"):
            a, b = getattr(here, name), getattr(there, name)
            assert np.array_equal(a.values, b.values) and np.array_equal(a.origin, b.origin)
        assert np.array_equal(here.free, there.free) and np.array_equal(here.known, there.known)
    # a finished one travels as it is
    (again,) = pickle.loads(_dumps([here]))
    assert np.array_equal(again.coarse.values, here.coarse.values)
