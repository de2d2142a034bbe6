"""``evoslam run --record run.mcap``: the run as MCAP with Foxglove's schemas, read back with
the mcap reader and its protobuf decoder."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from evoslam.io import read_log
from evoslam.io.mapfile import read_map
from evoslam.io.trajectory import read_tum

SCHEMAS = {
    "/scan": "foxglove.LaserScan",
    "/tf": "foxglove.FrameTransform",
    "/loop_closures": "foxglove.SceneUpdate",
    "/trajectory": "foxglove.PosesInFrame",
    "/odometry": "foxglove.PosesInFrame",
    "/map": "foxglove.Grid",
}


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    from evoslam.simulate import write_simulation

    folder = tmp_path_factory.mktemp("room")
    write_simulation(folder, "room", 1, None)
    return folder / "log.clf"


def test_a_recorded_run_holds_every_scan_where_the_run_put_it(cli, room, tmp_path):
    mcap = tmp_path / "run.mcap"
    r = cli("run", room, "--out", tmp_path / "R", "--record", mcap)
    assert r.returncode == 0, r.stderr
    log = read_log(room)
    est = read_tum(tmp_path / "R" / "trajectory.tum")
    metrics = json.loads((tmp_path / "R" / "metrics.json").read_text())
    with mcap.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        schema = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert schema == SCHEMAS
        counts = {
            summary.channels[k].topic: v
            for k, v in summary.statistics.channel_message_counts.items()
        }
        n = len(log)
        assert counts["/scan"] == counts["/tf"] == n
        assert counts["/loop_closures"] == metrics["loops_accepted"] > 0
        assert counts["/trajectory"] == counts["/odometry"] == counts["/map"] == 1
        scan_t, tf, first_scan, grid = [], [], None, None
        topics = ["/scan", "/tf", "/map"]
        for _, channel, message, msg in reader.iter_decoded_messages(topics=topics):
            if channel.topic == "/scan":
                scan_t.append(message.log_time)
                first_scan = first_scan or msg
            elif channel.topic == "/tf":
                q = msg.rotation
                yaw = 2 * np.arctan2(q.z, q.w)
                tf.append((msg.translation.x, msg.translation.y, yaw))
            else:
                grid = msg
    # one scan per log scan, at the log's own times, with its readings and beam angles, from
    # the laser's mount on the robot
    np.testing.assert_array_equal(scan_t, np.round(log.times * 1e9).astype(np.int64))
    assert len(first_scan.ranges) == log.n_beams
    np.testing.assert_allclose(first_scan.ranges, log.ranges[0], rtol=1e-6)
    assert first_scan.start_angle == pytest.approx(log.angles[0])
    assert first_scan.end_angle == pytest.approx(log.angles[-1])
    q = first_scan.pose.orientation
    mount = (first_scan.pose.position.x, first_scan.pose.position.y, 2 * np.arctan2(q.z, q.w))
    np.testing.assert_allclose(mount, log.laser_pose, atol=1e-9)
    # ... in the frame of the estimated pose of that scan (trajectory.tum's), heading too
    tf = np.array(tf)
    np.testing.assert_allclose(tf[:, :2], est.poses[:, :2], atol=1e-4)
    turn = np.angle(np.exp(1j * (tf[:, 2] - est.poses[:, 2])))
    np.testing.assert_allclose(turn, 0.0, atol=1e-4)
    # the map as map.pgm holds it: rows from the bottom up, from the map's origin
    image = read_map(tmp_path / "R" / "map.yaml")
    assert (grid.column_count, grid.cell_size.x) == (image.data.shape[1], image.resolution)
    assert (grid.pose.position.x, grid.pose.position.y) == pytest.approx(tuple(image.origin))
    cells = np.frombuffer(grid.data, np.uint8).reshape(-1, grid.column_count)
    np.testing.assert_array_equal(cells, image.data)


@pytest.mark.parametrize("where", ["folder", "missing"])
def test_a_recording_that_cannot_be_written_is_refused_before_the_run(cli, room, tmp_path, where):
    target = tmp_path if where == "folder" else tmp_path / "no" / "run.mcap"
    r = cli("run", room, "--out", tmp_path / "R", "--record", target)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "error:" in r.stderr and str(target) in r.stderr
    assert not (tmp_path / "R").exists()


def test_a_recording_never_overwrites_an_input(cli, room, tmp_path):
    import shutil

    log = tmp_path / "log.clf"
    shutil.copy(room, log)
    before = log.read_bytes()
    r = cli("run", log, "--out", tmp_path / "R", "--record", log)
    assert r.returncode == 2 and "is an input of this run" in r.stderr
    assert log.read_bytes() == before
