"""Per-scan beam geometry: scans that differ in start angle, count or resolution (a SICK laser
in interlaced mode) read, simulated, converted, mapped and scored with each scan's own angles."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from evoslam import geometry
from evoslam.config import FitnessConfig, GridConfig, RunConfig
from evoslam.errors import InputError
from evoslam.fitness.grid import beam_points
from evoslam.grid.occupancy import scan_endpoints
from evoslam.io import read_log
from evoslam.io.carmen import flaser_angles, infer_max_range, read_carmen
from evoslam.io.carmen_writer import write_carmen
from evoslam.io.trajectory import read_tum, write_tum
from evoslam.lines import ALPHA, R, extract_lines
from evoslam.log import Log, Scan
from evoslam.online.pipeline import run_online
from evoslam.sim import SimConfig, beam_angles, load_world, simulate

INTERLACED_STARTS = [-90.0, -89.75, -89.5, -89.25]  # degrees, SICK interlaced mode
INTERLACED_COUNTS = [181, 180, 180, 180]


def interlaced_text(n_lines: int = 8, kind: str = "ROBOTLASER1") -> str:
    """CARMEN lines cycling through four start angles (1° resolution, 181/180 readings), as a
    SICK laser in interlaced mode logs them; a wall at x = 2 m in front of the laser."""
    out = []
    for j in range(n_lines):
        k = j % 4
        start, n = math.radians(INTERLACED_STARTS[k]), INTERLACED_COUNTS[k]
        a = start + np.arange(n) * math.radians(1.0)
        r = np.where(np.abs(a) < 1.2, 2.0 / np.cos(a), 81.91)
        ranges = " ".join(f"{v:.3f}" for v in r)
        t = 10.0 + 0.2 * j
        head = (
            f"{kind} 0 {start:.6f} {math.pi:.6f} {math.radians(1.0):.6f} 81.910000 0.01 0 "
            f"{n} {ranges} 0"
        )
        if kind == "ROBOTLASER1":
            pose = f"{0.1 * j:.6f} 0.000000 0.000000"
            out.append(f"{head} {pose} {pose} 0 0 0 0 0 {t:.6f} laptop {t:.6f}")
        else:
            out.append(f"ODOM {0.1 * j:.6f} 0 0 0 0 0 {t - 0.1:.6f} laptop {t - 0.1:.6f}")
            out.append(f"{head} {t:.6f} laptop {t:.6f}")
    return "\n".join(out) + "\n"


def per_scan_log(n: int = 12) -> Log:
    """A per-scan log with a non-zero laser mounting: the interlaced layout, ranges 1..5 m."""
    rows = [
        math.radians(INTERLACED_STARTS[j % 4])
        + np.arange(INTERLACED_COUNTS[j % 4]) * math.radians(1.0)
        for j in range(n)
    ]
    rng = np.random.default_rng(3)
    scans = [
        Scan(
            0.5 * j,
            np.round(rng.uniform(1.0, 5.0, len(a)), 3),
            a,
            np.array([0.2 * j, 0.1 * j, 0.05 * j]),
            30.0,
            np.array([0.1, 0.02, 0.03]),
        )
        for j, a in enumerate(rows)
    ]
    return Log.from_scans(scans, source="hand-made")


@pytest.fixture(scope="module")
def interlaced_sim() -> tuple[Log, np.ndarray]:
    """The thesis world with interlace = 4, its first 120 scans, and the true poses."""
    res = simulate(load_world("thesis"), SimConfig(interlace=4), 1)
    idx = np.arange(120)
    return res.log.subset(idx), res.truth[idx]


@pytest.fixture(scope="module")
def sim_folder(tmp_path_factory, interlaced_sim) -> Path:
    """The interlaced log written as `evoslam simulate` would: log.clf and truth.tum."""
    log, truth = interlaced_sim
    folder = tmp_path_factory.mktemp("interlaced")
    write_carmen(folder / "log.clf", log, odometry=True)
    write_tum(folder / "truth.tum", log.times, truth)
    return folder


def phase_heading_spread(poses: np.ndarray, truth: np.ndarray) -> float:
    """Spread [deg] of the median heading error over the four interlace phases: a scan read
    with the wrong start angle is matched turned by that error (0, 0.25, 0.5, 0.75°)."""
    err = np.degrees(geometry.wrap(poses[:, 2] - truth[:, 2]))
    return float(np.ptp([np.median(err[k::4]) for k in range(4)]))


# --- reading ------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["ROBOTLASER1", "RAWLASER1"])
def test_interlaced_carmen_log_is_read_with_each_lines_angles(tmp_path, cli, kind):
    p = tmp_path / "interlaced.clf"
    p.write_text(interlaced_text(kind=kind))
    log = read_carmen(p)
    assert log.per_scan_geometry and log.angles.shape == log.ranges.shape == (8, 181)
    assert log.varying_beams
    assert list(log.beam_counts()) == INTERLACED_COUNTS * 2
    np.testing.assert_allclose(np.degrees(log.angles[:, 0]), INTERLACED_STARTS * 2, atol=1e-4)
    np.testing.assert_allclose(np.diff(log.angles[1, :180]), math.radians(1.0), atol=1e-6)
    # the 180-reading scans are padded with NaN in both arrays; the rest is real
    assert np.isnan(log.angles[1:4, 180]).all() and np.isnan(log.ranges[1:4, 180]).all()
    assert not np.isnan(log.angles[:, :180]).any() and not np.isnan(log.ranges[:, :180]).any()
    assert log.max_range == 81.91 and log.fov == pytest.approx(math.pi, abs=1e-6)
    np.testing.assert_array_equal(log.scan(2).angles, log.angles[2])
    np.testing.assert_array_equal(log.scan_angles(3), log.angles[3])
    assert any("4 start angles, 180–181 readings" in n for n in log.notes)

    r = cli("info", p)
    assert r.returncode == 0, r.stderr
    assert "per-scan beam geometry: 4 start angles, 180–181 readings" in r.stdout
    r = cli("info", p, "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["per_scan_geometry"] and d["beams"] == 181
    assert d["angle_min_deg"] == pytest.approx(-90.0, abs=1e-4)
    # the 181-reading scans; a 6-digit resolution over 180 steps is 0.003° short
    assert d["angle_max_deg"] == pytest.approx(90.0, abs=0.01)
    assert d["valid_readings"] == pytest.approx(np.mean(log.valid_mask()[:, :180]), abs=0.01)


def test_lines_that_agree_keep_shared_angles(tmp_path):
    p = tmp_path / "same.clf"
    p.write_text("".join(interlaced_text(8).splitlines(keepends=True)[::4]))  # phase 0 only
    log = read_carmen(p)
    assert not log.per_scan_geometry and log.angles.shape == (181,)
    assert not log.varying_beams
    assert not any("per-scan" in n for n in log.notes)


def test_flaser_lines_of_different_counts_stay_an_error(tmp_path):
    line = "FLASER {n} {r} 0 0 0 0 0 0 {t} h {t}\n"
    p = tmp_path / "f.clf"
    p.write_text(line.format(n=3, r="1 2 3", t=1) + line.format(n=2, r="1 2", t=2))
    with pytest.raises(
        InputError,
        match=r":2: FLASER has 2 readings, expected 3 .*carry no "
        r"beam angles",
    ):
        read_carmen(p)


def test_mit_keeps_shared_angles(datasets):
    path = datasets / "mit-csail.clf.gz"
    if not path.exists():
        pytest.skip(f"{path} not found")
    log = read_carmen(path)
    assert not log.per_scan_geometry and log.angles.shape == (361,)
    np.testing.assert_array_equal(log.angles, flaser_angles(361))
    assert log.angle_table().shape == (len(log), 361)


def test_max_range_inference_ignores_nan():
    r = np.full((100, 10), 3.0)
    r[:, 0] = 81.83
    padded = np.concatenate([r, np.full((100, 30), np.nan)], axis=1)
    assert infer_max_range(padded) == infer_max_range(r) == 81.83
    assert infer_max_range(np.full((3, 4), np.nan)) == math.inf


# --- the Log model ------------------------------------------------------------------------------


def test_varying_beams_is_about_the_angles_not_the_counts():
    """A table whose scans start at one angle and differ only in how many readings they
    have is not an interlaced laser; one whose start angles differ is."""
    log = per_scan_log(12)
    assert log.varying_beams
    a = np.radians(-90.0) + np.arange(181) * np.radians(1.0)
    scans = [
        Scan(0.5 * j, np.full(181 - j % 2, 2.0), a[: 181 - j % 2], np.zeros(3), 30.0)
        for j in range(6)
    ]
    counts = Log.from_scans(scans)
    assert counts.per_scan_geometry and not counts.varying_beams
    assert not Log.from_scans(scans[:1]).varying_beams
    # one start angle, another resolution: the beams move all the same
    finer = Scan(
        3.0, np.full(181, 2.0), np.radians(-90.0) + np.arange(181) * 0.017, np.zeros(3), 30.0
    )
    assert Log.from_scans([*scans, finer]).varying_beams


def test_log_model_per_scan_table():
    log = per_scan_log(12)
    assert log.per_scan_geometry and log.n_beams == 181
    assert list(log.beam_counts()) == INTERLACED_COUNTS * 3
    # subset slices the table row by row
    sub = log.subset(np.array([1, 4, 7]))
    np.testing.assert_array_equal(sub.angles, log.angles[[1, 4, 7]])
    assert list(sub.beam_counts()) == [180, 181, 180]
    # the span of the longest scan, NaN padding ignored
    assert log.field_of_view == pytest.approx(math.pi)
    # scans that agree collapse to shared angles; shared ones broadcast to a table
    same = Log.from_scans([log.scan(0), log.scan(4)])
    assert not same.per_scan_geometry and same.angles.shape == (181,)
    assert same.angle_table().shape == (2, 181) and same.scan_angles(1) is same.angles
    np.testing.assert_array_equal(same.angle_table()[1], log.angles[4])
    with pytest.raises(ValueError, match="must match ranges"):
        Log(log.times, log.ranges, log.angles[:, :90], log.odom, 30.0)
    holes = log.angles.copy()
    holes[0, 5] = np.nan
    with pytest.raises(ValueError, match="NaN range"):
        Log(log.times, log.ranges, holes, log.odom, 30.0)
    r = log.ranges.copy()
    r[0, 5] = np.nan
    with pytest.raises(ValueError, match="pad the end"):
        Log(log.times, r, holes, log.odom, 30.0)


def test_consumers_place_every_beam_at_its_scans_angle():
    log = per_scan_log(8)
    poses = log.odom
    for stride in (1, 3):
        hits, _, _ = beam_points(log, FitnessConfig(beam_stride=stride, free_samples=4))
        _, ends, hit = scan_endpoints(log, poses, GridConfig(beam_stride=stride))
        for i in range(len(log)):
            a = log.angles[i, ::stride]
            r = log.ranges[i, ::stride]
            lp = log.laser_pose
            want = lp[:2] + r[:, None] * np.c_[np.cos(lp[2] + a), np.sin(lp[2] + a)]
            np.testing.assert_allclose(hits[i], want, atol=1e-12)  # NaN where padded
            world = geometry.transform_points(poses[i], want)
            np.testing.assert_allclose(ends[i], world, atol=1e-12)
            assert not hit[i][np.isnan(r)].any()


def test_lines_follow_each_scans_angles(tmp_path, cli):
    p = tmp_path / "interlaced.clf"
    p.write_text(interlaced_text())
    log = read_carmen(p)
    lines = extract_lines(log)
    for i in range(len(log)):  # the wall x = 2 m, whatever the scan's start angle
        segs = lines.of_scan(i)
        best = segs[np.argmax(np.abs(segs[:, 3] - segs[:, 1]) + np.abs(segs[:, 4] - segs[:, 2]))]
        assert best[R] == pytest.approx(2.0, abs=2e-3) and abs(best[ALPHA]) < 2e-3
    shared = Log(log.times, log.ranges, log.angles[0], log.odom, log.max_range)
    wrong = extract_lines(shared).of_scan(3)  # 0.75° off: the wall comes out turned
    assert np.min(np.abs(wrong[:, ALPHA])) > math.radians(0.5)
    r = cli("lines", p, "--scan", "1", "--out", tmp_path / "lines.png")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "lines.png").exists()


# --- writing and converting ---------------------------------------------------------------------


def test_carmen_writer_keeps_per_scan_angles(tmp_path):
    log = per_scan_log(12)
    out = tmp_path / "w.clf"
    write_carmen(out, log, odometry=True)
    laser = [ln for ln in out.read_text().splitlines() if not ln.startswith(("#", "ODOM"))]
    assert len(laser) == 12 and all(ln.startswith("ROBOTLASER1 ") for ln in laser)
    assert [int(ln.split()[8]) for ln in laser] == INTERLACED_COUNTS * 3  # no padding
    back = read_carmen(out)
    assert back.per_scan_geometry
    np.testing.assert_array_equal(back.beam_counts(), log.beam_counts())
    np.testing.assert_allclose(back.angles, log.angles, rtol=0, atol=1e-6)
    np.testing.assert_allclose(back.ranges, log.ranges, rtol=0, atol=5e-4)
    np.testing.assert_allclose(back.odom, log.odom, atol=1e-6)
    np.testing.assert_allclose(back.laser_pose, log.laser_pose, atol=1e-5)
    assert back.max_range == log.max_range and back.fov == pytest.approx(log.field_of_view)


def test_carmen_writer_flaser_only_for_its_convention(tmp_path):
    t, odom = np.arange(3.0), np.zeros((3, 3))
    ranges = np.full((3, 180), 2.0)
    carmen = Log(t, ranges, flaser_angles(180), odom, 30.0)
    write_carmen(tmp_path / "a.clf", carmen)
    assert "\nFLASER 180 " in (tmp_path / "a.clf").read_text()
    centred = Log(t, ranges, flaser_angles(180, "centered"), odom, 30.0)
    write_carmen(tmp_path / "b.clf", centred)
    assert "\nROBOTLASER1 " in (tmp_path / "b.clf").read_text()
    back = read_carmen(tmp_path / "b.clf")
    assert not back.per_scan_geometry
    np.testing.assert_allclose(back.angles, centred.angles, atol=1e-12)


@pytest.mark.parametrize("target", ["il.bag", "il_ros2"])
def test_convert_carmen_bag_carmen_keeps_per_scan_angles(cli, sim_folder, tmp_path, target):
    src = sim_folder / "log.clf"
    bag, back = tmp_path / target, tmp_path / "back.clf"
    assert cli("convert", src, bag).returncode == 0
    r = cli("convert", bag, back)
    assert r.returncode == 0, r.stderr
    orig, via_bag, again = read_carmen(src), read_log(bag), read_carmen(back)
    for got in (via_bag, again):
        assert got.per_scan_geometry and len(got) == len(orig)
        np.testing.assert_array_equal(got.beam_counts(), orig.beam_counts())
        np.testing.assert_allclose(got.angles, orig.angles, rtol=0, atol=1e-6)
        np.testing.assert_allclose(got.ranges, orig.ranges, rtol=0, atol=1e-5)
        np.testing.assert_allclose(got.odom, orig.odom, atol=1e-5)
    assert [int(n) for n in again.beam_counts()[:4]] == INTERLACED_COUNTS


# --- the simulator ------------------------------------------------------------------------------


def test_simulated_interlace_gives_the_sick_layout(interlaced_sim):
    log, _ = interlaced_sim
    assert log.per_scan_geometry
    assert list(log.beam_counts()[:8]) == INTERLACED_COUNTS * 2
    np.testing.assert_allclose(np.degrees(log.angles[:8, 0]), INTERLACED_STARTS * 2, atol=1e-9)
    np.testing.assert_array_equal(log.angles[0], beam_angles(math.pi, 181))
    assert np.nanmax(log.angles) <= math.pi / 2 + 1e-9
    np.testing.assert_allclose(
        np.nanmax(log.angles[1:4], axis=1), np.radians([89.25, 89.5, 89.75]), atol=1e-12
    )
    assert np.isnan(log.ranges[1:4, 180]).all() and not np.isnan(log.ranges[:, :180]).any()
    # one generator in a fixed order: the scans of phase 0 equal the non-interlaced log's
    plain = simulate(load_world("thesis"), SimConfig(), 1).log
    np.testing.assert_array_equal(log.ranges[::4], plain.ranges[: len(log)][::4])
    np.testing.assert_array_equal(log.odom, plain.odom[: len(log)])


def test_interlace_config_is_checked():
    from pydantic import ValidationError

    with pytest.raises(ValidationError):
        SimConfig(interlace=0)
    with pytest.raises(ValidationError, match="n_beams"):
        SimConfig(interlace=2, n_beams=1)


def test_simulate_cli_writes_robotlaser1_with_interlace(cli, tmp_path):
    cfg = tmp_path / "sim.toml"
    cfg.write_text("interlace = 4\n")
    out = tmp_path / "S"
    r = cli("simulate", "--world", "room", "--seed", "2", "--config", cfg, "--out", out)
    assert r.returncode == 0, r.stderr
    text = (out / "log.clf").read_text()
    assert "\nROBOTLASER1 " in text and "\nFLASER " not in text
    log = read_carmen(out / "log.clf")
    assert log.per_scan_geometry and list(log.beam_counts()[:4]) == INTERLACED_COUNTS
    r = cli("info", out / "log.clf")
    assert r.returncode == 0 and "4 start angles" in r.stdout


# --- mapping ------------------------------------------------------------------------------------


def test_online_run_maps_an_interlaced_log(cli, interlaced_sim, sim_folder, tmp_path):
    log, truth = interlaced_sim
    out = tmp_path / "R"
    r = cli("run", sim_folder / "log.clf", "--out", out)
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["pipeline"] == "online" and m["beams"] == 181
    est = read_tum(out / "trajectory.tum")
    assert len(est) == len(log)
    assert m["truth"]["ate_rmse"] < 0.05  # measured 0.016
    assert m["scan_edges"] > 0  # "auto": on for a laser whose beams move
    assert m["truth"]["ate_rmse"] < 0.5 * m["truth_odometry"]["ate_rmse"]
    right = phase_heading_spread(est.poses, truth)
    # the same ranges with the first scan's angles forced on every scan: each phase's scans
    # are matched turned by its start-angle error
    wrong_log = Log(
        log.times,
        log.ranges,
        log.angles[0],
        log.odom,
        log.max_range,
        log.laser_pose,
        log.odometry,
        log.source,
        log.fov,
    )
    poses, _ = run_online(wrong_log, RunConfig(seed=1))
    wrong = phase_heading_spread(poses, truth)
    assert right < 0.15 and wrong > 0.5, (right, wrong)  # measured 0.02° and 0.74°


def test_path_pipeline_runs_on_an_interlaced_log(cli, sim_folder, tmp_path):
    out = tmp_path / "P"
    r = cli(
        "run",
        sim_folder / "log.clf",
        "--pipeline",
        "path",
        "--method",
        "ga",
        "--generations",
        "2",
        "--population",
        "6",
        "--seed",
        "1",
        "--out",
        out,
    )
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["evaluations"] > 0 and np.isfinite(m["fitness"]["fitness"])
    corrected = read_carmen(out / "corrected.clf")
    assert corrected.per_scan_geometry
    np.testing.assert_allclose(corrected.odom, read_tum(out / "trajectory.tum").poses, atol=1e-5)
