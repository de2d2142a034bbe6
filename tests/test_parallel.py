"""Parallel work: forked workers give the serial result, and a run does not depend on its cores."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from evoslam import parallel
from evoslam.io.trajectory import read_tum

needs_fork = pytest.mark.skipif(not parallel.can_fork(), reason="no fork on this platform")


@pytest.fixture
def two_workers(monkeypatch):
    """As on a machine with three cores, whatever NUMBA_NUM_THREADS the tests run with."""
    monkeypatch.setattr(parallel, "workers", lambda: 2)


@needs_fork
def test_chunks_in_forked_workers_join_in_order(two_workers):
    parents = []

    def part(lo: int, hi: int) -> tuple[int, list[int]]:
        parents.append(lo)  # only the chunk run here changes this process
        return os.getpid(), [i * i for i in range(lo, hi)]

    out = parallel.chunks(part, 1000, 100)
    assert [x for _, chunk in out for x in chunk] == [i * i for i in range(1000)]
    pids = [pid for pid, _ in out]
    assert pids[0] == os.getpid() and len(set(pids)) == 3  # two of them were other processes
    assert parents == [0]


@needs_fork
def test_small_work_stays_in_this_process(two_workers):
    out = parallel.chunks(lambda lo, hi: (os.getpid(), hi - lo), 150, 100)
    assert out == [(os.getpid(), 150)]


@needs_fork
def test_a_failing_worker_is_an_error_not_a_lost_chunk(two_workers):
    def part(lo: int, hi: int) -> int:
        if lo > 0:
            raise ValueError(f"chunk at {lo}")
        return hi - lo

    with pytest.raises(parallel.WorkerError, match="ValueError: chunk at"):
        parallel.chunks(part, 600, 100)


def test_threads_setting_is_clamped_to_what_numba_may_use():
    n = parallel.available()
    try:
        assert parallel.set_threads(0) == n
        assert parallel.set_threads(n + 5) == n
        assert parallel.set_threads(1) == 1 and parallel.workers() == 0
        if parallel.can_fork() and n >= 2:
            parallel.set_threads(0)
            assert parallel.workers() == n - 1  # by default every core, two included
            parallel.set_threads(2)
            assert parallel.workers() == 1
    finally:
        parallel.set_threads(0)


def run_with(cli_dir: Path, log: Path, cores: int, out: Path) -> dict:
    env = {**os.environ, "NUMBA_NUM_THREADS": str(cores)}
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "evoslam.cli",
            "run",
            str(log),
            "--out",
            str(out),
            "--threads",
            str(cores),
        ],
        capture_output=True,
        text=True,
        env=env,
        cwd=cli_dir,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    return json.loads((out / "metrics.json").read_text())


@needs_fork
def test_a_run_gives_the_same_poses_on_one_core_and_on_two(cli, tmp_path):
    # with two cores the graph side (graph, loop searches) runs in a process beside the
    # front-end and the final passes run in forked chunks; every search draws from its own
    # generator and its closures enter the graph at the same scan, so nothing may change
    r = cli("simulate", "--world", "thesis", "--seed", "2", "--out", tmp_path / "S")
    assert r.returncode == 0, r.stderr
    log = tmp_path / "S" / "log.clf"
    one = run_with(tmp_path, log, 1, tmp_path / "one")
    two = run_with(tmp_path, log, 2, tmp_path / "two")
    assert one["threads"] == 1 and two["threads"] == 2
    assert one["loops_accepted"] > 10  # closures were searched and entered
    assert two["loops_accepted"] == one["loops_accepted"]
    a = read_tum(tmp_path / "one" / "trajectory.tum").poses
    b = read_tum(tmp_path / "two" / "trajectory.tum").poses
    np.testing.assert_array_equal(a, b)
    # the searches ran in the graph process (the front-end waited for it) and only there
    assert two["loop_wait_s"] > 0 and one["loop_wait_s"] == 0 and two["loop_search_s"] > 0
    assert two["worker_memory_mb"] > 0 and one["worker_memory_mb"] == 0
    assert len(two["trace"]) >= 2
    scans, seconds, rss = np.array(two["trace"]).T
    assert (np.diff(scans) > 0).all() and (np.diff(seconds) >= 0).all() and (rss > 0).all()


def test_threads_flag(cli, tmp_path):
    r = cli("simulate", "--world", "room", "--seed", "1", "--out", tmp_path / "S")
    assert r.returncode == 0, r.stderr
    r = cli("run", tmp_path / "S" / "log.clf", "--threads", "1", "--out", tmp_path / "R")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "R" / "metrics.json").read_text())["threads"] == 1
    r = cli("run", tmp_path / "S" / "log.clf", "--threads", "-1", "--out", tmp_path / "R2")
    assert r.returncode == 2 and "threads" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "R2").exists()


def test_a_finished_submap_packs_small_and_unpacks_to_its_fields():
    from evoslam.config import SubmapConfig
    from evoslam.online.store import Packed, SubmapStore
    from evoslam.online.submap import Submap

    rng = np.random.default_rng(3)
    sm = Submap.start(0, np.zeros(3), SubmapConfig(size=20.0, resolution=0.05, field_sigma=0.1))
    a = np.linspace(-np.pi / 2, np.pi / 2, 181)
    for k in range(6):
        r = 3.0 + 0.02 * rng.standard_normal(181)
        ends = np.stack([r * np.cos(a), r * np.sin(a)], -1)
        sm.insert(k, np.array([0.1 * k, 0.0, 0.0]), ends, np.ones(181, dtype=bool))
    sm.finish(0.3)
    p = Packed.of(sm)
    full = sm.fine.values.nbytes + sm.coarse.values.nbytes + sm.free.nbytes + sm.known.nbytes
    assert p.nbytes < 0.3 * full
    back = p.unpack()
    for mine, theirs, step in (
        (back.fine, sm.fine, p.fine_step),
        (back.coarse, sm.coarse, p.coarse_step),
    ):
        assert mine.values.dtype == np.float32 and mine.sigma == theirs.sigma
        assert np.abs(mine.values - theirs.values).max() <= 0.51 * step + 1e-7
        np.testing.assert_array_equal(mine.origin, theirs.origin)
    np.testing.assert_array_equal(back.free, sm.free)
    np.testing.assert_array_equal(back.known, sm.known)
    store = SubmapStore(cache=1)
    store.add(0, sm)
    store.add(1, sm)
    first = store[0]
    assert store[0] is first  # kept unpacked
    store[1]
    assert len(store.cache) == 1 and store[0] is not first  # evicted, unpacked anew


DEAD_BACK = """
import os, signal, sys, threading, time
import numpy as np
from evoslam import parallel
from evoslam.config import RunConfig, SubmapConfig
from evoslam.online import back as bk
from evoslam.online import forked
from evoslam.online.submap import Submap
sm = Submap.start(0, np.zeros(3), SubmapConfig(size=40.0, resolution=0.05, field_sigma=0.1))
a = np.linspace(-1.5, 1.5, 181)
sm.insert(0, np.zeros(3), np.stack([3 * np.cos(a), 3 * np.sin(a)], -1), np.ones(181, bool))
sm.finish(0.3)
when = sys.argv[1]
if when == "end":  # killed while the main process waits for the outcome
    bk.Back.end = lambda self: time.sleep(60)
try:
    with forked.GraphProcess(RunConfig()) as back:
        if when == "start":
            os.kill(back.proc.pid, signal.SIGKILL)
            back.proc.join()
        for k in range(20):  # a finished submap: sent at once, to a process that may be gone
            back.send(bk.Step(k, np.zeros(3), None, np.zeros((100, 2)), k == 0, [(0, sm)]))
        if when == "end":
            threading.Timer(1.0, os.kill, (back.proc.pid, signal.SIGKILL)).start()
        back.end()
except parallel.WorkerError as exc:
    print("raised:", exc)
"""


@needs_fork
@pytest.mark.parametrize("when", ["start", "end"])
def test_a_dead_graph_process_is_an_error_and_the_run_still_exits(tmp_path, when):
    script = tmp_path / "dead.py"
    script.write_text(DEAD_BACK)
    r = subprocess.run(
        [sys.executable, str(script), when],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    assert "raised: the graph process died" in r.stdout


@needs_fork
def test_an_error_in_the_graph_process_reaches_the_main_process(monkeypatch):
    from evoslam.config import RunConfig
    from evoslam.online import back, forked

    def fail(self, s):
        if s.k == 40:
            raise ValueError("bad step 40")

    monkeypatch.setattr(back.Back, "step", fail)  # the fork inherits it
    with (
        pytest.raises(parallel.WorkerError, match="ValueError: bad step 40"),
        forked.GraphProcess(RunConfig()) as b,
    ):
        for k in range(2000):
            b.send(back.Step(k, np.zeros(3), None, np.zeros((10, 2))))
        b.end()
    assert b.exitcode == 0  # it ended on its own


@needs_fork
def test_an_error_in_the_front_end_leaves_no_graph_process():
    from evoslam.config import RunConfig
    from evoslam.online import back, forked

    with pytest.raises(RuntimeError, match="front-end"), forked.GraphProcess(RunConfig()) as b:
        b.send(back.Step(0, np.zeros(3), None, np.zeros((10, 2))))
        raise RuntimeError("front-end")
    assert b.exitcode == 0  # it read the end and left


@needs_fork
def test_a_submap_released_right_after_it_is_sent_reaches_the_graph_process_whole(monkeypatch):
    """The batches are written by a thread while the front-end goes on, and the front-end
    drops a sent submap's fields at once: what the graph process reads is the submap as it
    was sent, in the order sent."""
    from evoslam.config import RunConfig, SubmapConfig
    from evoslam.online import back, forked
    from evoslam.online.submap import Submap

    def record(self, s):
        self.stats.setdefault("order", 0)
        assert s.k == self.stats["order"]  # in order
        self.stats["order"] += 1
        for _, sm in s.finished:
            self.stats["cells"] = int(sm.fine.values.size)

    def end(self):
        return back.Outcome(np.zeros((0, 3)), 0.0, self.stats, 0.0, 0.0, None)

    monkeypatch.setattr(back.Back, "step", record)  # the fork inherits them
    monkeypatch.setattr(back.Back, "end", end)
    sm = Submap.start(0, np.zeros(3), SubmapConfig(size=40.0, resolution=0.05, field_sigma=0.1))
    a = np.linspace(-1.5, 1.5, 181)
    sm.insert(0, np.zeros(3), np.stack([3 * np.cos(a), 3 * np.sin(a)], -1), np.ones(181, bool))
    sm.finish(0.3)
    cells = sm.fine.values.size
    with forked.GraphProcess(RunConfig()) as b:
        for k in range(300):
            b.send(
                back.Step(
                    k, np.zeros(3), None, np.zeros((10, 2)), False, [] if k != 5 else [(0, sm)]
                )
            )
            if k == 5:
                sm.release()
        out = b.end()
    assert sm.fine.values.size == 0 and out.stats["cells"] == cells > 0
    assert out.stats["order"] == 300


SEND_FAILS = """
import errno, sys
import numpy as np
from multiprocessing import connection
from evoslam.config import RunConfig
from evoslam.online import back as bk
from evoslam.online import forked
calls = [0]
real = connection.Connection._send_bytes
def flaky(self, buf):
    calls[0] += 1
    if calls[0] == 3:
        raise {exc}
    return real(self, buf)
connection.Connection._send_bytes = flaky  # the fork writes nothing: only here
bk.Back.step = lambda self, s: None  # a graph side that takes any step (the fork's too)
bk.Back.end = lambda self: bk.Outcome(np.zeros((0, 3)), 0.0, dict(), 0.0, 0.0, None)
try:
    with forked.GraphProcess(RunConfig()) as b:
        for k in range({n}):
            b.send(bk.Step(k, np.zeros(3), None, np.zeros((10, 2))))
        b.end()
    print("no error")
except BaseException as e:
    print("raised:", type(e).__name__)
"""


@needs_fork
@pytest.mark.parametrize(
    "exc, n, name",
    [
        ("OSError(errno.ENOBUFS, 'no buffer space')", 200, "OSError"),
        ("MemoryError()", 200, "MemoryError"),  # fewer batches than the queue holds ...
        ("MemoryError()", 3000, "MemoryError"),  # ... and more
    ],
)
def test_an_error_of_the_sending_thread_reaches_the_front_end(tmp_path, exc, n, name):
    """A write that fails other than by the graph side's end is the run's error: not a
    hang waiting for the graph side, not a run on the steps that got through."""
    script = tmp_path / "send.py"
    script.write_text(SEND_FAILS.format(exc=exc, n=n))
    r = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=120, check=False
    )
    assert r.returncode == 0, r.stderr
    assert f"raised: {name}" in r.stdout


def _plain_glibc() -> bool:
    import platform

    from evoslam import limits

    return limits._TRIM is not None and platform.libc_ver()[0] == "glibc"


@pytest.mark.skipif(not _plain_glibc(), reason="glibc's malloc_trim")
def test_freed_heap_is_handed_back_between_phases():
    """What a phase freed below the heap's top stays resident until ``give_back``: in a
    child process (a clean heap, glibc's own allocator at its defaults), 150 MB of 100 kB
    blocks under one block that pins the heap's top are freed, then given back."""
    script = (
        "import psutil\n"
        "from evoslam.limits import give_back\n"
        "rss = lambda: psutil.Process().memory_info().rss / 2**20\n"
        "blocks = [bytearray(100_000) for _ in range(1500)]\n"
        "pin = bytearray(100_000)\n"
        "del blocks\n"
        "held = rss()\n"
        "give_back()\n"
        "print(held - rss())\n"
    )
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith("MALLOC_") and k not in ("GLIBC_TUNABLES", "LD_PRELOAD")
    }
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True, env=env
    )
    assert float(out.stdout) > 100  # MB handed back of the 150 freed
