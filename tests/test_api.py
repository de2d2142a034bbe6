"""The Python API (README, "Python API"): load a log, run SLAM with settings, read poses,
map and typed metrics, save the results folder; the same run as ``evoslam run``."""

from __future__ import annotations

import json

import numpy as np
import pytest

import evoslam
from evoslam.errors import ConfigError, InputError
from evoslam.outcome import OnlineRun, PathSearch


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    from evoslam.simulate import write_simulation

    folder = tmp_path_factory.mktemp("room")
    write_simulation(folder, "room", 1, None)
    return folder / "log.clf"


def test_the_readme_example_runs_and_saves_what_the_cli_writes(cli, room, tmp_path):
    log = evoslam.load_log(room)
    result = evoslam.slam(log, {"seed": 2, "online": {"loop": {"every": 2}}})
    assert result.poses.shape == (len(log), 3) and np.isfinite(result.poses).all()
    assert result.map.data.shape == tuple(result.metrics.map_cells)
    assert isinstance(result.metrics.search, OnlineRun)
    assert result.metrics.online.counts["loop_searches"] > 0
    with pytest.raises(InputError, match="is not an existing folder"):
        result.write(tmp_path / "missing")  # one clear error, nothing half-written
    assert not (tmp_path / "missing").exists()
    folder = result.save(tmp_path / "api")
    assert folder == tmp_path / "api"
    assert {"map.yaml", "map.pgm", "trajectory.tum", "metrics.json", "config.toml"} <= {
        p.name for p in folder.iterdir()
    }
    # the command line with the same settings writes the same trajectory
    settings = tmp_path / "s.toml"
    settings.write_text("seed = 2\n[online.loop]\nevery = 2\n")
    r = cli("run", room, "--config", settings, "--out", tmp_path / "cli")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "cli" / "trajectory.tum").read_text() == (
        folder / "trajectory.tum"
    ).read_text()


def test_a_log_given_by_path_is_measured_against_the_truth_beside_it(room, tmp_path):
    result = evoslam.slam(
        room, evoslam.RunConfig(pipeline="path", method="ga", ga={"generations": 2})
    )
    assert isinstance(result.metrics.search, PathSearch)
    assert result.metrics.truth is not None and result.metrics.truth.ate_rmse is not None
    assert len(result.history) == 3  # generation 0 and two more
    saved = json.loads((result.save(tmp_path / "R") / "metrics.json").read_text())
    assert saved["truth"]["ate_rmse"] == result.metrics.truth.ate_rmse
    with pytest.raises(ConfigError, match=r"online\.loop\.every"):
        evoslam.slam(room, {"online": {"loop": {"every": 0}}})  # checked before any work
    with pytest.raises(ConfigError, match="must be a RunConfig"):
        evoslam.settings(3)  # type: ignore[arg-type]


def test_the_api_refuses_what_the_command_refuses(room, tmp_path):
    import shutil

    here = tmp_path / "room"
    shutil.copytree(room.parent, here)
    log = evoslam.load_log(here / "log.clf")
    result = evoslam.slam(log, {"pipeline": "path", "method": "odometry"})
    with pytest.raises(InputError, match="holds an input"):
        result.save(here)  # would replace the folder the log is in
    assert (here / "log.clf").exists()
    unused = r"settings: ga\.generations: a setting that the online pipeline does not use"
    with pytest.raises(ConfigError, match=unused):
        evoslam.slam(log, {"ga": {"generations": 5}})  # evoslam run exits 2 on it too
    with pytest.raises(ConfigError, match="log must be a Log"):
        evoslam.slam(3)  # type: ignore[arg-type]
