"""``evoslam data``: the standard logs fetched from a real HTTP server on loopback (a mirror
built from the shared bags and relations, plus damaged copies), verified, cached, and run by
name; no test needs the internet."""

from __future__ import annotations

import hashlib
import http.server
import json
import re
import socket
import threading
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from evoslam.datasets import DATASETS

MIT = DATASETS["mit-csail"]
ACES = DATASETS["aces"]


class Mirror:
    """A folder served on 127.0.0.1 with a count of the requests per path. Under
    ``/broken/`` every file is announced at its full length and cut off half-way."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.hits: Counter[str] = Counter()
        mirror = self

        class Handler(http.server.SimpleHTTPRequestHandler):
            def __init__(self, *args, **kwargs) -> None:
                super().__init__(*args, directory=str(root), **kwargs)

            def do_GET(self) -> None:
                mirror.hits[self.path] += 1
                if self.path.startswith("/broken/"):
                    body = (root / "good" / self.path.removeprefix("/broken/")).read_bytes()
                    self.send_response(200)
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body[: len(body) // 2])
                    self.wfile.flush()
                    self.close_connection = True
                    return
                super().do_GET()

            def log_message(self, *args) -> None:  # quiet
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def _layout(top: Path, bag: bytes | Path, relations: Path | None) -> None:
    """``top/bag/mit-csail.orig.bag`` (a link to a file, or these bytes) and the relations."""
    (top / "bag").mkdir(parents=True)
    b = top / MIT.log.path
    if isinstance(bag, Path):
        b.symlink_to(bag)
    else:
        b.write_bytes(bag)
    if relations is not None:
        (top / "data").mkdir()
        (top / MIT.relations.path).symlink_to(relations)


@pytest.fixture(scope="module")
def mirror(datasets: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Mirror]:
    bags = datasets / "bags"
    if not (bags / "mit-csail.orig.bag").exists():
        pytest.skip(f"published bags not found in {bags}")
    root = tmp_path_factory.mktemp("mirror")
    good = root / "good"
    for sub in ("bag", "data"):
        (good / sub).mkdir(parents=True)
    for name in ("intel", "aces", "mit-csail"):
        ds = DATASETS[name]
        (good / ds.log.path).symlink_to(bags / f"{name}.orig.bag")
        (good / ds.relations.path).symlink_to(datasets / f"{name}.relations")
    raw = (bags / "mit-csail.orig.bag").read_bytes()
    flipped = bytearray(raw)
    for i in range(1000, len(raw), len(raw) // 7):  # same length, a few bytes inverted
        flipped[i] ^= 0xFF
    rel = datasets / "mit-csail.relations"
    _layout(root / "flipped", bytes(flipped), rel)
    _layout(root / "short", raw[: len(raw) // 3], rel)
    _layout(root / "norel", bags / "mit-csail.orig.bag", None)
    m = Mirror(root)
    yield m
    m.close()


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty cache of this test's own; the CLI subprocesses inherit the environment."""
    c = tmp_path / "cache"
    monkeypatch.setenv("EVOSLAM_CACHE", str(c))
    return c


def _use(monkeypatch: pytest.MonkeyPatch, mirror: Mirror, top: str) -> str:
    url = f"{mirror.url}/{top}"
    monkeypatch.setenv("EVOSLAM_DATA_URL", url)
    return url


def _files(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if not p.is_dir())


def _listing(cli) -> dict[str, dict]:
    r = cli("data", "list", "--json")
    assert r.returncode == 0, r.stderr
    return {row["name"]: row for row in json.loads(r.stdout)["logs"]}


def test_get_verifies_caches_and_does_not_fetch_twice(cli, mirror, cache, monkeypatch):
    _use(monkeypatch, mirror, "good")
    assert _listing(cli)["mit-csail"]["cached"] == "no"
    before = sum(mirror.hits.values())
    r = cli("data", "get", "mit-csail")
    assert r.returncode == 0, r.stderr
    assert "mit-csail: downloaded, sha256 verified" in r.stdout
    assert _files(cache) == sorted([MIT.log.path, MIT.relations.path])
    for remote in MIT.files:
        assert hashlib.sha256((cache / remote.path).read_bytes()).hexdigest() == remote.sha256
    assert mirror.hits[f"/good/{MIT.log.path}"] == 1
    assert sum(mirror.hits.values()) - before == 2
    rows = _listing(cli)
    assert rows["mit-csail"]["cached"] == "yes" and rows["intel"]["cached"] == "no"
    again = cli("data", "get", "mit-csail")
    assert again.returncode == 0, again.stderr
    assert "mit-csail: cached" in again.stdout
    assert sum(mirror.hits.values()) - before == 2  # nothing fetched the second time
    table = cli("data", "list")
    assert table.returncode == 0 and f"cache: {cache} " in table.stdout


@pytest.mark.parametrize(
    ("top", "says"),
    [
        ("flipped", "the download does not match: 775841 bytes arrived with another sha256"),
        ("short", "the download is incomplete: 258613 of 775841 bytes arrived"),
        # cut off mid-body: urllib3 2 notices the short body, urllib3 1 leaves it to the hash
        ("broken", r"(the connection broke off after|the download is incomplete:) 38\d+ of 775841"),
    ],
)
def test_damaged_download_is_an_error_and_leaves_nothing(
    cli, mirror, cache, monkeypatch, top, says
):
    url = _use(monkeypatch, mirror, top)
    r = cli("data", "get", "mit-csail")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.splitlines()[-1].startswith(f"error: {url}/{MIT.log.path}: ")
    assert re.search(says, r.stderr), r.stderr
    assert f"(expected 775841 bytes with sha256 {MIT.log.sha256}); nothing was kept" in r.stderr
    assert _files(cache) == []  # not the damaged bag, not a temporary file
    assert _listing(cli)["mit-csail"]["cached"] == "no"


def test_missing_file_on_the_server_keeps_the_verified_bag(cli, mirror, cache, monkeypatch):
    url = _use(monkeypatch, mirror, "norel")
    r = cli("data", "get", "mit-csail")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert f"error: {url}/{MIT.relations.path}: HTTP 404" in r.stderr
    assert _files(cache) == [MIT.log.path]
    assert _listing(cli)["mit-csail"]["cached"] == "part"


def test_network_and_name_errors(cli, cache, monkeypatch):
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setenv("EVOSLAM_DATA_URL", f"http://127.0.0.1:{port}")
    r = cli("data", "get", "aces")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert f"error: http://127.0.0.1:{port}/bag/aces.orig.bag: cannot connect" in r.stderr
    assert "refused" in r.stderr
    assert not cache.exists() or _files(cache) == []
    for args, says in [
        (
            ("data", "get", "intel", "nope"),
            "error: nope: not a standard log; the known ones: intel",
        ),
        (("data", "get"), "give one or more names"),
        (("run", "intel"), "run `evoslam data get intel` first"),
        (("info", "mit-csail"), "run `evoslam data get mit-csail` first"),
        (("info", "intl"), "error: intl: file not found, nor a standard log"),
    ]:
        r = cli(*args)
        assert r.returncode == 2 and says in r.stderr and "Traceback" not in r.stderr, args
    monkeypatch.setenv("EVOSLAM_DATA_URL", "/some/folder")
    r = cli("data", "get", "aces")
    assert r.returncode == 2 and "EVOSLAM_DATA_URL: must be an http:// or https:// URL" in r.stderr


def test_damaged_cache_is_refused_and_fetched_again(cli, mirror, cache, monkeypatch):
    _use(monkeypatch, mirror, "good")
    assert cli("data", "get", "mit-csail").returncode == 0
    bag = cache / MIT.log.path
    data = bytearray(bag.read_bytes())
    data[5000] ^= 0xFF
    bag.write_bytes(bytes(data))
    assert _listing(cli)["mit-csail"]["cached"] == "part"  # the sha256 is checked
    r = cli("info", "mit-csail")
    assert r.returncode == 2 and "is damaged" in r.stderr and "data get mit-csail" in r.stderr
    hits = mirror.hits[f"/good/{MIT.log.path}"]
    assert cli("data", "get", "mit-csail").returncode == 0
    assert mirror.hits[f"/good/{MIT.log.path}"] == hits + 1
    assert hashlib.sha256(bag.read_bytes()).hexdigest() == MIT.log.sha256


def test_a_file_of_that_name_comes_first(cli, cache, tmp_path):
    (tmp_path / "mit-csail").write_text(
        "".join(f"FLASER 3 1 2 3 {0.1 * i} 0 0 {0.1 * i} 0 0 {i}.0 h {i}.0\n" for i in range(5))
    )
    r = cli("info", "mit-csail", "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["scans"] == 5


def test_run_and_eval_by_name_equal_the_carmen_copy(cli, mirror, cache, monkeypatch, datasets):
    """The downloaded bag gives what the shared CARMEN file gives: the same odometry path
    (to the bag's float32) and the same relations error."""
    _use(monkeypatch, mirror, "good")
    assert cli("data", "get", "mit-csail").returncode == 0
    work = cache.parent
    errors = {}
    for log, out in (("mit-csail", "R"), (datasets / "mit-csail.clf.gz", "C")):
        r = cli("run", log, "--pipeline", "path", "--method", "odometry", "--out", work / out)
        assert r.returncode == 0, r.stderr
        r = cli("eval", work / out, "--relations", "mit-csail", "--json")
        assert r.returncode == 0, r.stderr
        errors[out] = json.loads(r.stdout)
    m = json.loads((work / "R" / "metrics.json").read_text())
    assert m["scans"] == MIT.scans and m["log"] == str(cache / MIT.log.path)
    assert errors["R"]["n"] == errors["C"]["n"] > 0
    for k in ("trans_mean", "rot_mean"):
        assert errors["R"][k] == pytest.approx(errors["C"][k], rel=1e-5), k
    from evoslam.io.trajectory import read_tum

    a, b = (read_tum(work / o / "trajectory.tum") for o in ("R", "C"))
    np.testing.assert_allclose(a.poses, b.poses, atol=1e-5)


def test_aces_is_read_with_carmen_beam_angles(cli, mirror, cache, monkeypatch, datasets):
    """The ACES bag spreads 180 beams over 180°: get converts it once to the CARMEN log it came
    from (1° apart from -90°), which equals the shared CARMEN copy; the bag stays as it is."""
    from evoslam.io import read_log

    _use(monkeypatch, mirror, "good")
    r = cli("data", "get", "aces")
    assert r.returncode == 0, r.stderr
    copy = cache / "clf" / "aces.clf.gz"
    assert _files(cache) == sorted(
        [ACES.log.path, ACES.relations.path, "clf/aces.clf.gz", "clf/aces.clf.gz.sha256"]
    )
    r = cli("info", "aces", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["file"] == str(copy) and d["scans"] == ACES.scans
    assert (d["angle_min_deg"], d["angle_max_deg"]) == (pytest.approx(-90), pytest.approx(89))
    bag = json.loads(cli("info", cache / ACES.log.path, "--json").stdout)
    assert bag["angle_max_deg"] == pytest.approx(90)  # the bag as published
    got, shared = read_log(copy), read_log(datasets / "aces.clf.gz")
    for field in ("times", "angles", "odom", "ranges"):
        np.testing.assert_array_equal(getattr(got, field), getattr(shared, field), field)
    # a damaged copy is noticed, and made again without downloading
    copy.write_bytes(copy.read_bytes()[:1000])
    r = cli("run", "aces", "--out", cache.parent / "R")
    assert r.returncode == 2 and "CARMEN copy" in r.stderr and "data get aces" in r.stderr
    hits = sum(mirror.hits.values())
    assert cli("data", "get", "aces").returncode == 0
    assert sum(mirror.hits.values()) == hits
    np.testing.assert_array_equal(read_log(copy).ranges, shared.ranges)
    # a copy of another text (as another version's writer would make) is not trusted either
    mark = cache / "clf" / "aces.clf.gz.sha256"
    gz_sha, text_sha, name = mark.read_text().split()
    assert text_sha == ACES.carmen_sha256  # the text this version writes, pinned
    mark.write_text(f"{gz_sha}  {'0' * 64}  {name}\n")
    r = cli("info", "aces")
    assert r.returncode == 2 and "CARMEN copy" in r.stderr
    assert cli("data", "get", "aces").returncode == 0
    assert mark.read_text().split()[1] == ACES.carmen_sha256


def test_get_goes_on_after_a_failure_and_clears_what_killed_fetches_left(
    cli, mirror, cache, monkeypatch
):
    import os
    import time

    _use(monkeypatch, mirror, "good")  # fr079 is not on this mirror: HTTP 404
    (cache / "bag").mkdir(parents=True)
    old = cache / "bag" / "tmp1234abcd"  # a download killed an hour ago ...
    old.write_bytes(b"x" * 100)
    os.utime(old, (time.time() - 7200, time.time() - 7200))
    fresh = cache / "bag" / "tmp5678efgh"  # ... and one that may still be running
    fresh.write_bytes(b"y")
    dead = cache / "bag" / f".intel.clf.gz.{2**22 + 7}.clf"  # a conversion of no process
    dead.write_bytes(b"z")
    r = cli("data", "get", "fr079", "mit-csail")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "HTTP 404" in r.stderr and "1 of 2 logs could not be fetched: fr079" in r.stderr
    assert "mit-csail: downloaded" in r.stdout  # the second was still fetched
    assert not old.exists() and not dead.exists() and fresh.exists()


def test_a_malformed_mirror_url_says_so(cli, cache, monkeypatch):
    monkeypatch.setenv("EVOSLAM_DATA_URL", "http://127.0.0.1:99999/x")
    r = cli("data", "get", "mit-csail")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "not a valid URL" in r.stderr and "incomplete" not in r.stderr


def test_an_experiment_names_a_standard_log(cli, mirror, cache, monkeypatch, tmp_path):
    _use(monkeypatch, mirror, "good")
    assert cli("data", "get", "mit-csail").returncode == 0
    exp = tmp_path / "e.toml"
    exp.write_text(
        'name = "by-name"\nruns = 1\n[base]\nlog = "mit-csail"\npipeline = "path"\n'
        '[grid]\nmethod = ["odometry"]\n'
    )
    db = tmp_path / "e.db"
    r = cli("experiment", exp, "--db", db, "--workers", "1")
    assert r.returncode == 0 and "1 runs done, 0 failed" in r.stdout, r.stdout + r.stderr
