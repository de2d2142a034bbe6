"""Interop checked, not claimed: evo (the standard trajectory tool) reads the results
folder's trajectory.tum and gets the ATE ``evoslam eval --truth`` reports."""

from __future__ import annotations

import json

import pytest
from evo.core import metrics, sync  # a test extra: make test installs it
from evo.tools import file_interface


@pytest.mark.parametrize("method", ["odometry", "hom"])
def test_evo_reads_the_trajectory_and_agrees_on_the_ate(cli, tmp_path, method):
    sim = tmp_path / "S"
    assert cli("simulate", "--world", "room", "--seed", "2", "--out", sim).returncode == 0
    out = tmp_path / "R"
    r = cli("run", sim / "log.clf", "--method", method, "--out", out)
    assert r.returncode == 0, r.stderr
    r = cli("eval", out, "--truth", sim / "truth.tum", "--json")
    assert r.returncode == 0, r.stderr
    ours = json.loads(r.stdout)
    ref = file_interface.read_tum_trajectory_file(str(sim / "truth.tum"))
    est = file_interface.read_tum_trajectory_file(str(out / "trajectory.tum"))
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.01)
    assert est.num_poses == ours["matched"]
    est.align(ref, correct_scale=False)  # SE(3) Umeyama: on a planar path, SE(2)'s
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    assert ape.get_statistic(metrics.StatisticsType.rmse) == pytest.approx(
        ours["ate_rmse"], rel=1e-9, abs=1e-12
    )
