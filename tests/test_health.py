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
from evoslam.online.health import assess, contradicted
from evoslam.online.mapper import beam_ends
from evoslam.online.motion import scan_points
from evoslam.sim import load_world, simulate


@cache
def _loops():
    """The simulated loops world (blocks between corridors, driven round twice): every
    fourth scan, with the true poses."""
    res = simulate(load_world("loops"), None, 1)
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


def test_a_map_torn_everywhere_is_flagged():
    poses = _loops()[0].copy()
    rng = np.random.default_rng(3)
    # every region displaced on its own by a metre and a few degrees
    for a in range(0, len(poses), 20):
        d = np.array([*rng.normal(0, 1.0, 2), rng.normal(0, 0.05)])
        poses[a : a + 20] = geometry.compose(poses[a : a + 20], d)
    assert _verdict(poses).verdict == "broken"


# the building battery: one good run and two a user could get, each judged by the run itself
BATTERY_CASES = {
    # defaults: sound
    ("orebro", ""): ("sound", 0.5),
    # the rule that took orebro's 3 m steps (a scan a metre or more apart) for odometry
    # jumps and zeroed them: the map falls apart (ATE of metres)
    ("orebro", "[online.motion]\nmax_speed = 0.01\n"): ("broken", 2.0),
    # no loop closure and raw odometry's heading drift: the passes of the castle's corridors
    # lie beside each other
    ("belgioioso", "[online.loop]\nenabled = false\n[online.motion]\ncalibrate = false\n"): (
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
