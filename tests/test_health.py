"""The run's own verdict on its map, both ways: sound maps pass, broken ones are flagged, with
no truth in sight — on a simulated world whose truth is exact, and on the building battery."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from evoslam import geometry
from evoslam.config import OnlineConfig
from evoslam.online.health import Health, assess, contradicted, mend, repair
from evoslam.online.mapper import beam_ends
from evoslam.online.motion import scan_points
from evoslam.sim import load_world, simulate


@cache
def _sim():
    return simulate(load_world("loops"), None, 1)


@cache
def _loops():
    """The simulated loops world (blocks between corridors, driven round twice): every
    fourth scan, with the true poses."""
    res = _sim()
    index = np.arange(0, len(res.log), 4)
    oc = OnlineConfig()
    ends, hits, pts = [], [], []
    for i in index:
        e, h = beam_ends(res.log, int(i), oc.scan.min_range, oc.scan.max_range)
        ends.append(e)
        hits.append(h)
        pts.append(scan_points(res.log, int(i), oc))
    return res.truth[index], ends, hits, pts, index


def _verdict(poses: np.ndarray):
    _, ends, hits, pts, index = _loops()
    oc = OnlineConfig()
    return assess(poses, ends, hits, pts, index, oc, "hom", np.random.default_rng(1))


def test_the_true_map_is_sound():
    poses = _loops()[0]
    h = _verdict(poses)
    assert h.verdict == "sound" and not h.reasons
    assert h.pairs > 10 and h.checked_regions > h.regions // 2  # there was overlap to check


@pytest.mark.parametrize("move", [(1.0, 0.0, 0.0), (0.0, 0.0, 0.1)], ids=["shifted", "turned"])
def test_a_region_attached_wrongly_is_flagged_with_its_correction(move):
    poses = _loops()[0].copy()
    # the last quarter of the run (the second time round) shifted by a metre or turned by
    # 0.1 rad about its first pose: a revisit attached wrongly, as a run that went wrong
    # would place it
    cut = 3 * len(poses) // 4
    pivot = poses[cut].copy()
    rel = geometry.relative(pivot, poses[cut:])
    poses[cut:] = geometry.compose(geometry.compose(pivot, np.array(move)), rel)
    h = _verdict(poses)
    assert h.verdict == "broken", h
    assert h.misplaced and all(r["scans"][0] >= _loops()[4][cut - 20] for r in h.misplaced)
    if move[0]:  # the correction found is the shift
        assert any(abs(r["offset_m"] - 1.0) < 0.15 for r in h.misplaced), h.misplaced


def _moved(poses: np.ndarray, cut: int, move: tuple[float, float, float]) -> np.ndarray:
    """``poses`` from ``cut`` on moved by ``move`` about the pose at ``cut``."""
    out = poses.copy()
    pivot = poses[cut].copy()
    out[cut:] = geometry.compose(
        geometry.compose(pivot, np.array(move)), geometry.relative(pivot, poses[cut:])
    )
    return out


def test_a_misplaced_region_with_people_in_it_is_still_found():
    # the second time round shifted a metre, and people in its corridors: an eighth more
    # returns, 1-2 m ahead of the robot, which fall in free space wherever the region is
    # placed (more than a loop closure's free-space test allows, less than a contradiction)
    poses = _moved(_loops()[0], 420, (1.0, 0.0, 0.0))
    _, ends, hits, pts, index = _loops()
    rng = np.random.default_rng(5)
    crowd = list(pts)
    for j in range(420, len(pts)):
        k = len(pts[j]) // 8
        crowd[j] = np.vstack([pts[j], np.c_[rng.uniform(1.0, 2.0, k), rng.uniform(-0.3, 0.3, k)]])
    h = assess(poses, ends, hits, crowd, index, OnlineConfig(), "hom", np.random.default_rng(1))
    assert h.verdict == "broken" and h.misplaced, h
    assert any(abs(r["offset_m"] - 1.0) < 0.15 for r in h.misplaced), h.misplaced


def _mend(poses: np.ndarray):
    """The verdict on ``poses`` (every scan's), then :func:`mend` on it."""
    _, ends, hits, pts, index = _loops()
    h = _verdict(poses[index])
    return h, *mend(
        poses,
        index,
        ends,
        hits,
        pts,
        oc=OnlineConfig(),
        method="hom",
        rng=np.random.default_rng(2),
        health=h,
    )


@pytest.mark.parametrize("move", [(1.0, 0.0, 0.0), (0.0, 0.0, 0.1)], ids=["shifted", "turned"])
def test_a_misplaced_end_of_the_run_is_moved_back(move):
    truth = _sim().truth
    index = _loops()[4]
    # the second time round attached wrongly from processed scan 420 to the log's end, as a
    # run whose last closures failed would leave it: nothing after it pulls it back
    cut = int(index[420])
    poses = _moved(truth, cut, move)
    h, fixed, again, tried = _mend(poses)
    assert h.verdict == "broken" and tried is not None and tried["kept"], (h, tried)
    first = tried["scans"][0]
    assert first >= cut and tried["scans"][1] == len(truth) - 1
    np.testing.assert_array_equal(fixed[:first], poses[:first])  # nothing before it moved
    err = np.hypot(*(fixed[first:, :2] - truth[first:, :2]).T)
    turn = np.abs(geometry.wrap(fixed[first:, 2] - truth[first:, 2]))
    before = np.hypot(*(poses[first:, :2] - truth[first:, :2]).T)
    # the stretch lands where it belongs, within what a match resolves, and the map moved
    # that way is judged sound
    assert err.max() < 0.1 and turn.max() < 0.02 and before.min() > 0.3, (err.max(), turn.max())
    assert again.verdict == "sound" and tried["verdict_before"] == "broken"


def test_a_stretch_is_the_misplaced_regions_that_agree_on_one_move():
    # 100 scans along a corridor 60 m from the map's origin, regions of 20; the last two
    # regions misplaced, each correction (at its middle scan, in its own frame) the same
    # world move: a 0.05 rad turn about scan 60 (far from the origin, the same turn moves
    # the origin by metres)
    poses = np.c_[60.0 + 0.5 * np.arange(100), np.full(100, 40.0), np.zeros(100)]
    index = np.arange(100)
    turn = geometry.compose(
        geometry.compose(poses[60], np.array([0.0, 0.0, 0.05])), geometry.inverse(poses[60])
    )

    def at(mid, move):
        return geometry.relative(poses[mid], geometry.compose(move, poses[mid]))

    def health(corrections, verified=frozenset()):
        return Health("broken", [], 5, 5, 4, 2, "both ways", [], corrections, verified)

    oc = OnlineConfig()
    # the earlier region's correction 0.01 rad apart (agreeing, within health.offset_theta;
    # as world moves the two differ by 0.7 m at the origin)
    near = geometry.compose(at(70, turn), np.array([0.0, 0.0, 0.01]))
    both = [(60, 70, 79, near), (80, 90, 99, at(90, turn))]
    fixed, first, move = repair(poses, index, health(both), oc)
    np.testing.assert_allclose(move, turn, atol=1e-9)
    assert first == 60  # one stretch: both regions agree on the move
    np.testing.assert_allclose(fixed[60:], geometry.compose(turn, poses[60:]), atol=1e-9)
    np.testing.assert_array_equal(fixed[:60], poses[:60])
    # the region before misplaced another way (shifted a metre): the stretch starts after it
    shift = np.array([1.0, 0.0, 0.0])
    other = [(60, 70, 79, at(70, shift)), (80, 90, 99, at(90, turn))]
    assert repair(poses, index, health(other), oc)[1] == 80
    # a region after the last misplaced one verified in place: nothing moves
    assert repair(poses, index, health(both[:1], frozenset({4})), oc) is None
    assert repair(poses, index, health(both[:1], frozenset({2})), oc)[1] == 60


def test_a_misplaced_stretch_a_closure_ended_is_only_reported():
    truth = _sim().truth
    index = _loops()[4]
    # the same stretch misplaced, but put right again from processed scan 520 on (a closure
    # there): moving the stretch to the end would move what is right
    poses = _moved(truth, int(index[420]), (1.0, 0.0, 0.0))
    poses[index[520] :] = truth[index[520] :]
    h, fixed, again, tried = _mend(poses)
    assert h.verdict == "broken" and h.corrections, h
    assert tried is None and again is h
    np.testing.assert_array_equal(fixed, poses)
    # and a sound map is left as it is
    h, fixed, again, tried = _mend(truth)
    assert h.verdict == "sound" and tried is None and fixed is truth


def test_a_map_torn_everywhere_is_flagged():
    poses = _loops()[0].copy()
    rng = np.random.default_rng(3)
    # every region displaced on its own by a metre and a few degrees
    for a in range(0, len(poses), 20):
        d = np.array([*rng.normal(0, 1.0, 2), rng.normal(0, 0.05)])
        poses[a : a + 20] = geometry.compose(poses[a : a + 20], d)
    assert _verdict(poses).verdict == "broken"


# the building battery: one good run and two a user could get, each judged by the run itself
# (the broken two as they came out: the repair of a misplaced end is tested on its own)
KEEP = "[online.health]\nrepair = false\n"
NO_LOOPS = "[online.loop]\nenabled = false\n[online.motion]\ncalibrate = false\n"
BATTERY_CASES = {
    # defaults: sound
    ("orebro", ""): ("sound", 0.5),
    # the rule that took orebro's 3 m steps (a scan a metre or more apart) for odometry
    # jumps and zeroed them: the map falls apart (ATE of metres)
    ("orebro", "[online.motion]\nmax_speed = 0.01\n" + KEEP): ("broken", 2.0),
    # no loop closure and raw odometry's heading drift: the passes of the castle's corridors
    # lie beside each other
    ("belgioioso", NO_LOOPS + KEEP): (
        "broken",
        0.4,
    ),
}


@pytest.mark.parametrize("case", list(BATTERY_CASES), ids=lambda c: c[0] + ("+cfg" if c[1] else ""))
def test_the_battery_verdict_is_right_both_ways(case, datasets, cli, tmp_path: Path):
    name, settings = case
    verdict, ate = BATTERY_CASES[case]
    extra = []
    if settings:
        cfg = tmp_path / "cfg.toml"
        cfg.write_text(settings)
        extra = ["--config", cfg]
    out = tmp_path / "R"
    r = cli("run", datasets / "battery" / name / "log.clf.gz", "--seed", "1", "--out", out, *extra)
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["health"]["verdict"] == verdict, m["health"]
    # the good run had nothing to repair; the broken two run with the repair off
    assert m["health"]["repaired"] == []
    truth_ate = m["truth"]["ate_rmse"]
    assert (truth_ate <= ate) if verdict == "sound" else (truth_ate >= ate)
    broken_line = "warning: the map is likely broken" in r.stderr
    assert broken_line == (verdict == "broken")
    summary = [line for line in r.stdout.splitlines() if "health" in line]
    assert len(summary) == 1 and verdict in summary[0], r.stdout


def test_contradictions_one_way_are_glass_both_ways_a_tear():
    # ten region pairs overlapping both ways; in each, the first region's returns stand in
    # the second's free space (a window one pass saw head-on, the other through)
    glass = [p for a in range(0, 20, 2) for p in ((a, a + 5, 0.6), (a + 5, a, 0.05))]
    judged, flagged, how = contradicted(glass, 0.25, 5)
    assert len(judged) == 10 and not flagged and how == "both ways"
    torn = [p for a in range(0, 20, 2) for p in ((a, a + 5, 0.6), (a + 5, a, 0.4))]
    judged, flagged, _ = contradicted(torn, 0.25, 5)
    assert len(judged) == 10 and len(flagged) == 10
    # too few pairs overlap both ways to excuse anything: judged one way
    sparse = [(0, 5, 0.6), (5, 0, 0.05), (1, 7, 0.7), (2, 9, 0.5), (3, 11, 0.1)]
    judged, flagged, how = contradicted(sparse, 0.25, 5)
    assert len(judged) == 5 and flagged == [(0, 5), (1, 7), (2, 9)] and how == "one way"


def test_a_run_moves_its_misplaced_end_back_and_says_so(datasets, cli, tmp_path: Path):
    # belgioioso without loop closure and with raw odometry's heading drift: the second
    # half of the run (its second pass of the castle's corridors) lies beside the first;
    # the run moves it where the check finds it fits, and the map is still judged
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(NO_LOOPS)
    out = tmp_path / "R"
    log = datasets / "battery" / "belgioioso" / "log.clf.gz"
    r = cli("run", log, "--seed", "1", "--out", out, "--config", cfg)
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    (tried,) = m["health"]["repaired"]
    assert tried["kept"] and tried["verdict_before"] == "broken", tried
    lo, hi = tried["scans"]
    assert 0 < lo < hi == m["scans"] - 1
    assert f"warning: scans {lo}-{hi} moved as one piece" in " ".join(r.stderr.split())
    # against the same run reporting only: the moved map is nearer the reference
    cfg.write_text(NO_LOOPS + KEEP)
    r = cli("run", log, "--seed", "1", "--out", tmp_path / "K", "--config", cfg)
    assert r.returncode == 0, r.stderr
    kept = json.loads((tmp_path / "K" / "metrics.json").read_text())
    assert kept["health"]["repaired"] == [] and kept["health"]["verdict"] == "broken"
    assert m["truth"]["ate_rmse"] < 0.5 * kept["truth"]["ate_rmse"], (m["truth"], kept["truth"])
