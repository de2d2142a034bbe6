"""Bad input as a new or a hostile user gives it: one clear error (exit 2, no traceback),
never a crash, a hang, a silently wrong number or lost results."""

from __future__ import annotations

import gzip
import os
import shutil
import socket

import pytest

from evoslam import results
from evoslam.errors import InputError
from evoslam.io.carmen import read_carmen
from evoslam.io.trajectory import read_tum
from evoslam.metrics import read_relations

SCAN = "FLASER 3 {r} 1 2 0 0 0 0 0 0 {t} h {t}\n"


def clean_error(r, *needles: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "\nerror:" in "\n" + r.stderr or "Error:" in r.stderr, r.stderr  # one error line
    assert "Traceback" not in r.stderr, r.stderr
    for n in needles:
        assert n in r.stderr, (n, r.stderr)


def log(tmp_path, first: str = "1") -> os.PathLike:
    p = tmp_path / "log.clf"
    p.write_text("".join(SCAN.format(r=first if i == 1 else "1", t=i) for i in range(1, 6)))
    return p


@pytest.mark.parametrize("reading", ["1000000", "1e300", "1_80", "\u0661\u0662"])
def test_an_impossible_or_odd_reading_names_its_line(tmp_path, reading):
    p = log(tmp_path, reading)
    with pytest.raises(InputError, match=f"{p}:1: .*range reading 1"):
        read_carmen(p)


def test_a_scan_with_no_beams_is_an_error(cli, tmp_path):
    p = tmp_path / "empty.clf"
    p.write_text("FLASER 0 0 0 0 0 0 0 1.0 h 1.0\n" * 3)
    clean_error(cli("info", p), f"{p}:1")


@pytest.mark.parametrize(
    "args",
    [("--seed", "-1"), ("--max-range", "inf"), ("--resolution", "inf"), ("--resolution", "nan")],
)
def test_settings_out_of_range_are_rejected_before_the_run(cli, tmp_path, args):
    out = tmp_path / "R"
    clean_error(cli("run", log(tmp_path), "--out", out, *args))
    assert not out.exists()


def test_config_files_that_are_folders_or_not_text(cli, tmp_path):
    clean_error(cli("run", log(tmp_path), "--config", tmp_path), "is a directory")
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"[grid]\nresolution = 0.05 # \xff\n")
    clean_error(cli("run", log(tmp_path), "--config", bad), f"{bad}:2", "UTF-8")
    inf = tmp_path / "inf.toml"
    inf.write_text("[online.motion]\nmax_interval = inf\n")
    clean_error(cli("run", log(tmp_path), "--config", inf), "max_interval")


@pytest.mark.parametrize("special", ["/dev/zero", "fifo"])
def test_devices_and_fifos_are_not_read(cli, tmp_path, special):
    path = special
    if special == "fifo":
        path = tmp_path / "fifo"
        os.mkfifo(path)
    clean_error(cli("info", path), "not a regular file")


@pytest.mark.parametrize("where", [".", ".."])
def test_out_is_never_the_current_folder_or_above(cli, tmp_path, where):
    (tmp_path / "sub").mkdir()
    p = log(tmp_path)
    clean_error(
        cli("run", p, "--pipeline", "path", "--out", where, cwd=tmp_path / "sub"), "current folder"
    )


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads and writes everything")
def test_unreadable_and_unwritable_places(cli, tmp_path):
    p = log(tmp_path)
    truth = tmp_path / "t.tum"
    truth.write_text("1 0 0 0 0 0 0 1\n")
    truth.chmod(0)
    clean_error(cli("eval", p, "--truth", truth), "permission denied")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    clean_error(cli("run", p, "--out", ro / "R"), "permission denied")


def test_gzipped_tum_and_relations_cut_short_or_corrupt(tmp_path):
    rows = "".join(f"{t} {t} 0 0 0 0 0 1\n" for t in range(200))
    data = gzip.compress(rows.encode())
    cut = tmp_path / "cut.tum"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.warns(UserWarning, match="truncated"):
        assert 0 < len(read_tum(cut)) < 200
    bad = tmp_path / "bad.relations"
    bad.write_bytes(data[:12] + bytes(b ^ 0x5A for b in data[12:40]) + data[40:])
    with pytest.raises(InputError, match="corrupt"):
        read_relations(bad)


def test_a_zero_quaternion_is_no_heading(tmp_path):
    p = tmp_path / "q.tum"
    p.write_text("1 0 0 0 0 0 0 1\n2 0 0 0 0 0 0 0\n")
    with pytest.raises(InputError, match=f"{p}:2: .*unit quaternion"):
        read_tum(p)


def test_a_replacement_killed_between_its_renames_is_undone(tmp_path):
    final = tmp_path / "R"
    final.mkdir()
    (final / "metrics.json").write_text("{}")
    # what a kill between the two renames leaves: no R, its old copy under a dead pid
    dead = dead_pid()
    mark = f"{socket.gethostname()} {dead}\n"
    (final / results.MARK).write_text(mark)
    old = tmp_path / f".R.old-{dead}"
    os.replace(final, old)
    part = tmp_path / f".R.part-{dead}-abc"
    part.mkdir()
    (part / results.MARK).write_text(mark)
    # what is not evoslam's is never touched: a user's backup, a stray huge "pid"
    mine = tmp_path / f".R.old-{dead + 1}"
    mine.mkdir()
    huge = tmp_path / ".R.part-99999999999999999999-x"
    huge.mkdir()
    (huge / results.MARK).write_text(mark)
    results.recover(final)
    assert (final / "metrics.json").exists() and not old.exists() and not part.exists()
    assert mine.exists() and huge.exists()
    shutil.rmtree(mine)
    shutil.rmtree(huge)
    # and a replacement itself keeps exactly one R, the new one
    with results.results_folder(final) as tmp:
        (tmp / "new").write_text("x")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["R"]
    assert (final / "new").exists() and not (final / "metrics.json").exists()
    shutil.rmtree(final)


def dead_pid() -> int:
    """A pid no process has (the next free one after a child that has exited)."""
    import subprocess
    import sys

    p = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    return int(p.stdout)


def test_a_folder_name_is_not_a_pattern(tmp_path):
    other = tmp_path / ".xy.old-123"
    other.mkdir()
    (other / results.MARK).write_text(f"{socket.gethostname()} {dead_pid()}\n")
    results.recover(tmp_path / "x?")
    assert other.exists() and not (tmp_path / "x?").exists()


def test_out_never_replaces_what_is_not_evoslams(cli, tmp_path):
    mine = tmp_path / "Documents"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    p = log(tmp_path)
    clean_error(cli("run", p, "--pipeline", "path", "--out", mine), "not an evoslam results")
    assert (mine / "thesis.tex").read_text() == "years of work"
    # a simulation's folder is evoslam's, but it holds this run's log
    sim = tmp_path / "S"
    assert cli("simulate", "--out", sim).returncode == 0
    clean_error(cli("run", sim / "log.clf", "--pipeline", "path", "--out", sim), "holds an input")
    assert (sim / "log.clf").exists()
    # a link to nothing is refused before the run
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    clean_error(
        cli("run", p, "--pipeline", "path", "--out", tmp_path / "dangling"), "link to nothing"
    )


def test_errors_of_the_work_are_not_blamed_on_the_results_folder(tmp_path):
    with pytest.raises(FileNotFoundError), results.results_folder(tmp_path / "R"):
        open(tmp_path / "missing")  # noqa: SIM115
    assert sorted(p.name for p in tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "line, needle",
    [
        ("resolution: abc", "resolution is 'abc'"),
        ("resolution: 0", "resolution is 0"),
        ("resolution: -0.05", "resolution is -0.05"),
        ("resolution: .nan", "resolution is nan"),
        ("origin: zero", "origin is 'zero'"),
        ("negate: maybe", "negate is 'maybe'"),
        ("occupied_thresh: 7", "occupied_thresh is 7"),
    ],
)
def test_map_yaml_values_are_checked(tmp_path, line, needle):
    import numpy as np

    from evoslam.io.mapfile import MapImage, read_map, write_map

    y = tmp_path / "m.yaml"
    write_map(y, MapImage(np.zeros((4, 5), np.uint8), 0.05, np.zeros(2)))
    fields = {"image": "m.pgm", "resolution": "0.05", "origin": "[0.0, 0.0, 0.0]", "negate": "0"}
    key, value = line.split(": ")
    fields[key] = value
    y.write_text("".join(f"{k}: {v}\n" for k, v in fields.items()))
    with pytest.raises(InputError, match=f"{y}: {needle}"):
        read_map(y)
    y.write_bytes(b"image: m.pgm\nresolution: 0.05 # \xff\norigin: [0, 0, 0]\n")
    with pytest.raises(InputError, match=f"{y}:2: .*UTF-8"):
        read_map(y)
    with pytest.raises(InputError, match="is a directory"):
        read_map(tmp_path)


@pytest.mark.parametrize(
    "args, needle",
    [
        (("--resolution", "1e-4"), "--resolution"),
        (("--resolution", "1e-6"), "--resolution"),
        (("--config", "margin.toml"), "margin 1e+07"),
        (("--config", "field.toml"), "online.submap.resolution"),
    ],
)
def test_grids_are_checked_against_memory_before_the_run(cli, tmp_path, args, needle):
    (tmp_path / "margin.toml").write_text("[grid]\nmargin = 1e7\n")
    (tmp_path / "field.toml").write_text("[online.submap]\nresolution = 1e-4\n")
    out = tmp_path / "R"
    r = cli("run", log(tmp_path), "--out", out, *args, cwd=tmp_path)
    clean_error(r, needle, "memory available")
    assert not out.exists()


def test_an_experiment_whose_every_run_fails_is_an_error(cli, tmp_path):
    exp = tmp_path / "e.toml"
    exp.write_text(
        'name = "e"\nruns = 2\n[base]\nlog = "missing.clf"\npipeline = "path"\n'
        'method = "odometry"\n'
    )
    r = cli("experiment", exp, "--db", tmp_path / "e.db", "--workers", "1", cwd=tmp_path)
    clean_error(r, "every run failed")
    (tmp_path / "file").write_text("x")
    clean_error(
        cli("experiment", exp, "--db", tmp_path / "file" / "e.db", cwd=tmp_path),
        "cannot open the experiment database",
    )


def test_options_of_the_other_format_are_rejected(cli, tmp_path, datasets):
    clean_error(cli("info", log(tmp_path), "--scan-topic", "/scan"), "--scan-topic")
    clean_error(
        cli("info", datasets / "bags" / "mit-csail.orig.bag", "--laser", "FLASER"), "--laser"
    )


def test_scans_out_of_time_order(cli, tmp_path):
    p = tmp_path / "shuffled.clf"
    p.write_text("".join(SCAN.format(r="1", t=t) for t in (1, 2, 5, 3, 4)))
    r = cli("info", p, "--json")
    assert r.returncode == 0 and '"duration_s": 4.0' in r.stdout
    assert '"time_backwards": 2' in r.stdout
    clean_error(
        cli(
            "run",
            p,
            "--pipeline",
            "path",
            "--method",
            "ga",
            "--segment-length",
            "0.5",
            "--out",
            tmp_path / "R",
        ),
        "scan 4 (t = 3.000000) is stamped before scan 3",
    )
    rel = tmp_path / "r.relations"
    rel.write_text("1 2 0 0 0 0 0 0\n")
    r = cli("eval", p, "--relations", rel)  # pairs by time: a warning, not a wrong number
    assert r.returncode == 0 and "warning:" in r.stderr and "stamped before" in r.stderr


def test_relations_are_scored_only_against_poses_near_their_ends(cli, tmp_path):
    p = log(tmp_path)  # scans at 1 … 5 s
    rel = tmp_path / "other.relations"
    rel.write_text("".join(f"{t} {t + 1} 0 0 0 0 0 0\n" for t in range(1000, 1010)))
    clean_error(cli("eval", p, "--relations", rel), "10 of 10 relations", "another log")
    one = tmp_path / "one.tum"
    one.write_text("1 0 0 0 0 0 0 1\n")
    near = tmp_path / "near.relations"
    near.write_text("".join(f"{t} {t + 1} 0 0 0 0 0 0\n" for t in range(1, 40)))
    clean_error(cli("eval", one, "--relations", near), "another log")


def test_an_unwritable_install_caches_its_kernels_in_the_temporary_folder(monkeypatch):
    # (as root every folder is writable, so the decision is tested, not the permission)
    import tempfile

    import evoslam

    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setattr(os, "access", lambda *a, **k: False)
    evoslam._numba_cache()
    assert os.environ["NUMBA_CACHE_DIR"].startswith(tempfile.gettempdir())
    monkeypatch.setenv("NUMBA_CACHE_DIR", "/elsewhere")
    evoslam._numba_cache()  # a user's own choice stays
    assert os.environ["NUMBA_CACHE_DIR"] == "/elsewhere"


def test_experiment_workers_die_with_a_killed_parent(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    import psutil

    exp = tmp_path / "k.toml"
    exp.write_text(
        'name = "k"\nruns = 4\n[base]\nworld = "thesis"\npipeline = "path"\n'
        'method = "ga"\n[base.ga]\ngenerations = 100000\n'
    )
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "evoslam.cli",
            "experiment",
            exp,
            "--db",
            tmp_path / "k.db",
            "--workers",
            "2",
        ],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        parent = psutil.Process(proc.pid)
        deadline = time.monotonic() + 60
        while len(parent.children()) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        kids = parent.children(recursive=True)
        assert len(kids) >= 2, "the pool's workers did not start"
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        _, alive = psutil.wait_procs(kids, timeout=10)
        assert not alive, f"workers outlived their parent: {alive}"
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.parametrize(
    "toml, needle",
    [
        ("[grid]\nmargin = 1" + "0" * 400 + "\n", "401 digits"),
        ('[fitness]\nresolution = "1e-300"\n', "plausible range"),
        ('[ga]\npopulation = "1_80"\n', "is not a number"),
        ("[online.motion]\nodom_noise = [true, 0.1, 0.02, 0.1]\n", "true is not a number"),
        ("[fitness]\nresolution = 1e-5\n", "fitness grids"),
        ("[chromosome]\nsegment_length = 1e-8\n", "segment_length"),
    ],
)
def test_settings_that_would_overflow_or_exhaust_memory(cli, tmp_path, toml, needle):
    p = tmp_path / "c.toml"
    p.write_text(toml)
    sim = tmp_path / "S"
    assert cli("simulate", "--out", sim).returncode == 0
    out = tmp_path / "R"
    clean_error(
        cli(
            "run",
            sim / "log.clf",
            "--pipeline",
            "path",
            "--method",
            "ga",
            "--config",
            p,
            "--out",
            out,
        ),
        needle,
    )
    assert not out.exists()


@pytest.mark.parametrize(
    "toml, needle",
    [
        ('pipeline = ["path"]\n', "pipeline: Input should be a valid string"),
        ("[pipeline]\nmethod = 'ga'\n", "pipeline: Input should be a valid string"),
        ('pipeline = "path"\nmethod = "lbgaom"\nga = 5\n', "ga: Input should be a valid dict"),
        ('pipeline = "path"\nmethod = "lbgaom"\nbudget = "x"\n', "budget: Input should be"),
        ('method = "xyz"\n', "method 'xyz' is not one evoslam has; the online pipeline takes"),
    ],
)
def test_settings_of_the_wrong_kind_name_their_setting(cli, tmp_path, toml, needle):
    """Before a method's own defaults are filled in, a pipeline or section of the wrong
    kind is left for its own check to name."""
    p = tmp_path / "c.toml"
    p.write_text(toml)
    out = tmp_path / "R"
    clean_error(cli("run", log(tmp_path), "--config", p, "--out", out), str(p), needle)
    assert not out.exists()


@pytest.mark.parametrize(
    "fault, needle",
    [("range_max", "range_max is nan"), ("odometry", "message 3 of"), ("one_beam_angle", None)],
)
def test_bags_with_impossible_scans_or_odometry(tmp_path, fault, needle):
    import numpy as np

    from evoslam.io.rosbag import read_bag
    from evoslam.io.rosbag_writer import write_bag

    lg = read_carmen(log(tmp_path))
    if fault == "range_max":
        lg.max_range = float("nan")
    elif fault == "odometry":
        lg.odom[2, 0] = np.nan
        lg.odometry.poses[2, 0] = np.nan
    else:  # one beam: a scan whose angle increment no reader can use
        lg.ranges, lg.angles = lg.ranges[:, :1].copy(), lg.angles[:1].copy()
    bag = tmp_path / "b.bag"
    write_bag(lg, bag)
    if needle is None:
        with pytest.raises(InputError, match="angle_increment is 0"):
            read_bag(bag)
        return
    with pytest.raises(InputError, match=needle):
        read_bag(bag)


def test_experiment_names_and_messages(cli, tmp_path):
    exp = tmp_path / "e.toml"
    exp.write_text('name = 1979-05-27T07:32:00\n[base]\nworld = "thesis"\n')
    clean_error(cli("experiment", exp, "--db", tmp_path / "e.db"), "name must be a string")
    p = tmp_path / "b.clf"
    p.write_text("FLASER 3 1 2 3 x 0 0 0 0 0 1.0 h 1.0\n")
    clean_error(cli("info", p), f"{p}:1", "field 5 (pose x)")
    clean_error(cli("info", log(tmp_path), "--laser", "ODOM"), "not a laser message type")
    clean_error(
        cli("run", log(tmp_path), "--p-mutation", "nan", "--out", tmp_path / "R"), "finite number"
    )
    gz = tmp_path / "g.clf.gz"
    gz.write_bytes(b"\x1f\x8b\x08\x00" + bytes(40))
    r = cli("info", gz)
    clean_error(r, "before its first line")
    assert f"{gz}:0" not in r.stderr


@pytest.mark.parametrize(
    "flags",
    [
        ["--generations", "1"],
        ["--epsilon", "1", "--q", "3"],
        ["--layer", "1"],
        ["--mutation", "hom"],
    ],
)
def test_path_optimiser_flags_on_the_online_pipeline_are_refused(cli, tmp_path, flags):
    # the online pipeline would run exactly as without them: refused, naming each one
    out = tmp_path / "R"
    r = cli("run", log(tmp_path), *flags, "--out", out)
    clean_error(r, "the online pipeline does not use", *[f for f in flags if f.startswith("--")])
    assert not out.exists()


def test_config_file_settings_the_run_does_not_read_are_refused(cli, tmp_path):
    src = log(tmp_path)
    bad = tmp_path / "bad.toml"
    bad.write_text("[ga]\ngenerations = 5\n[online.motion]\nmin_travel = 0.3\n")
    r = cli("run", src, "--config", bad, "--out", tmp_path / "R")
    clean_error(r, f"{bad}: ga.generations", "the online pipeline does not use")
    assert "online.motion.min_travel" not in r.stderr and not (tmp_path / "R").exists()
    # on the path pipeline the online section is the one ignored, and HOM's flags with ga
    bad.write_text("pipeline = 'path'\nmethod = 'ga'\n[online.search]\nepsilon = 0.1\n")
    clean_error(
        cli("run", src, "--config", bad, "--out", tmp_path / "R"),
        f"{bad}: online.search.epsilon",
        "ga on the path pipeline does not use",
    )
    clean_error(
        cli(
            "run",
            src,
            "--pipeline",
            "path",
            "--method",
            "ga",
            "--epsilon",
            "0.3",
            "--generations",
            "2",
            "--out",
            tmp_path / "R",
        ),
        "--epsilon",
    )
    # what a path method does not read: the GA's operators beside RMHC, any search setting
    # with raw odometry, the grid fitness beside LBGAOM's line fitness
    for flags, bad in (
        (["--method", "rmhc", "--q", "2"], "--q"),
        (["--method", "odometry", "--generations", "2"], "--generations"),
        (["--method", "lbgaom", "--layer", "1"], "--layer"),
    ):
        r = cli("run", src, "--pipeline", "path", *flags, "--out", tmp_path / "R")
        clean_error(r, bad, "on the path pipeline does not use")
    # ... HOM's particle settings with HOM around one mean path
    r = cli(
        "run",
        src,
        "--pipeline",
        "path",
        "--method",
        "hom",
        "--n-mutation",
        "3",
        "--config",
        _toml(tmp_path, "[hom]\nsearch = 'mean'\n"),
        "--out",
        tmp_path / "R",
    )
    clean_error(r, "--n-mutation")
    # and what they do read is not refused: DE's start spread, every method's elitism
    # (the budget counts it)
    de = _toml(
        tmp_path,
        "[ga]\ninit_spread = 0.3\nelitism = 2\ngenerations = 2\npopulation = 6\n"
        "[chromosome]\nsegment_length = 0.5\n",
    )
    r = cli(
        "run",
        moving(tmp_path, "1 2 3"),
        "--pipeline",
        "path",
        "--method",
        "de",
        "--config",
        de,
        "--out",
        tmp_path / "D",
    )
    assert r.returncode == 0, r.stderr
    # a results folder's own config.toml holds every section, and runs again as it is
    good = tmp_path / "good.toml"
    good.write_text("[online.motion]\nmin_travel = 0.3\n")
    assert cli("run", src, "--config", good, "--out", tmp_path / "A").returncode == 0
    r = cli("run", src, "--config", tmp_path / "A" / "config.toml", "--out", tmp_path / "B")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "A" / "trajectory.tum").read_text() == (
        tmp_path / "B" / "trajectory.tum"
    ).read_text()


def _toml(tmp_path, text: str):
    p = tmp_path / f"s{abs(hash(text))}.toml"
    p.write_text(text)
    return p


def test_a_log_without_returns_is_refused_by_the_path_fitness(cli, tmp_path):
    # every reading a no-return: raw odometry's map is empty and every fitness 0/0
    p = moving(tmp_path, "81.9 81.9 81.9")
    args = ["--pipeline", "path", "--method", "hom", "--generations", "2"]
    r = cli("run", p, *args, "--segment-length", "0.5", "--out", tmp_path / "R")
    clean_error(r, str(p), "no laser returns")
    assert not (tmp_path / "R").exists()


def moving(tmp_path, ranges: str) -> os.PathLike:
    """Ten scans of three beams, 0.3 m apart along x."""
    p = tmp_path / "moving.clf"
    p.write_text(
        "".join(
            f"FLASER 3 {ranges} {0.3 * i:.1f} 0 0 {0.3 * i:.1f} 0 0 {i} h {i}\n" for i in range(10)
        )
    )
    return p


def test_a_log_that_states_no_maximum_range_is_drawn_without_truth(cli, tmp_path):
    # FLASER states no maximum range, and readings that do not pile up at their largest
    # leave it unknown (inf): raw odometry's picture took its cells' size from it
    p = tmp_path / "unstated.clf"
    p.write_text(
        "".join(
            f"FLASER 3 1.0 2.5 {4 + 0.1 * i:.1f} {0.3 * i:.1f} 0 0 {0.3 * i:.1f} 0 0 {i} h {i}\n"
            for i in range(10)
        )
    )
    assert read_carmen(p).max_range == float("inf")
    args = ["--pipeline", "path", "--method", "hom", "--generations", "2"]
    r = cli("run", p, *args, "--segment-length", "0.5", "--out", tmp_path / "R")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "R" / "map.png").stat().st_size > 0
