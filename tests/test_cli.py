"""The command line as a user runs it: real files, subprocesses, exit codes."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from evoslam.io.carmen import read_carmen
from evoslam.io.trajectory import read_tum

RESULT_FILES = {
    "map.pgm",
    "map.yaml",
    "map.png",
    "trajectory.tum",
    "corrected.clf",
    "metrics.json",
    "config.toml",
}


def test_info_intel(cli, datasets):
    r = cli("info", datasets / "intel.clf.gz", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["scans"] == 13631 and d["beams"] == 180
    assert d["fov_deg"] == pytest.approx(180.0) and d["max_range_m"] == 81.83


def test_garbage_line_3_exits_2_naming_file_and_line(cli, tmp_path):
    good = "FLASER 3 1 2 3 0 0 0 0 0 0 1.0 h 1.0\n"
    p = tmp_path / "bad.clf"
    p.write_text(good + good + "garbage here\n" + good)
    r = cli("info", p)
    assert r.returncode == 2
    assert f"{p}:3" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize(
    "args",
    [
        ("info", "missing.clf"),
        ("simulate", "--world", "nowhere"),
        ("eval", "missing_dir", "--truth", "x.tum"),
    ],
)
def test_bad_input_is_one_clear_error(cli, tmp_path, args):
    r = cli(*args, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("error:") and "Traceback" not in r.stderr


@pytest.mark.parametrize(
    "name, mean, std",
    [("intel", 7.378, 14.347), ("aces", 0.549, 2.682), ("mit-csail", 1.681, 5.294)],
)
def test_eval_log_against_relations(cli, datasets, name, mean, std):
    r = cli(
        "eval", datasets / f"{name}.clf.gz", "--relations", datasets / f"{name}.relations", "--json"
    )
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert round(d["trans_mean"], 3) == mean and round(d["trans_std"], 3) == std
    assert set(d) == {
        "trans_mean",
        "trans_std",
        "trans_min",
        "trans_max",
        "rot_mean",
        "rot_std",
        "n",
    }


def test_run_odometry_mit_writes_results_folder(cli, datasets, tmp_path):
    out = tmp_path / "R"
    r = cli(
        "run",
        datasets / "mit-csail.clf.gz",
        "--pipeline",
        "path",
        "--method",
        "odometry",
        "--out",
        out,
    )
    assert r.returncode == 0, r.stderr
    assert {p.name for p in out.iterdir()} >= RESULT_FILES
    tr = read_tum(out / "trajectory.tum")
    assert len(tr) == 1988
    log = read_carmen(out / "corrected.clf")
    np.testing.assert_allclose(log.odom, tr.poses, atol=1e-5)
    e = cli("eval", out, "--relations", datasets / "mit-csail.relations", "--json")
    assert round(json.loads(e.stdout)["trans_mean"], 3) == 1.681
    m = json.loads((out / "metrics.json").read_text())
    assert m["scans"] == 1988 and m["method"] == "odometry"


def test_run_failure_leaves_no_folder(cli, tmp_path):
    p = tmp_path / "bad.clf"
    p.write_text("FLASER 3 1 2 3 0 0 0 0 0 0 1.0 h 1.0\nFLASER 3 1 2\n")
    out = tmp_path / "R"
    r = cli("run", p, "--out", out)
    assert r.returncode == 2 and not out.exists()
    assert [q.name for q in tmp_path.iterdir()] == ["bad.clf"]
    # nor the folders it would have gone in
    r = cli("run", tmp_path / "missing.clf", "--out", tmp_path / "deep" / "er" / "R")
    assert r.returncode == 2 and [q.name for q in tmp_path.iterdir()] == ["bad.clf"]


def test_an_unwritable_default_results_place_is_refused_before_the_log_is_read(cli, tmp_path):
    p = tmp_path / "bad.clf"  # its second line would be the error, were the log read first
    p.write_text("FLASER 3 1 2 3 0 0 0 0 0 0 1.0 h 1.0\nFLASER 3 1 2\n")
    (tmp_path / "results").write_text("a file where the results folder goes\n")
    r = cli("run", p, cwd=tmp_path)
    assert r.returncode == 2 and "results: is not a folder" in r.stderr, r.stderr
    assert "bad.clf:2" not in r.stderr and "Traceback" not in r.stderr


def test_default_out_and_latest_link(cli, tmp_path):
    p = tmp_path / "ok.clf"
    p.write_text(
        "".join(f"FLASER 3 1 2 3 {0.1 * i} 0 0 {0.1 * i} 0 0 {i}.0 h {i}.0\n" for i in range(5))
    )
    r = cli("run", p, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    latest = tmp_path / "results" / "latest"
    assert latest.is_symlink() and (latest / "trajectory.tum").exists()


@pytest.mark.parametrize("target", ["mit.bag", "mit_ros2"])
def test_convert_to_bag_and_back_keeps_the_log(cli, datasets, tmp_path, target):
    bag = tmp_path / target
    assert cli("convert", datasets / "mit-csail.clf.gz", bag).returncode == 0
    back = tmp_path / "back.clf"
    r = cli("convert", bag, back)
    assert r.returncode == 0, r.stderr
    orig = read_carmen(datasets / "mit-csail.clf.gz")
    log = read_carmen(back)
    np.testing.assert_allclose(log.odom, orig.odom, atol=1e-5)
    np.testing.assert_allclose(log.ranges, orig.ranges, atol=1e-5)
    np.testing.assert_allclose(log.times, orig.times, atol=1e-6)


def test_a_bug_is_one_error_line_exit_3_and_its_traceback_in_a_file(monkeypatch, capsys, tmp_path):
    import tempfile

    import evoslam.cli as cli_module

    def broken() -> None:
        raise ZeroDivisionError("a bug\nsecond line")

    monkeypatch.setattr(cli_module, "_run", broken)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.setattr(sys, "argv", ["evoslam", "run", "x.clf"])
    with pytest.raises(SystemExit) as ex:
        cli_module.main()
    assert ex.value.code == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: internal error"), err
    assert "ZeroDivisionError: a bug (traceback: " in err and "second line" not in err
    path = Path(err.rsplit("(traceback: ", 1)[1].rstrip(")\n"))
    assert path.parent == tmp_path
    text = path.read_text()
    assert "evoslam run x.clf" in text and "Traceback" in text and "in broken" in text
