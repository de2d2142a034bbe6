"""CARMEN reader and writer: message types, conventions, bad input with line numbers."""

from __future__ import annotations

import gzip
import math

import numpy as np
import pytest

from evoslam.errors import InputError, InputWarning
from evoslam.io import read_log
from evoslam.io.carmen import flaser_angles, infer_max_range, read_carmen
from evoslam.io.carmen_writer import write_carmen


def flaser(n=4, ranges=None, pose=(0, 0, 0), t=1.0):
    r = ranges if ranges is not None else [1.0 + 0.1 * i for i in range(n)]
    p = " ".join(map(str, pose))
    return f"FLASER {n} {' '.join(map(str, r))} {p} {p} {t} host {t}\n"


def write(tmp_path, text, name="log.clf"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_flaser_angle_conventions():
    a = flaser_angles(180)
    assert a[0] == pytest.approx(-math.pi / 2) and np.diff(a) == pytest.approx(math.radians(1))
    a = flaser_angles(361)
    assert a[0] == pytest.approx(-math.pi / 2) and a[-1] == pytest.approx(math.pi / 2)
    assert np.diff(a) == pytest.approx(math.radians(0.5))
    c = flaser_angles(180, "centered")
    assert c.mean() == pytest.approx(0.0, abs=1e-12)


def test_reads_flaser_odom_and_skips_known(tmp_path):
    text = (
        "# comment\nPARAM robot_use_laser on\nSYNC 1 2\n"
        "ODOM 0 0 0 0 0 0 0.5 h 0.5\n"
        + flaser(pose=(1, 2, 0.1), t=1.0)
        + "TRUEPOS 1 2 3 4 5 6 1 h 1\n"
        + flaser(pose=(2, 2, 0.2), t=2.0)
    )
    log = read_carmen(write(tmp_path, text))
    assert len(log) == 2 and log.n_beams == 4
    np.testing.assert_allclose(log.odom[1], [2, 2, 0.2])
    np.testing.assert_allclose(log.times, [1.0, 2.0])
    assert len(log.odometry) == 1


def test_robotlaser1_angles_and_laser_pose(tmp_path):
    n = 5
    r = " ".join(["2.0"] * n)
    line = (
        f"ROBOTLASER1 0 -1.0 2.0 0.5 30.0 0.01 0 {n} {r} 0 "
        "1.1 2.0 0.5 1.0 2.0 0.5 0 0 0 0 0 3.5 host 3.5\n"
    )
    log = read_carmen(write(tmp_path, line))
    np.testing.assert_allclose(log.angles, [-1.0, -0.5, 0.0, 0.5, 1.0])
    assert log.max_range == 30.0 and log.fov == 2.0
    np.testing.assert_allclose(
        log.laser_pose[:2], [0.1 * math.cos(0.5), -0.1 * math.sin(0.5)], atol=1e-12
    )


def test_rawlaser_pose_from_odom(tmp_path):
    n = 3
    text = (
        "ODOM 0 0 0 0 0 0 1.0 h 1.0\nODOM 2 0 0 0 0 0 3.0 h 3.0\n"
        f"RAWLASER1 0 -1.57 3.14 1.57 8.0 0.01 0 {n} 1 2 3 0 2.0 h 2.0\n"
    )
    log = read_carmen(write(tmp_path, text))
    np.testing.assert_allclose(log.odom[0], [1.0, 0.0, 0.0])


def test_prefers_robotlaser_and_laser_flag(tmp_path):
    rl = "ROBOTLASER1 0 -1.0 2.0 1.0 30.0 0.01 0 3 2 2 2 0 0 0 0 0 0 0 0 0 0 0 0 1.0 host 1.0\n"
    text = flaser(n=3, t=1.0) + rl
    p = write(tmp_path, text)
    assert read_carmen(p).max_range == 30.0
    assert read_carmen(p, laser="FLASER").fov == pytest.approx(math.pi)
    with pytest.raises(InputError, match="no RAWLASER2 lines"):
        read_carmen(p, laser="RAWLASER2")


@pytest.mark.parametrize(
    "bad, match",
    [
        ("FLASER 4 1 2 3 0 0 0 0 0 0 1 h 1\n", "expected 15"),
        ("FLASER 4 1 2 x 4 0 0 0 0 0 0 1 h 1\n", "range reading 3 is 'x'"),
        ("FLASER 4 1 2 nan 4 0 0 0 0 0 0 1 h 1\n", "finite non-negative"),
        ("FLASER 4 1 2 -3 4 0 0 0 0 0 0 1 h 1\n", "finite non-negative"),
        ("FLASER 4 1 2 inf 4 0 0 0 0 0 0 1 h 1\n", "finite non-negative"),
        ("FLASER four 1 2 3 4\n", "whole number"),
        ("FLASER 4 1 2 3 4 0 0 q 0 0 0 1 h 1\n", "expected a number"),
        ("this is not a log line\n", "unknown message type 'this'"),
        ("ODOM 1 2 3\n", "ODOM has 4 fields, expected 10"),
    ],
)
def test_bad_line_names_file_and_line(tmp_path, bad, match):
    p = write(tmp_path, flaser() + flaser(t=2.0) + bad + flaser(t=3.0))
    with pytest.raises(InputError, match=match) as err:
        read_carmen(p)
    assert f"{p}:3:" in str(err.value)


def test_beam_count_disagreeing_with_first_scan(tmp_path):
    p = write(tmp_path, flaser(n=4) + flaser(n=5, t=2.0))
    with pytest.raises(InputError, match=r":2: FLASER has 5 readings, expected 4"):
        read_carmen(p)


def test_empty_and_missing(tmp_path):
    with pytest.raises(InputError, match="no laser scans"):
        read_carmen(write(tmp_path, "# nothing\n"))
    with pytest.raises(InputError, match="file not found"):
        read_log(tmp_path / "nope.clf")


def test_gzip_plain_and_truncated(tmp_path):
    text = "".join(flaser(t=float(i)) for i in range(2000))
    gz = tmp_path / "log.clf.gz"
    gz.write_bytes(gzip.compress(text.encode()))
    assert len(read_carmen(gz)) == 2000
    cut = tmp_path / "cut.clf.gz"
    cut.write_bytes(gz.read_bytes()[: len(gz.read_bytes()) // 2])
    with pytest.warns(InputWarning, match=r"cut\.clf\.gz:\d+: the compressed data ends"):
        head = read_carmen(cut)
    # every complete line before the cut, none after; the scans are the first ones, intact
    assert 100 < len(head) < 2000
    np.testing.assert_array_equal(head.times, np.arange(len(head), dtype=float))
    broken = bytearray(gz.read_bytes())
    broken[len(broken) // 2 : len(broken) // 2 + 64] = bytes(64)  # corrupt in the middle
    bad = tmp_path / "bad.clf.gz"
    bad.write_bytes(bytes(broken))
    with pytest.raises(InputError, match=r"bad\.clf\.gz:\d+: "):  # garbage is an error
        read_carmen(bad)


def test_a_log_that_ends_mid_line_keeps_its_complete_lines(tmp_path):
    text = "".join(flaser(t=float(i)) for i in range(5))
    p = write(tmp_path, text + flaser(t=5.0)[:25])  # the last line cut off, no newline
    with pytest.warns(InputWarning, match=r"log\.clf:6: the log ends mid-line"):
        log = read_carmen(p)
    assert len(log) == 5
    # a malformed line that is not the last is still an error
    with pytest.raises(InputError, match=r":6:"):
        read_carmen(write(tmp_path, text + flaser(t=5.0)[:25] + "\n" + flaser(t=6.0)))


def test_max_range_inference():
    r = np.full((100, 10), 3.0)
    r[:, 0] = 81.83
    assert infer_max_range(r) == 81.83
    assert infer_max_range(np.linspace(1, 5, 10000)) == math.inf


def test_writer_round_trip(tmp_path):
    text = "ODOM 0 0 0 0 0 0 0.5 h 0.5\n" + "".join(
        flaser(ranges=[1.0, 2.0, 81.83, 3.0], pose=(i, 0.5 * i, 0.01 * i), t=float(i))
        for i in range(1, 6)
    )
    log = read_carmen(write(tmp_path, text))
    est = log.odom + np.array([0.1, -0.2, 0.05])
    out = tmp_path / "corrected.clf"
    write_carmen(out, log, est, odometry=True)
    back = read_carmen(out)
    np.testing.assert_allclose(back.odom, est, atol=1e-6)
    np.testing.assert_allclose(read_carmen(out, pose_field="estimate").odom, est, atol=1e-6)
    np.testing.assert_allclose(back.ranges, log.ranges)
    np.testing.assert_allclose(back.times, log.times)
    assert len(back.odometry) == 1
    assert not list(tmp_path.glob(".*tmp*"))
