"""ROS 1 / ROS 2 bag reading and writing (evoslam.io.rosbag), on bags written at test time."""

from __future__ import annotations

import builtins
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from evoslam import geometry
from evoslam.errors import InputError
from evoslam.io.rosbag import LASERSCAN, read_bag
from evoslam.io.rosbag_writer import write_bag
from evoslam.log import Log, OdometryStream

N, B, MAX_RANGE = 50, 90, 30.0


def make_log(odom_start: int = 0) -> Log:
    """50 scans x 90 beams at 10 Hz, epoch times; odometry at 20 Hz, heading crossing ±pi."""
    rng = np.random.default_rng(1)
    times = 1.7e9 + 0.0123457 + 0.1 * np.arange(N)
    ot = 1.7e9 - 0.05 + 0.05 * np.arange(2 * N + 4)
    s = ot - ot[0]
    poses = np.stack([555.0 + s, 0.5 * np.sin(s), geometry.wrap(3.0 + 0.5 * s)], axis=1)
    stream = OdometryStream(ot[odom_start:], poses[odom_start:])
    ranges = rng.uniform(0.5, 10.0, (N, B))
    ranges[:, ::7] = MAX_RANGE  # no returns
    return Log(
        times=times,
        ranges=ranges,
        angles=np.linspace(-np.pi / 2, np.pi / 2, B),
        odom=stream.interpolate(times),
        max_range=MAX_RANGE,
        laser_pose=np.array([0.1, -0.02, 0.05]),
        odometry=stream,
    )


@pytest.fixture(scope="module")
def log() -> Log:
    return make_log()


def bag_path(tmp_path: Path, version: int, name: str = "run") -> Path:
    return tmp_path / (f"{name}.bag" if version == 1 else name)


def check_same(got: Log, want: Log) -> None:
    assert len(got) == len(want)
    assert got.n_beams == want.n_beams
    np.testing.assert_allclose(got.times, want.times, rtol=0, atol=1e-6)
    np.testing.assert_allclose(got.angles, want.angles, rtol=0, atol=1e-6)
    assert got.max_range == pytest.approx(want.max_range)
    np.testing.assert_allclose(got.ranges, want.ranges, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(got.odom[:, :2], want.odom[:, :2], rtol=0, atol=1e-6)
    np.testing.assert_allclose(geometry.wrap(got.odom[:, 2] - want.odom[:, 2]), 0, atol=1e-6)
    np.testing.assert_allclose(got.laser_pose, want.laser_pose, atol=1e-6)
    assert got.odometry is not None and want.odometry is not None
    assert len(got.odometry) == len(want.odometry)
    np.testing.assert_allclose(got.odometry.times, want.odometry.times, rtol=0, atol=1e-6)


@pytest.mark.parametrize("tf", [False, True], ids=["odom-topic", "tf"])
@pytest.mark.parametrize("version", [1, 2])
def test_round_trip(log: Log, tmp_path: Path, version: int, tf: bool) -> None:
    path = write_bag(log, bag_path(tmp_path, version), version=version, tf=tf)
    got = read_bag(path)
    check_same(got, log)
    assert got.source == str(path)
    assert got.fov == pytest.approx(np.pi, abs=1e-6)
    assert any(("/tf" if tf else "/odom") in n for n in got.notes)
    if tf:
        check_same(read_bag(path, odom_source="tf", odom_frame="odom", base_frame="base_link"), log)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary left


@pytest.mark.parametrize("version", [1, 2])
def test_a_log_that_states_no_maximum_range(log: Log, tmp_path: Path, version: int) -> None:
    # a CARMEN FLASER log may leave its no-return value unknown (inf); a LaserScan's
    # range_max must be finite, and a reading at it would read back as no return
    ranges = np.where(log.valid_mask(), log.ranges, np.inf)
    unstated = Log(
        times=log.times,
        ranges=ranges,
        angles=log.angles,
        odom=log.odom,
        max_range=np.inf,
        laser_pose=log.laser_pose,
        odometry=log.odometry,
    )
    got = read_bag(write_bag(unstated, bag_path(tmp_path, version), version=version))
    assert np.isfinite(got.max_range)
    np.testing.assert_array_equal(got.valid_mask(), unstated.valid_mask())
    ok = unstated.valid_mask()
    np.testing.assert_allclose(got.ranges[ok], unstated.ranges[ok], rtol=1e-6)


def test_ros2_paths_inside_the_directory(log: Log, tmp_path: Path) -> None:
    path = write_bag(log, tmp_path / "run2", version=2)
    db3 = next(path.glob("*.db3"))
    for p in (path / "metadata.yaml", db3):
        check_same(read_bag(p), log)


def test_overwrite_and_bad_targets(log: Log, tmp_path: Path) -> None:
    path = write_bag(log, tmp_path / "a.bag")
    write_bag(log, path)  # overwrites
    write_bag(log, tmp_path / "b", version=2)
    write_bag(log, tmp_path / "b", version=2)
    (tmp_path / "plain").mkdir()
    with pytest.raises(InputError, match="not overwriting"):
        write_bag(log, tmp_path / "plain", version=2)
    with pytest.raises(InputError, match=r"\.bag"):
        write_bag(log, tmp_path / "c", version=1)
    with pytest.raises(InputError, match="version"):
        write_bag(log, tmp_path / "d", version=3)


def test_odometry_clamped_outside_its_span(tmp_path: Path) -> None:
    log = make_log(odom_start=10)  # odometry starts after the first 5 scans
    got = read_bag(write_bag(log, tmp_path / "c.bag"))
    np.testing.assert_allclose(got.odom[:5], np.repeat(log.odometry.poses[:1], 5, 0), atol=1e-9)
    check_same(got, log)
    assert any("5 scans outside the odometry time span" in n for n in got.notes)


def rewrite(
    src: Path,
    dst: Path,
    copy_scan_as: str | None = None,
    drop: tuple[str, ...] = (),
    edit: Callable[[int, Any], None] | None = None,
) -> Path:
    """Copy a ROS 1 bag, duplicating /scan, dropping topics or editing scans on the way."""
    from rosbags.rosbag1 import Reader, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    with Reader(src) as reader, Writer(dst) as writer:
        conns = {
            c.id: writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest)
            for c in reader.connections
            if c.topic not in drop
        }
        extra = (
            writer.add_connection(copy_scan_as, LASERSCAN, typestore=store)
            if copy_scan_as
            else None
        )
        index = 0
        for conn, ns, raw in reader.messages():
            if conn.topic in drop:
                continue
            if conn.topic == "/scan" and edit is not None:
                msg = store.deserialize_ros1(raw, LASERSCAN)
                edit(index, msg)
                raw = store.serialize_ros1(msg, LASERSCAN)
                index += 1
            writer.write(conns[conn.id], ns, raw)
            if conn.topic == "/scan" and extra is not None:
                writer.write(extra, ns, raw)
    return dst


def test_scan_topic_choice(log: Log, tmp_path: Path) -> None:
    two = rewrite(
        write_bag(log, tmp_path / "one.bag"), tmp_path / "two.bag", copy_scan_as="/scan_rear"
    )
    with pytest.raises(InputError) as err:
        read_bag(two)
    msg = str(err.value)
    assert "/scan," in msg and "/scan_rear" in msg and "--scan-topic" in msg and str(two) in msg
    check_same(read_bag(two, scan_topic="/scan_rear"), log)
    check_same(read_bag(two, scan_topic="scan"), log)  # ROS 1 names without the leading slash
    with pytest.raises(InputError, match=r"'/front' is not in the bag.*/scan, /scan_rear"):
        read_bag(two, scan_topic="/front")
    with pytest.raises(InputError, match=r"'/odom' is nav_msgs/msg/Odometry"):
        read_bag(two, scan_topic="/odom")


def test_no_odometry(log: Log, tmp_path: Path) -> None:
    for version in (1, 2):
        path = write_bag(log, bag_path(tmp_path, version), version=version, odom_topic=None)
        with pytest.raises(InputError, match=r"no odometry.*/scan \(sensor_msgs/msg/LaserScan\)"):
            read_bag(path)
        with pytest.raises(InputError, match="no nav_msgs/msg/Odometry topic"):
            read_bag(path, odom_source="topic")
    tf = write_bag(log, tmp_path / "tf.bag", tf=True)
    with pytest.raises(InputError, match=r"no transform odom -> base_footprint.*odom->base_link"):
        read_bag(tf, base_frame="base_footprint")
    with pytest.raises(InputError, match="odom_source"):
        read_bag(tf, odom_source="wheels")


def test_scan_contents_checked(log: Log, tmp_path: Path) -> None:
    src = write_bag(log, tmp_path / "src.bag")

    def shorter(i: int, msg: Any) -> None:
        if i == 7:
            msg.ranges = msg.ranges[:-1]

    # a message with its own count makes a per-scan log: that scan's last beam is padding
    short = read_bag(rewrite(src, tmp_path / "short.bag", edit=shorter))
    assert short.per_scan_geometry and short.n_beams == B
    assert list(np.flatnonzero(short.beam_counts() != B)) == [7] and short.beam_counts()[7] == B - 1
    assert np.isnan(short.angles[7, -1]) and np.isnan(short.ranges[7, -1])
    np.testing.assert_allclose(short.angles[7, :-1], log.angles[:-1], rtol=0, atol=1e-6)
    assert any("89–90 beams" in n for n in short.notes)

    def invalid(i: int, msg: Any) -> None:
        msg.range_min = np.float32(0.3)
        msg.ranges = msg.ranges.copy()
        msg.ranges[:4] = [np.nan, -np.inf, 0.25, 31.0]

    got = read_bag(rewrite(src, tmp_path / "invalid.bag", edit=invalid))
    assert np.all(got.ranges[:, :4] == MAX_RANGE)
    assert not got.valid_mask()[:, :4].any()
    np.testing.assert_allclose(got.ranges[:, 4:], log.ranges[:, 4:], rtol=1e-6)


@pytest.mark.parametrize("version", [1, 2])
def test_per_message_geometry_round_trip(log: Log, tmp_path: Path, version: int) -> None:
    """Scans of their own start angle, resolution and count are written and read back so."""
    counts = [B, B - 3, B - 1, B]
    starts, steps = [-1.5, -1.4, -1.3, -1.5], [0.03, 0.03, 0.031, 0.03]
    rows = [starts[i % 4] + np.arange(counts[i % 4]) * steps[i % 4] for i in range(N)]
    angles = np.full((N, B), np.nan)
    ranges = log.ranges.copy()
    for i, a in enumerate(rows):
        angles[i, : len(a)] = a
        ranges[i, len(a) :] = np.nan
    per = Log(log.times, ranges, angles, log.odom, log.max_range, log.laser_pose, log.odometry)
    got = read_bag(write_bag(per, bag_path(tmp_path, version), version=version))
    assert got.per_scan_geometry
    np.testing.assert_array_equal(got.beam_counts(), per.beam_counts())
    np.testing.assert_allclose(got.angles, per.angles, rtol=0, atol=1e-6)  # NaN where padded
    np.testing.assert_allclose(got.ranges, per.ranges, rtol=1e-6, atol=1e-6)
    assert any("start angles" in n and "2 resolutions" in n for n in got.notes)


def test_missing_laser_mounting(log: Log, tmp_path: Path) -> None:
    path = rewrite(write_bag(log, tmp_path / "a.bag"), tmp_path / "b.bag", drop=("/tf_static",))
    got = read_bag(path)
    np.testing.assert_array_equal(got.laser_pose, np.zeros(3))
    assert any("laser pose zero" in n for n in got.notes)


@pytest.mark.parametrize("name", ["garbage.bag", "garbage.db3", "garbage.mcap", "garbage.txt"])
def test_garbage_is_an_input_error(tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    path.write_bytes(np.random.default_rng(0).bytes(5000))
    with pytest.raises(InputError) as err:
        read_bag(path)
    assert str(path) in str(err.value)


def test_damaged_bags_are_input_errors(log: Log, tmp_path: Path) -> None:
    ros1 = write_bag(log, tmp_path / "a.bag")
    cut = tmp_path / "cut.bag"
    cut.write_bytes(ros1.read_bytes()[:6000])
    ros2 = write_bag(log, tmp_path / "b", version=2)
    (ros2 / "metadata.yaml").write_text("rosbag2_bagfile_information: [\n")
    empty = tmp_path / "empty"
    empty.mkdir()
    for path in (cut, ros2, empty, tmp_path / "missing.bag"):
        with pytest.raises(InputError) as err:
            read_bag(path)
        assert str(path) in str(err.value)


def test_missing_rosbags_package(log: Log, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real_import = builtins.__import__

    def no_rosbags(name: str, *args: Any, **kwargs: Any) -> Any:
        if name == "rosbags" or name.startswith("rosbags."):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_rosbags)
    hint = r"needs the 'rosbags' package: pip install rosbags"
    with pytest.raises(InputError, match=hint) as err:
        read_bag(tmp_path / "x.bag")
    assert err.value.path == str(tmp_path / "x.bag")
    with pytest.raises(InputError, match="pip install rosbags"):
        write_bag(log, tmp_path / "y.bag")


def test_mcap_storage(log: Log, tmp_path: Path) -> None:
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer

    src = write_bag(log, tmp_path / "db3", version=2)
    dst = tmp_path / "mcap"
    with Reader(src) as reader, Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {
            c.id: w.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, rihs01=c.digest)
            for c in reader.connections
        }
        for conn, ns, raw in reader.messages():
            w.write(conns[conn.id], ns, raw)
    for path in (dst, next(dst.glob("*.mcap"))):
        check_same(read_bag(path), log)


def test_read_log_dispatches_bags(log: Log, tmp_path: Path) -> None:
    from evoslam.io import read_log

    for version in (1, 2):
        path = write_bag(log, bag_path(tmp_path, version), version=version)
        check_same(read_log(path, scan_topic="/scan", odom_source="auto"), log)
