"""Bad input as a new or a hostile user gives it: one clear error (exit 2, no traceback),
never a crash, a hang, a silently wrong number or lost results."""

from __future__ import annotations

import gzip
import os
import shutil

import pytest

from evoslam import results
from evoslam.errors import InputError
from evoslam.io.carmen import read_carmen
from evoslam.io.trajectory import read_tum
from evoslam.metrics import read_relations

SCAN = "FLASER 3 {r} 1 2 0 0 0 0 0 0 {t} h {t}\n"


def clean_error(r, *needles: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert r.stderr.startswith("error:") or "Error:" in r.stderr, r.stderr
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


@pytest.mark.parametrize("args", [("--seed", "-1"), ("--max-range", "inf"),
                                  ("--resolution", "inf"), ("--resolution", "nan")])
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
    inf.write_text("[online]\nmax_interval = inf\n")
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
    clean_error(cli("run", p, "--pipeline", "path", "--out", where, cwd=tmp_path / "sub"),
                "current folder")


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
    dead = 2**22 + 12345
    old = tmp_path / f".R.old-{dead}"
    os.replace(final, old)
    part = tmp_path / f".R.part-{dead}-abc"
    part.mkdir()
    results.recover(final)
    assert (final / "metrics.json").exists() and not old.exists() and not part.exists()
    # and a replacement itself keeps exactly one R, the new one
    with results.results_folder(final) as tmp:
        (tmp / "new").write_text("x")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["R"]
    assert (final / "new").exists() and not (final / "metrics.json").exists()
    shutil.rmtree(final)
