"""A run's results travel as typed objects (evoslam.outcome) and are written as the
metrics.json layout users and the experiment store read."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from evoslam.config import RunConfig
from evoslam.io.trajectory import Trajectory
from evoslam.outcome import OnlineRun, PathSearch, RunMetrics, TruthMetrics
from evoslam.run.steps import run
from evoslam.run.truth import Truth
from evoslam.run.write import write_results
from evoslam.sim import load_world, simulate

RUN_KEYS = {
    "method",
    "pipeline",
    "log",
    "scans",
    "beams",
    "poses",
    "log_duration_s",
    "estimate_s",
    "threads",
    "wall_s",
    "map_cells",
    "map_occupied_cells",
    "peak_memory_mb",
    "truth",
    "truth_odometry",
}
TRUTH_KEYS = {"ate_rmse", "ate_mean", "ate_max", "rpe_trans_mean", "rpe_rot_mean", "matched"}


@pytest.fixture(scope="module")
def room():
    sim = simulate(load_world("room"), None, 1)
    return sim.log, Truth(Trajectory(sim.log.times, sim.truth))


@pytest.mark.parametrize("pipeline", ["path", "online"])
def test_a_run_reports_typed_metrics_and_writes_them_as_metrics_json(room, tmp_path, pipeline):
    log, truth = room
    cfg = (
        RunConfig(pipeline="path", method="ga", ga={"generations": 3, "population": 8})
        if pipeline == "path"
        else RunConfig(method="hom", online={"loop": {"enabled": False}})
    )
    out = run(log, cfg, truth)
    m = out.metrics
    assert isinstance(m, RunMetrics) and m.scans == len(log) and m.poses == len(out.poses)
    assert isinstance(m.truth, TruthMetrics) and m.truth.trajectory is not None
    assert isinstance(m.truth_odometry, TruthMetrics)
    assert m.truth.ate_rmse < m.truth_odometry.ate_rmse  # a search that helped
    if pipeline == "path":
        assert isinstance(m.search, PathSearch) and m.online is None
        assert m.path.evaluations == 8 + 3 * 7 and m.path.layer == 2
        own = {"fitness", "fitness_odometry", "layer", "evaluations", "segments", "genes"}
    else:
        assert isinstance(m.search, OnlineRun) and m.path is None
        assert m.online.processed_scans > 0 and m.online.counts["loop_searches"] == 0
        own = {"processed_scans", "submaps", "loops_accepted", "front_ok", "online_s"}
    write_results(tmp_path, log, out, cfg, truth)
    d = json.loads((tmp_path / "metrics.json").read_text())
    assert RUN_KEYS | own <= set(d)  # the run's figures and its pipeline's, in one table
    assert set(d["truth"]) >= TRUTH_KEYS and d["truth"]["ate_rmse"] == m.truth.ate_rmse
    assert d == json.loads(json.dumps(m.to_dict()))


GOLDEN = json.loads((Path(__file__).parent / "data" / "metrics_keys.json").read_text())
CASES = {
    "path-ga": {"pipeline": "path", "method": "ga", "ga": {"generations": 3, "population": 8}},
    "path-lbgaom": {
        "pipeline": "path",
        "method": "lbgaom",
        "ga": {"generations": 3, "population": 8},
    },
    "path-odometry": {"pipeline": "path", "method": "odometry"},
    "online-hom": {"method": "hom"},
    "online-faults": {"method": "hom", "faults": {"dropout": 0.1, "false_loops": 0.5}},
}


@pytest.mark.parametrize("case", list(CASES))
def test_metrics_json_keeps_the_layout_its_readers_know(room, case):
    log, truth = room
    d = run(log, RunConfig.model_validate(CASES[case]), truth).metrics.to_dict()
    assert sorted(d) == GOLDEN[case]
    if f"{case}:faults" in GOLDEN:
        assert sorted(d["faults"]) == GOLDEN[f"{case}:faults"]
