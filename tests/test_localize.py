"""Localisation on a saved map (evoslam.Localizer, evoslam localize): a global start finds
the pose, a kidnapping is detected and recovered from, tracking stays on the truth, the
same seed gives the same poses, and bad maps, poses and references get one clear error."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from functools import cache

import numpy as np
import pytest
from scipy.stats import chi2

import evoslam
from evoslam import geometry
from evoslam.config.localize import MCLConfig
from evoslam.errors import ConfigError, InputError
from evoslam.io.mapfile import FREE, OCCUPIED, UNKNOWN, MapImage, write_map
from evoslam.io.trajectory import write_tum
from evoslam.localize import Localizer, localize_settings
from evoslam.localize.field import heading_candidates, map_field, scan_directions, wall_directions
from evoslam.localize.localizer import challenge
from evoslam.localize.run import localize_log
from evoslam.localize.search import MCL, cleared
from evoslam.online.mapper import Laser
from evoslam.sim import load_world, simulate
from evoslam.simulate import truth_map, write_simulation


@cache
def building():
    """The simulated ``building`` world: its log, true poses and true map."""
    sim = simulate(load_world("building"), None, 1)
    return sim.log, sim.truth, truth_map(sim.world)


def errors(est: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.hypot(*(est[:, :2] - ref[:, :2]).T)
    h = np.abs(geometry.wrap(est[:, 2] - ref[:, 2]))
    return d, h


def test_global_start_finds_the_pose_and_tracks_it():
    log, truth, image = building()
    s = 200
    loc, _ = localize_log(log, image, localize_settings({"seed": 2}), None, range(s, s + 150))
    m = loc.metrics()
    assert m["converged"] and m["losses"] == 0
    k = m["first_convergence"]["scan"]
    assert m["first_convergence"]["seconds"] < 15.0
    d, h = errors(loc.trajectory[k:], truth[s + k : s + 150])
    assert d.max() < 0.3 and h.max() < math.radians(5)  # converged right, and stayed
    # tracking on the truth: the simulator's ray casting in the world's cells puts a scan of
    # its true map about 5 cm forward of the true pose (measured: +4.9 cm along the robot's
    # heading, 0.0 across it), which a map made from the scans does not have
    assert d.mean() < 0.08 and np.degrees(h).mean() < 1.0
    assert m["evaluations_to_convergence"] < m["evaluations"]
    assert set(m["per_scan"]["state"]) == {"global", "tracking"}


@pytest.mark.parametrize("method", ["hom", "mcl"])
def test_the_same_seed_gives_the_same_poses_and_another_seed_other_draws(method):
    log, _, image = building()
    runs = [
        localize_log(
            log,
            image,
            localize_settings({"seed": seed, "method": method, "mcl": {"max_particles": 4000}}),
            None,
            range(500, 530),
        )[0]
        for seed in (4, 4, 5)
    ]
    a, b, c = (r.trajectory for r in runs)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("population", [10, 40])
def test_a_small_population_keeps_its_size(population):
    """Fewer niches than elites must not shrink the population (it did, then crashed)."""
    log, _, image = building()
    hom = {"population": population, "density": 0, "immigrants": 0}
    loc, _ = localize_log(
        log, image, localize_settings({"seed": 1, "hom": hom}), None, range(500, 540)
    )
    assert loc.search.genes is not None and len(loc.search.genes) == population
    assert len(loc.trajectory) == 40


def test_the_population_follows_the_free_space_between_its_bounds():
    """``density`` per m² of free space, at least ``population``, at most ``max_population``."""
    log, _, image = building()
    area = len(map_field(image, localize_settings().field).free_xy) * image.resolution**2
    assert 500 < area < 2500  # the building world (so that the bounds below bite)
    laser = Laser.of(log)
    for hom, want in [
        ({"density": 2.0}, round(2.0 * area)),
        ({"density": 2.0, "population": 5000}, 5000),
        ({"density": 2.0, "population": 100, "max_population": 300}, 300),
    ]:
        loc = Localizer(image, {"hom": hom}, laser)
        loc.add(log.times[0], log.ranges[0], log.odom[0])
        assert len(loc.search.genes) == want, hom
    with pytest.raises(
        ConfigError, match=re.escape("population (1000) is above max_population (300)")
    ):
        localize_settings({"hom": {"max_population": 300}})
    with pytest.raises(
        ConfigError, match=re.escape("track.settled (60) is above track.typical (50)")
    ):
        localize_settings({"track": {"settled": 60}})


def test_tracking_cuts_the_population_and_a_loss_seeds_it_at_full_size():
    """While a pose is tracked the search keeps ``population`` individuals, its leaders
    first; lost, it searches the map again with the population the map's area asks for."""
    log, _, image = building()
    s, end = 200, 300
    cfg = localize_settings({"seed": 2, "hom": {"density": 4.0, "population": 500}})
    loc, _ = localize_log(log, image, cfg, None, range(s, end))
    full = loc.search.size
    assert full > 2 * 500 and loc.metrics()["converged"]  # found with the full population
    assert loc.state == "tracking" and len(loc.search.genes) == 500
    s2 = loc.search
    top = s2.genes[s2.top].copy()
    s2.shrink(200)  # the leaders survive a cut, first
    assert len(s2.genes) == 200 and np.array_equal(s2.genes[: len(top)], top)
    loc.reset(None)  # lost: the next scan seeds the whole map again
    loc.add(log.times[end], log.ranges[end], log.odom[end])
    assert loc.state == "global" and len(loc.search.genes) == full


def test_the_drop_rule_counts_once_settled_matches_agreed():
    log, truth, image = building()
    for settled, after in [(3, True), (4, False)]:
        loc = Localizer(image, {"track": {"settled": settled}}, Laser.of(log), initial=truth[0])
        loc._good.extend([0.8, 0.8, 0.8])
        assert loc._disagrees(0.5) is after  # 0.5 < 0.7 × 0.8, above the floor of 0.25
        assert loc._disagrees(0.2)  # below the floor: always


@pytest.mark.parametrize("method", ["hom", "mcl"])
def test_a_kidnapping_is_detected_and_recovered_from(method):
    log, truth, image = building()
    s, j, end = 300, 330, 480
    odom = log.odom.copy()  # carried off at scan j: 12 m away, turned 2 rad, as odometry sees it
    base = odom[j - 1]
    odom[j:] = geometry.compose(
        geometry.compose(base, [12.0, -3.0, 2.0]), geometry.relative(base, odom[j:])
    )
    cfg = localize_settings({"seed": 3, "method": method})
    loc, _ = localize_log(log, image, cfg, truth[s], range(s, end), odom)
    est = loc.trajectory
    d, h = errors(est, truth[s:end])
    assert d[: j - s].max() < 0.1  # tracked from the initial pose
    assert d[j - s] > 3.0  # the jump carried the estimate off
    ok = (d < 0.3) & (h < math.radians(5))
    bad = np.flatnonzero(~ok)
    back = bad[-1] + 1
    assert back < len(ok) - 20  # found again, and stayed found to the end
    assert log.times[s + back] - log.times[j] < 25.0
    # a loss and a recovery, counted as such from a pose given at the start
    assert loc.losses >= 1 and 1 <= loc.recoveries <= loc.losses
    assert loc.trace.events[0][0] >= j - s  # nothing happened before the jump
    if method == "hom":
        assert any(e in ("lost", "relocalised") for _, e in loc.trace.events)


def test_odometry_that_stalls_in_a_turn_is_tracked_through_and_caught_up_once():
    """Odometry stuck at one reading for 4 scans while the robot turns 46°, then caught up
    in one step (as MIT CSAIL's at scan 1580, with 85°): the stalled scans are matched from
    the estimate's own last motion, and the catch-up is applied from the pose before the
    stall. Matched as a robot standing still instead (``stall`` 0), the scans follow part
    of the turn from a prediction that did not move, and the catch-up turns the pose past
    it."""
    log, truth, image = building()
    s, j, end = 440, 462, 520
    odom = log.odom.copy()
    odom[j : j + 4] = odom[j - 1]
    during, after = {}, {}
    for stall in (10, 0):
        cfg = localize_settings({"seed": 3, "track": {"stall": stall}})
        loc, _ = localize_log(log, image, cfg, truth[s], range(s, end), odom)
        d, h = errors(loc.trajectory[j - s :], truth[j:end])
        during[stall] = (d[:4].max(), np.degrees(h[:4].max()))
        after[stall] = (d[4:].max(), np.degrees(h[4:].max()))
        assert loc.stalled_odometry == (4 if stall else 0)
        assert loc.metrics()["stalled_odometry"] == loc.stalled_odometry
    assert during[10][0] < 0.1 and during[10][1] < 1.0  # the turn followed while stalled
    assert after[10][0] < 0.1 and after[10][1] < 0.5
    assert after[0][1] > 2.0  # the turn counted twice, in part
    # at most ``track.stall`` scans in a row: odometry stuck for 15, the first 10 (the rest
    # matched as a robot standing still), and the catch-up still applied from before it
    stuck = log.odom.copy()
    stuck[j : j + 15] = stuck[j - 1]
    loc, _ = localize_log(
        log, image, localize_settings({"seed": 3}), truth[s], range(s, end), stuck
    )
    assert loc.stalled_odometry == 10
    d, h = errors(loc.trajectory[j - s + 15 :], truth[j + 15 : end])
    assert d.max() < 0.1 and np.degrees(h.max()) < 0.5  # caught up once, from before it


def test_a_scan_out_of_step_with_its_odometry_does_not_carry_the_track_off():
    """A scan taken two scans before its odometry reading says (stamped out of step, as
    Intel's within 1 ms of each other while the robot turns) is matched where it was taken,
    23° from the prediction; the next scan, matched from there, would start as far off and
    fit poorly. It is matched from odometry's own pose too, and the better fit goes on."""
    log, truth, image = building()
    s, j, end = 440, 462, 500
    turn = np.degrees(geometry.wrap(truth[j, 2] - truth[j - 2, 2]))
    assert abs(turn) > 15  # a turn, so the scan's own pose is far from its odometry's
    ranges = log.ranges.copy()
    ranges[j] = log.ranges[j - 2]
    out_of_step = dataclasses.replace(log, ranges=ranges)
    loc, _ = localize_log(
        out_of_step, image, localize_settings({"seed": 3}), truth[s], range(s, end)
    )
    d, h = errors(loc.trajectory[j - s :], truth[j:end])
    assert np.degrees(h[0]) > 10  # the scan out of step: where it was taken
    assert d[1:].max() < 0.1 and np.degrees(h[1:].max()) < 1.0  # the next ones: on track
    assert not [e for _, e in loc.trace.events]  # no loss


def test_a_challenger_counts_on_only_as_one_place_moved_with_the_pose():
    """The verifications in a row that count towards a relocalisation: the same place
    elsewhere, moved as the tracked pose moved, counts on; a place that jumps from alias
    to alias, or one that stays where it was while the pose moves, starts the count again;
    none ahead ends it."""
    pose = np.array([0.0, 0.0, 0.0])
    there = np.array([10.0, 5.0, 1.0])  # the challenger, 10 m away
    n, rival = challenge(0, None, pose, there, True, 1.0)
    assert n == 1
    for _ in range(5):  # both move 1.5 m and turn 0.4 rad: one place, seen again
        step = np.array([1.5, 0.2, 0.4])
        pose, there = geometry.compose(pose, step), geometry.compose(there, step)
        n, rival = challenge(n, rival, pose, there, True, 1.0)
    assert n == 6
    # the best place elsewhere now 2 m along from where that one went: another alias
    alias = geometry.compose(there, [2.0, 0.0, 0.0])
    n, rival = challenge(n, rival, pose, alias, True, 1.0)
    assert n == 1
    n, rival = challenge(n, rival, pose, alias, True, 1.0)  # seen again, pose still
    assert n == 2
    pose = geometry.compose(pose, [1.5, 0.0, 0.0])  # the pose moves, that place does not
    n, rival = challenge(n, rival, pose, alias, True, 1.0)
    assert n == 1
    assert challenge(n, rival, pose, alias, False, 1.0) == (0, None)


def test_a_kidnapping_into_disagreement_is_lost_then_found():
    """Turned on the spot as odometry sees it, with the verification off: the tracker's
    matches disagree with the map, the pose is declared lost, and the global search finds
    it again (a recovery)."""
    log, truth, image = building()
    s, j, end = 300, 330, 480
    odom = log.odom.copy()
    base = odom[j - 1]
    odom[j:] = geometry.compose(
        geometry.compose(base, [0.0, 0.0, math.pi / 2]), geometry.relative(base, odom[j:])
    )
    cfg = localize_settings({"seed": 3, "track": {"verify_every": 10_000}})
    loc, _ = localize_log(log, image, cfg, truth[s], range(s, end), odom)
    events = [e for _, e in loc.trace.events]
    assert "lost" in events and events[-1] == "converged"
    assert loc.losses >= 1 and loc.recoveries >= 1
    d, _ = errors(loc.trajectory[-20:], truth[end - 20 : end])
    assert d.max() < 0.3


def test_mcl_adapts_its_particles_and_keeps_them_within_bounds():
    log, truth, image = building()
    cfg = localize_settings({"method": "mcl", "seed": 1})
    loc, _ = localize_log(log, image, cfg, None, range(700, 800))
    ev = np.array(loc.trace.evaluations)
    assert ev[0] == cfg.mcl.max_particles + 1  # its particles, and the estimate scored
    assert ev[-1] < ev[0] / 4  # KLD: fewer once the particles gathered
    assert (ev > cfg.mcl.min_particles).all()
    d, _ = errors(loc.trajectory[-20:], truth[780:800])
    assert d.max() < 0.3


def test_kld_bound_grows_with_the_bins_filled():
    mf = map_field(building()[2], localize_settings({}).field)
    mcl = MCL(
        MCLConfig(min_particles=10, max_particles=50_000), mf, (0.2,) * 4, np.random.default_rng(0)
    )
    n = mcl._kld_limit(np.array([1, 2, 10, 100, 1000]))
    assert n[0] == 10 and np.all(np.diff(n[1:]) > 0)
    # Fox 2003: n = χ²(k − 1, z) / 2ε, of which the bound is the Wilson–Hilferty form
    exact = chi2.ppf(0.99, np.array([9, 99, 999])) / (2 * 0.01)
    assert np.allclose(n[2:], exact, rtol=0.01)


def test_clearing_holds_each_niche_to_its_capacity():
    genes = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0], [5.0, 0, 0], [0, 0, 3.0]])
    fit = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4])
    sel, leaders = cleared(genes, fit, 1.0, 2)
    assert sel.tolist() == [0.9, 0.8, 0.0, 0.0, 0.5, 0.4]  # a niche keeps its best two
    assert leaders.tolist() == [0, 4, 5]  # a different heading is another hypothesis


def test_heading_candidates_find_a_rotated_room():
    img = np.full((200, 200), FREE, np.uint8)
    img[[20, 180], 20:181] = OCCUPIED
    img[20:181, [20, 120, 180]] = OCCUPIED
    walls = wall_directions(MapImage(img, 0.05, np.zeros(2)))
    # a scan of straight walls at 30°, 120°
    t = np.linspace(0, 4, 80)
    a = math.radians(30)
    pts = np.concatenate(
        [
            np.column_stack([t * math.cos(a), t * math.sin(a) + 1]),
            np.column_stack([-t * math.sin(a) + 4, t * math.cos(a)]),
        ]
    )
    cand = heading_candidates(walls, scan_directions(pts), 2)
    err = np.degrees(np.abs((cand - math.radians(-30) + math.pi / 2) % (math.pi / 2) - math.pi / 4))
    assert (np.abs(err - 45) < 2).any()  # a rotation of −30° modulo the room's 90°


def test_localizer_checks_its_input():
    log, truth, image = building()
    laser = Laser.of(log)
    with pytest.raises(ConfigError, match="needs laser"):
        Localizer(image)
    with pytest.raises(InputError, match="outside the map"):
        Localizer(image, laser=laser, initial=[1e4, 0, 0])
    wall = np.argwhere(image.data == OCCUPIED)[0]
    xy = image.origin + (wall[::-1] + 0.5) * image.resolution
    with pytest.raises(InputError, match="not on the map's free space"):
        Localizer(image, laser=laser, initial=[xy[0], xy[1], 0])
    loc = Localizer(image, laser=laser)
    with pytest.raises(InputError, match="expected one per beam"):
        loc.add(0.0, np.ones(3), [0, 0, 0])
    loc.add(0.0, log.ranges[0], [np.nan, 0, 0])  # as evoslam run: no motion from it
    assert loc.bad_odometry == 1 and loc.metrics()["bad_odometry"] == 1
    tracked = Localizer(image, laser=laser, initial=truth[300])
    tracked.add(log.times[300], log.ranges[300], [np.nan, np.nan, np.nan])
    after = tracked.add(log.times[301], log.ranges[301], log.odom[301])
    assert np.hypot(*(after[:2] - truth[301, :2])) < 0.1  # no step from a made-up odometry
    with pytest.raises(ConfigError, match="invalid setting"):
        localize_settings({"hom": {"population": 1}})
    with pytest.raises(ConfigError, match="min_particles"):
        localize_settings({"mcl": {"min_particles": 600, "max_particles": 500}})
    with pytest.raises(ConfigError, match="min_range"):
        localize_settings({"min_range": 40.0})
    blank = MapImage(np.full((50, 50), UNKNOWN, np.uint8), 0.05, np.zeros(2))
    with pytest.raises(InputError, match="occupied cells"):
        Localizer(blank, laser=laser)
    walls = MapImage(np.full((50, 50), OCCUPIED, np.uint8), 0.05, np.zeros(2))
    with pytest.raises(InputError, match="free cells"):
        Localizer(walls, laser=laser)


@pytest.fixture(scope="module")
def sim_folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("loc")
    write_simulation(d / "sim", "room", 1, make_dir=True)
    return d


def test_cli_localizes_and_writes_its_results(sim_folder, cli):
    sim = sim_folder / "sim"
    out = sim_folder / "L"
    r = cli(
        "localize", sim / "truth_map.yaml", sim / "log.clf", "--reference", sim / "truth.tum",
        "--out", out, "--seed", "2",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())["localize"]
    assert m["converged"]
    assert m["reference"]["after_convergence"]["within_0.3m_5deg"] > 0.95
    assert m["reference"]["after_convergence"]["position_mean_m"] < 0.05
    for name in ("trajectory.tum", "localize.png", "config.toml"):
        assert (out / name).stat().st_size > 0
    assert "results:" in r.stdout


def test_cli_reads_method_and_seed_from_a_config_file_and_flags_win(sim_folder, cli):
    sim = sim_folder / "sim"
    toml = sim_folder / "loc.toml"
    toml.write_text(
        '[localize]\nmethod = "mcl"\nseed = 7\n\n[localize.mcl]\nmax_particles = 3000\n'
    )
    for extra, method, seed in (([], "mcl", 7), (["--method", "hom", "--seed", "2"], "hom", 2)):
        out = sim_folder / f"C{method}"
        r = cli(
            "localize",
            sim / "truth_map.yaml",
            sim / "log.clf",
            "--config",
            toml,
            "--out",
            out,
            *extra,
        )
        assert r.returncode == 0, r.stderr
        m = json.loads((out / "metrics.json").read_text())["localize"]
        saved = (out / "config.toml").read_text()
        assert (
            m["method"] == method and f'method = "{method}"' in saved and f"seed = {seed}" in saved
        )
        assert "max_particles = 3000" in saved


def test_cli_bad_input_is_one_error_line(sim_folder, cli):
    sim = sim_folder / "sim"
    log = sim / "log.clf"
    junk = sim_folder / "junk.yaml"
    junk.write_text("image: [1, 2\n")
    empty = sim_folder / "empty.yaml"
    write_map(empty, MapImage(np.full((40, 40), UNKNOWN, np.uint8), 0.05, np.zeros(2)))
    ref = sim_folder / "other.tum"
    write_tum(ref, np.arange(5.0) + 1000, np.zeros((5, 3)))
    scalar = sim_folder / "scalar.toml"
    scalar.write_text("localize = 3\n")
    negative = sim_folder / "negative.toml"
    negative.write_text("[localize]\nodometry_noise = [-1.0, 0.2, 0.2, 0.2]\n")
    cases = [
        (["localize", junk, log], "junk.yaml"),
        (["localize", empty, log], "occupied cells"),
        (["localize", sim / "truth_map.yaml", log, "--initial", "1,2"], "--initial"),
        (["localize", sim / "truth_map.yaml", log, "--initial", "900,0,0"], "outside the map"),
        (["localize", sim / "truth_map.yaml", log, "--method", "pso"], "method"),
        (["localize", sim / "truth_map.yaml", log, "--reference", ref], "other.tum"),
        (["localize", sim / "truth_map.yaml", sim / "nothing.clf"], "nothing.clf"),
        (["localize", sim / "truth_map.yaml", log, "--config", scalar], "expected a table"),
        (["localize", sim / "truth_map.yaml", log, "--config", negative], "odometry_noise"),
    ]
    for args, what in cases:
        r = cli(*args, "--out", sim_folder / "bad")
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:") and what in lines[0], (
            args,
            r.stderr,
        )
        assert not (sim_folder / "bad").exists()


def test_localizer_is_in_the_package():
    assert evoslam.Localizer is Localizer
    assert "Localizer" in evoslam.__all__


def test_the_drawn_track_breaks_at_relocalisations_and_jumps_not_at_sparse_steps():
    from evoslam.plots import track_breaks

    poses = np.zeros((12, 3))
    poses[:, 0] = np.arange(12) * 1.2  # a sparse log: 1.2 m between scans
    poses[8:, 1] += 15.0  # carried 15 m between scans 7 and 8
    breaks = track_breaks(poses, [4])
    assert np.flatnonzero(breaks).tolist() == [4, 8]
    assert not track_breaks(poses[:8], []).any()
