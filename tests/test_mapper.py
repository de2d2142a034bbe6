"""The live mapper (evoslam.Mapper): scans fed one at a time give slam()'s poses bit for bit;
its incremental input checks are check_input's; map() during a run; the real-time replay
(evoslam run --realtime); the ROS message adapters; bad input, one clear error each."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from functools import cache
from types import SimpleNamespace

import numpy as np
import pytest

import evoslam
from evoslam import geometry, parallel
from evoslam.config import RunConfig
from evoslam.errors import ConfigError, InputError
from evoslam.grid.occupancy import OccupancyGrid
from evoslam.io.ros_msgs import laser_of, odometry_of, scan_of
from evoslam.log import Log
from evoslam.online.mapper import Laser, OnlineMapper
from evoslam.online.motion import check_input, motion_filter
from evoslam.sim import SimConfig, load_world, simulate


@cache
def room_log(interlace: int = 1) -> Log:
    cfg = SimConfig(interlace=interlace) if interlace > 1 else None
    return simulate(load_world("room"), cfg, 1).log


def feed(mapper: evoslam.Mapper, log: Log) -> list[np.ndarray]:
    """Every scan of ``log`` through ``mapper.add``, as a robot would send them."""
    out = []
    for i in range(len(log)):
        a = log.scan_angles(i) if log.per_scan_geometry else None
        if a is not None:
            keep = ~np.isnan(a)
            out.append(mapper.add(log.times[i], log.ranges[i][keep], log.odom[i], a[keep]))
        else:
            out.append(mapper.add(log.times[i], log.ranges[i], log.odom[i]))
    return out


@pytest.mark.parametrize("interlace", [1, 4], ids=["shared beams", "interlaced"])
def test_scans_fed_one_by_one_give_slams_poses_bit_for_bit(interlace):
    log = room_log(interlace)
    settings = {"seed": 3, "online": {"loop": {"every": 2}}}
    batch = evoslam.slam(log, settings)
    with evoslam.Mapper(settings, laser=Laser.of(log)) as mapper:
        live = feed(mapper, log)
        traj = mapper.trajectory()
        result = mapper.finish()
    assert np.array_equal(result.poses, batch.poses)  # the same bits, not merely close
    assert result.metrics.online.counts == batch.metrics.online.counts
    assert traj.shape == (len(log), 3) and np.array_equal(traj, np.array(live))
    # the live poses are the front-end's: close to the final ones, not equal to them
    assert np.percentile(np.hypot(*(traj[:, :2] - result.poses[:, :2]).T), 90) < 0.3


def test_incremental_input_checks_are_check_inputs_on_bad_odometry_and_stamps():
    rng = np.random.default_rng(5)
    n = 400
    steps = np.column_stack([rng.uniform(0, 0.3, n), rng.normal(0, 0.02, n), rng.normal(0, 0.1, n)])
    odom = geometry.integrate(np.array([3.0, -2.0, 3.0]), steps[1:])
    odom[[0, 1, 50, 51, 200]] = np.nan  # no odometry at the start and twice later
    odom[120:] += [9.0, 0.0, 0.0]  # a jump
    odom[300, 2] += 40.0  # an unwrapped heading
    times = np.cumsum(rng.uniform(0.05, 0.3, n))
    times[[80, 81, 250]] -= 5.0  # stamps going backwards
    ranges = rng.uniform(0.5, 8.0, (n, 90))
    ranges[[10, 60]] = np.nan  # scans with no valid reading
    log = Log(times, ranges, np.linspace(-1.5, 1.5, 90), odom, 30.0)
    oc = RunConfig().online
    m = OnlineMapper(RunConfig(method="odometry"), Laser.of(log))
    usable, seen = [], []
    for i in range(n):
        ok, o = m._check(log, i)
        usable.append(ok)
        seen.append(o)
    chk = check_input(log, oc)
    assert np.array_equal(np.array(usable), chk.usable)
    assert np.array_equal(np.array(seen)[chk.usable], chk.odom[chk.usable])  # bit for bit
    assert m.counts == chk.counts and chk.counts["odometry_jumps"] >= 1
    feed_all = OnlineMapper(RunConfig(method="odometry"), Laser.of(log))
    for i in range(n):
        feed_all.add(log, i)
    assert feed_all.index == motion_filter(chk.odom, log.times, chk.usable, oc).tolist()
    feed_all.close()
    one = log.subset(np.array([300]))  # a log of one scan, its heading unwrapped
    m1 = OnlineMapper(RunConfig(method="odometry"), Laser.of(one))
    assert np.array_equal(m1._check(one, 0)[1], check_input(one, oc).odom[0])


def test_the_map_during_a_run_is_the_scans_so_far_drawn_only_where_they_changed(monkeypatch):
    from evoslam.online import mapper as live

    monkeypatch.setattr(live, "MAP_PAD", 0.5)  # the grid grows many times in the room
    log = room_log()
    with evoslam.Mapper({"seed": 1}, laser=Laser.of(log)) as mapper:
        assert mapper.map() is None  # nothing processed yet
        for i in range(len(log)):
            mapper.add(log.times[i], log.ranges[i], log.odom[i])
            if i % 40 == 39:
                mapper.map()
        image = mapper.map()
        m = mapper._m
        cfg = mapper.config.grid
        # the same scans at the same poses cast at once into a fresh grid
        fresh = OccupancyGrid(
            np.zeros_like(m.live.hits), np.zeros_like(m.live.misses), cfg.resolution, m.live.origin
        )
        for F, ends, hit in zip(m.front, m.ends_hist, m.hit_hist, strict=True):
            e, h = ends[:: cfg.beam_stride], hit[:: cfg.beam_stride]
            sensor = geometry.transform_points(F, m.laser.pose[None, :2])
            fresh.add(sensor, geometry.transform_points(F, e)[None], h[None])
        assert np.array_equal(fresh.hits, m.live.hits) and np.array_equal(
            fresh.misses, m.live.misses
        )
        whole = fresh.to_image(cfg)
        a, b, c, d = m.known_box
        assert np.array_equal(image.data, whole.data[a:b, c:d])  # drawn in parts = drawn at once
        assert np.allclose(image.origin, fresh.origin + np.array([c, a]) * cfg.resolution)
        known = (fresh.hits + fresh.misses) > 0
        assert known[a:b, c:d].sum() == known.sum()  # the crop holds everything seen
        assert m.grown > 3
        mapper.finish()


def test_a_replay_at_the_logs_pace_reports_latencies_and_equals_the_batch_run(cli, tmp_path):
    log = room_log()
    res = evoslam.replay(log, {"seed": 2}, rate=40.0)
    rt = res.metrics.realtime
    assert rt is not None and rt.scans == len(log) and rt.rate == 40.0
    assert 0 < rt.p50_ms <= rt.p99_ms <= rt.max_ms and rt.add_p50_ms <= rt.p50_ms + 1e-9
    wall = res.metrics.wall_s
    assert wall >= log.duration / 40.0  # paced, not as fast as it can
    if rt.skipped == 0:  # nothing dropped: the batch run's poses
        assert np.array_equal(res.poses, evoslam.slam(log, {"seed": 2}).poses)
    folder = tmp_path / "log"
    folder.mkdir()
    from evoslam.io.carmen_writer import write_carmen

    write_carmen(folder / "log.clf", log)
    r = cli("run", folder / "log.clf", "--realtime", "40", "--out", tmp_path / "out")
    assert r.returncode == 0, r.stderr
    saved = json.loads((tmp_path / "out" / "metrics.json").read_text())["realtime"]
    assert saved["scans"] == len(log) and "p99_ms" in saved and "skipped" in saved
    assert "latency at 40×" in r.stdout
    r = cli("run", folder / "log.clf", "--realtime", "40", "--pipeline", "path")
    assert r.returncode == 2 and "--realtime" in r.stderr and "Traceback" not in r.stderr


TWO_CORES = """
import os, signal, sys, threading
import numpy as np
import evoslam
from evoslam import parallel
from evoslam.errors import ConfigError
from evoslam.online.forked import GraphProcess
from evoslam.online.mapper import Laser
from evoslam.sim import load_world, simulate
log = simulate(load_world("room"), None, 1).log
settings = {"seed": 3, "online": {"loop": {"every": 2}}}
one = evoslam.slam(log, {**settings, "threads": 1}).poses  # no process, no thread beside
with evoslam.Mapper({**settings, "threads": 2}, laser=Laser.of(log)) as mapper:
    assert isinstance(mapper._m.back, GraphProcess)
    for i in range(len(log)):
        mapper.add(log.times[i], log.ranges[i], log.odom[i])
    assert mapper._m.worker is not None  # the inserts ran on their thread
    two = mapper.finish().poses
print("same bits:", np.array_equal(one, two))
with evoslam.Mapper({**settings, "threads": 2}, laser=Laser.of(log)) as mapper:
    back = mapper._m.back
    for i in range(40):
        mapper.add(log.times[i], log.ranges[i], log.odom[i])
    os.kill(back.proc.pid, signal.SIGKILL)
    back.proc.join()
    try:
        for i in range(40, len(log)):
            mapper.add(log.times[i], log.ranges[i], log.odom[i])
    except parallel.WorkerError as exc:
        print("raised at scan", i, "of", len(log), ":", exc)
    try:
        mapper.map()
    except parallel.WorkerError as exc:
        print("map:", exc)
    try:
        mapper.add(log.times[-1], log.ranges[-1], log.odom[-1])
    except ConfigError as exc:
        print("then:", exc)
threads = [t.name for t in threading.enumerate() if t.name.startswith("evoslam")]
print("left:", mapper._m.worker, mapper._m.back, back.exitcode, threads)  # joined: its code
"""


@pytest.mark.skipif(not parallel.can_fork(), reason="no fork on this platform")
def test_on_two_cores_the_inserts_thread_gives_the_same_bits_and_passes_on_failures(tmp_path):
    """With a core beside it, a processed scan's inserts and its step to the graph process
    run on a thread once its pose is out (the suite's runs have one core each, so this runs
    in a process of its own with two): the poses are one core's bit for bit, and what fails
    on that thread (here the graph process, killed mid-run) is raised by a later add, after
    which the Mapper takes no more scans and leaves neither thread nor process behind."""
    script = tmp_path / "two_cores.py"
    script.write_text(TWO_CORES)
    env = {**os.environ, "NUMBA_NUM_THREADS": "2"}
    r = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=300
    )
    assert r.returncode == 0, r.stderr
    out = r.stdout.splitlines()
    assert out[0] == "same bits: True"
    raised = re.fullmatch(r"raised at scan (\d+) of (\d+) : the graph process died", out[1])
    assert raised and int(raised[1]) < int(raised[2]) - 1  # by an add, not left to finish
    assert out[2] == "map: the graph process died"  # the same error again, not a new one
    assert out[3].startswith("then: ") and "stopped at an error" in out[3]
    assert out[4] == f"left: None None {-signal.SIGKILL} []"


def test_bad_scans_and_settings_are_refused_with_what_was_expected():
    laser = Laser(np.linspace(-1.5, 1.5, 90), 30.0, np.zeros(3))
    with pytest.raises(ConfigError, match="laser="):
        evoslam.Mapper({"seed": 1})
    with pytest.raises(ConfigError, match="path pipeline"):
        evoslam.Mapper({"pipeline": "path", "method": "ga"}, laser=laser)
    with pytest.raises(ConfigError, match="faults"):
        evoslam.Mapper({"faults": {"dropout": 0.1}}, laser=laser)
    with pytest.raises(ConfigError, match="max_range"):
        evoslam.Mapper(None, laser=Laser(laser.angles, -1.0, np.zeros(3)))
    with pytest.raises(ConfigError, match=r"laser\.angles"):
        evoslam.Mapper(None, laser=Laser(np.array([0.0, np.nan, 1.0]), 30.0, np.zeros(3)))
    with evoslam.Mapper({"method": "odometry"}, laser=laser, name="robot") as m:
        good = np.full(90, 4.0)
        with pytest.raises(InputError, match=r"robot, scan 0: 89 ranges .* expected one per beam"):
            m.add(0.0, good[:-1], [0, 0, 0])
        with pytest.raises(InputError, match=r"range -1\.0 at beam 3"):
            m.add(0.0, np.where(np.arange(90) == 3, -1.0, 4.0), [0, 0, 0])
        with pytest.raises(InputError, match="stamp is nan"):
            m.add(float("nan"), good, [0, 0, 0])
        with pytest.raises(InputError, match="odometry of shape"):
            m.add(0.0, good, [0, 0])
        m.add(0.0, np.where(np.arange(90) == 5, np.inf, 4.0), [0, 0, 0])  # inf: no return
        m.add(0.1, good, [0.3, 0, 0])
        res = m.finish()
        assert res.poses.shape == (2, 3) and res.log.ranges[0, 5] == 30.0
        with pytest.raises(ConfigError, match="finished"):
            m.add(0.2, good, [0.6, 0, 0])


def test_ros_messages_become_mapper_arguments():
    def msg(ranges, **kw):
        fields = dict(angle_min=-1.0, angle_max=1.0, angle_increment=0.5, range_min=0.1)
        fields.update({"range_max": 20.0, **kw})
        header = SimpleNamespace(stamp=SimpleNamespace(sec=12, nanosec=500_000_000))
        return SimpleNamespace(ranges=ranges, header=header, **fields)

    scan = msg([1.0, float("inf"), float("nan"), 0.05, 3.0])
    laser = laser_of(scan, pose=(0.2, 0.0, 0.0))
    assert np.allclose(laser.angles, [-1.0, -0.5, 0.0, 0.5, 1.0]) and laser.max_range == 20.0
    stamp, r = scan_of(scan, laser)
    assert stamp == 12.5 and r.tolist() == [1.0, 20.0, 20.0, 20.0, 3.0]
    with pytest.raises(InputError, match="range_max is -1"):
        scan_of(msg([1.0], range_max=-1.0))
    with pytest.raises(InputError, match="expected the laser's 5"):
        scan_of(msg([1.0, 2.0]), laser)
    q = SimpleNamespace(x=0.0, y=0.0, z=np.sin(0.25), w=np.cos(0.25))
    odo = SimpleNamespace(
        header=SimpleNamespace(stamp=SimpleNamespace(sec=3, nsec=250_000_000)),  # ROS 1
        pose=SimpleNamespace(
            pose=SimpleNamespace(position=SimpleNamespace(x=1, y=2), orientation=q)
        ),
    )
    t, pose = odometry_of(odo)
    assert t == 3.25 and np.allclose(pose, [1.0, 2.0, 0.5])
    odo.pose.pose.orientation = SimpleNamespace(x=0.0, y=0.0, z=0.0, w=0.0)
    with pytest.raises(InputError, match="unit length"):
        odometry_of(odo)
    with evoslam.Mapper({"method": "odometry"}, laser=laser) as m:
        assert np.allclose(m.add(stamp, r, pose), pose)


def _live_view_client():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "live_view.py"
    spec = importlib.util.spec_from_file_location("live_view", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_live_view_streams_every_channel_to_a_websocket_client(tmp_path):
    pytest.importorskip("foxglove")
    lv = _live_view_client()
    log = room_log()
    topics, client, res = lv.watch(log, {"seed": 2}, None, every=0.2)  # nothing dropped
    assert set(topics) == {"/scan", "/tf", "/loop_closures", "/trajectory", "/map"}
    for topic, messages in topics.items():
        times = [t for t, _ in messages]
        assert len(times) >= 2, topic
        assert times == sorted(times) and times[-1] > times[0], topic  # as the run goes
    assert len(topics["/scan"]) == len(log)  # every scan the mapper took
    assert len(topics["/loop_closures"]) == res.metrics.online.counts["loops_accepted"]
    data, cell, origin = lv.grid_image(client.decode("/map", topics["/map"][-1][1]))
    assert np.array_equal(data, res.map.data) and cell == res.map.resolution  # the final map
    assert np.allclose(origin, res.map.origin)
    lv.draw(topics, client, tmp_path / "live.png")
    assert (tmp_path / "live.png").stat().st_size > 10_000


def test_the_live_flag_serves_and_refuses_what_it_cannot(cli, tmp_path):
    pytest.importorskip("foxglove")
    from evoslam.io.carmen_writer import write_carmen

    write_carmen(tmp_path / "log.clf", room_log())
    r = cli("run", tmp_path / "log.clf", "--live", "0", "--out", tmp_path / "out")
    assert r.returncode == 0, r.stderr
    assert "live view: ws://127.0.0.1:" in r.stderr
    assert (tmp_path / "out" / "trajectory.tum").exists()
    for bad, said in (
        (["--live", "70000"], "expected a port"),
        (["--live", "0", "--pipeline", "path"], "--live"),
    ):
        r = cli("run", tmp_path / "log.clf", *bad, "--out", tmp_path / "bad")
        assert r.returncode == 2 and said in r.stderr and "Traceback" not in r.stderr
        assert not (tmp_path / "bad").exists()
