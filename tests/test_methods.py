"""The registry of pipelines and methods (evoslam/config/methods.py): its declarations name
real settings, checks and runners, the command's help names every method, and a method
added as one entry runs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import evoslam
from evoslam.config import RunConfig, to_toml_dict
from evoslam.config.base import flatten
from evoslam.config.flags import RUN_FLAGS
from evoslam.config.methods import PIPELINES, method, reads, used_sections
from evoslam.errors import ConfigError


def _every_run() -> list[RunConfig]:
    """A run of every method on every pipeline, with each variant that changes its reads."""
    out = []
    for p, entry in PIPELINES.items():
        for m in entry.methods:
            for search in ("ga", "mean"):
                for mutation in ("gaussian", "hom"):
                    try:
                        out.append(
                            RunConfig(
                                pipeline=p,
                                method=m,
                                hom={"search": search},
                                lbgaom={"mutation": mutation},
                            )
                        )
                    except ValueError as e:  # "mean" is HOM's on the path pipeline only
                        assert search == "mean" and "hom.search = 'mean'" in str(e), e
                        assert (p, m) != ("path", "hom"), e
    return out


def test_every_declared_read_is_a_setting_or_a_section():
    cfg = RunConfig()
    sections = {k for k, v in to_toml_dict(cfg).items() if isinstance(v, dict)}
    settings = {f"{s}.{k.split('.')[0]}" for s in sections for k in flatten(to_toml_dict(cfg)[s])}
    runs = _every_run()
    methods = sum(len(e.methods) for e in PIPELINES.values())
    assert len(runs) == 2 * (methods + 1)  # each lbgaom.mutation; path HOM's search "mean"
    for run in runs:
        declared = method(run).reads(run)
        assert declared <= sections | settings, (run.pipeline, run.method, declared)
        assert used_sections(run) <= sections


def test_every_named_check_and_runner_exists():
    """The entries name their checks and runners (the settings sit below what runs them):
    each name is found, and each path optimiser is a function of (settings, search)."""
    import inspect

    from evoslam.config.methods import runner
    from evoslam.run.steps import CHECKS

    named = set()
    for entry in PIPELINES.values():
        assert len(inspect.signature(runner(entry.run)).parameters) == 4  # log, cfg, ...
        for m in entry.methods.values():
            named |= set(m.checks)
            if m.optimise is not None:
                assert list(inspect.signature(runner(m.optimise)).parameters)[:2] == ["cfg", "s"]
            assert (m.optimise is None) == (m.fitness is None or entry.name == "online")
    assert named == set(CHECKS)  # each check is some method's, and none is missing


def test_the_method_flag_names_every_method_of_every_pipeline():
    text = RUN_FLAGS["method"].help
    for entry in PIPELINES.values():
        for name in entry.methods:
            assert name in text, name
    for name, entry in PIPELINES.items():
        assert name in RUN_FLAGS["pipeline"].help
        assert RunConfig(pipeline=name).method == entry.default


def test_a_method_of_the_other_pipeline_or_none_is_refused_naming_what_runs():
    with pytest.raises(ValueError, match="pf' works on the path pipeline only; the online"):
        RunConfig(method="pf")
    with pytest.raises(
        ValueError, match="method 'annealing' is not one evoslam has; the path pipeline takes"
    ):
        RunConfig(pipeline="path", method="annealing")
    with pytest.raises(ConfigError, match="pipeline: no pipeline 'batch'"):
        evoslam.settings({"pipeline": "batch"})


def test_a_method_added_as_one_entry_runs_and_its_settings_are_checked(monkeypatch, tmp_path):
    """A new path optimiser is one registry entry: RunConfig takes its name, the not-used
    check follows its declared reads, and the run calls its optimiser (here RMHC's under
    another name: the same seed gives RMHC's path)."""
    from evoslam.simulate import write_simulation

    rmhc = PIPELINES["path"].methods["rmhc"]
    methods = {**PIPELINES["path"].methods, "climb": dataclasses.replace(rmhc, name="climb")}
    monkeypatch.setitem(PIPELINES, "path", dataclasses.replace(PIPELINES["path"], methods=methods))
    write_simulation(tmp_path, "room", 1, None)
    log = evoslam.load_log(tmp_path / "log.clf")
    budget = {"pipeline": "path", "budget": {"max_evaluations": 60}, "seed": 4}
    climb = evoslam.slam(log, {**budget, "method": "climb"})
    same = evoslam.slam(log, {**budget, "method": "rmhc"})
    assert climb.config.method == "climb" and climb.metrics.method == "climb"
    np.testing.assert_array_equal(climb.poses, same.poses)
    assert not np.array_equal(climb.poses, log.odom)  # it did search
    assert reads(climb.config, "rmhc.sigma") and not reads(climb.config, "ga.q")
    with pytest.raises(ConfigError, match=r"ga\.q: a setting that climb on the path pipeline"):
        evoslam.settings({**budget, "method": "climb", "ga": {"q": 5}})
