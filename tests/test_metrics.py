"""Relations metric, ATE/RPE and map quality."""

from __future__ import annotations

import numpy as np
import pytest

from evoslam import geometry as g
from evoslam.errors import EvoslamError, InputError
from evoslam.io.carmen import read_carmen
from evoslam.io.mapfile import FREE, OCCUPIED, MapImage
from evoslam.log import OdometryStream
from evoslam.metrics import (
    Relations,
    map_quality,
    read_relations,
    relations_error,
    trajectory_error,
)


def test_relations_zero_for_truth_and_known_offset():
    t = np.arange(10.0)
    poses = np.stack([t, np.zeros(10), np.zeros(10)], -1)
    rel = Relations(t[:-1], t[1:], np.tile([1.0, 0.0, 0.0], (9, 1)))
    m = relations_error(t, poses, rel)
    assert m["trans_mean"] == pytest.approx(0) and m["n"] == 9
    rel2 = Relations(t[:-1], t[1:], np.tile([1.0, 0.3, 0.1], (9, 1)))
    m2 = relations_error(t, poses, rel2)
    assert m2["trans_mean"] == pytest.approx(0.3)
    assert m2["rot_mean"] == pytest.approx(np.degrees(0.1))


def test_relations_carry_with_odometry():
    # estimates only at t = 0 and 10; odometry says the robot moved 1 m/s along x
    est_t = np.array([0.0, 10.0])
    est = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    odo_t = np.arange(0.0, 10.01, 0.5)
    odo = OdometryStream(odo_t, np.stack([odo_t, 0 * odo_t, 0 * odo_t], -1))
    rel = Relations(np.array([0.0]), np.array([4.0]), np.array([[4.0, 0.0, 0.0]]))
    # without odometry the nearest estimate is 4 s from the relation's end: not scored
    with pytest.raises(EvoslamError, match="1 of 1 relations"):
        relations_error(est_t, est, rel)
    assert relations_error(est_t, est, rel, odo)["trans_mean"] == pytest.approx(0.0)
    near = Relations(np.array([0.0]), np.array([1.0]), np.array([[4.0, 0.0, 0.0]]))
    assert relations_error(est_t, est, near)["trans_mean"] == pytest.approx(4.0)  # 1 s: paired


def test_relations_file_errors(tmp_path):
    p = tmp_path / "r.relations"
    p.write_text("# c\n1 2 0 0 0 0 0 0\n1 2 x 0 0 0 0 0\n")
    with pytest.raises(InputError, match=r"r.relations:3:"):
        read_relations(p)


@pytest.mark.parametrize(
    "name, mean, std",
    [("intel", 7.378, 14.347), ("aces", 0.549, 2.682), ("mit-csail", 1.681, 5.294)],
)
def test_raw_odometry_figures_of_datasets_readme(datasets, name, mean, std):
    log = read_carmen(datasets / f"{name}.clf.gz")
    m = relations_error(log.times, log.odom, read_relations(datasets / f"{name}.relations"))
    assert round(m["trans_mean"], 3) == mean and round(m["trans_std"], 3) == std


def test_ate_invariant_to_frame_and_detects_error():
    rng = np.random.default_rng(3)
    t = np.arange(200) * 0.1
    truth = g.integrate(np.zeros(3), np.tile([0.1, 0.0, 0.02], (199, 1)))
    moved = g.compose(np.array([5.0, -3.0, 1.0]), truth)
    m, align = trajectory_error(t, moved, t, truth)
    assert m["ate_rmse"] < 1e-9 and m["rpe_trans_mean"] < 1e-9
    np.testing.assert_allclose(g.compose(align, moved)[:, :2], truth[:, :2], atol=1e-9)
    noisy = truth + np.c_[rng.normal(0, 0.1, (200, 2)), np.zeros(200)]
    assert trajectory_error(t, noisy, t, truth)[0]["ate_rmse"] == pytest.approx(0.14, rel=0.2)


def test_map_quality():
    data = np.full((40, 40), FREE, np.uint8)
    data[10, 5:35] = OCCUPIED
    truth = MapImage(data, 0.1, np.zeros(2))
    assert map_quality(truth, truth)["map_iou"] == pytest.approx(1.0)
    shifted = MapImage(np.roll(data, 8, axis=0), 0.1, np.zeros(2))
    assert map_quality(shifted, truth)["map_iou"] == pytest.approx(0.0)
    # carrying the shifted map back by the alignment restores it
    back = map_quality(shifted, truth, np.array([0.0, -0.8, 0.0]))
    assert back["map_iou"] == pytest.approx(1.0)
