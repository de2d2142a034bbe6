"""The settings' sections: the online pipeline's (motion, scan, submap, front, match, loop,
backend, final, smooth, search), the chromosome and the budget; and the settings of earlier
versions, which still load at their new places."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest
import tomli_w

from evoslam.config import RunConfig, load_config, to_toml_dict
from evoslam.config.base import flatten
from evoslam.config.legacy import RENAMED, migrate  # the migrations' own tables
from evoslam.config.schema import SCHEMA_VERSION, upgrade
from evoslam.errors import ConfigError
from evoslam.experiments.runner import _filled, _first_difference
from evoslam.experiments.spec import canonical_key

OLD = Path(__file__).parent / "data" / "config_flat_online.toml"


def test_every_moved_setting_lands_on_a_setting_and_every_flat_online_name_has_moved():
    """Checked against the record of the flat layout (an earlier version's config file,
    every [online] setting it had), not against today's settings: a setting added since
    is one model's field and nothing else."""
    new = flatten(to_toml_dict(RunConfig()))
    assert all(v in new or v == "budget.max_evaluations" for v in RENAMED.values())  # None
    assert len(set(RENAMED.values())) == len(RENAMED)  # one old name each
    flat = tomllib.loads(OLD.read_text())["online"]
    old_names = {f"online.{k}" for k, v in flat.items() if not isinstance(v, dict)}
    assert old_names == {k for k in RENAMED if k.startswith("online.")}
    assert all(RENAMED[k].startswith("online.") for k in old_names)  # into its sections


def test_a_flat_online_config_of_an_earlier_version_reads_as_its_sections():
    old = tomllib.loads(OLD.read_text())
    cfg = RunConfig.model_validate(old)
    oc = cfg.online
    assert (oc.loop.every, oc.final.rounds, oc.smooth.enabled) == (4, 1, False)
    assert (oc.submap.resolution, oc.front.population, oc.loop.field_sigma) == (0.04, 24, 0.25)
    assert oc.loop.enabled and cfg.chromosome.segment_length == 2.0
    # the same run as the settings written in sections today
    now = RunConfig.model_validate(tomllib.loads(_toml(cfg)))
    assert now == cfg
    # an experiment's stored run with the old settings, as the store's migration brings it,
    # is the same run, not a stale one
    assert _first_difference(_filled(upgrade(old)[0]), cfg.model_dump(mode="json")) is None
    assert canonical_key("online.loop_every", "x") == "online.loop.every"
    assert canonical_key("max_evaluations", "x") == "budget.max_evaluations"


def _toml(cfg: RunConfig) -> str:
    return tomli_w.dumps(to_toml_dict(cfg))


def test_an_old_config_file_runs_warns_and_is_saved_in_sections(cli, tmp_path):
    log = tmp_path / "moving.clf"
    log.write_text(
        "".join(
            f"FLASER 3 1 2 3 {0.3 * i:.1f} 0 0 {0.3 * i:.1f} 0 0 {i} h {i}\n" for i in range(10)
        )
    )
    r = cli("run", log, "--config", OLD, "--out", tmp_path / "R")
    assert r.returncode == 0, r.stderr
    assert "renamed settings read at their new place" in r.stderr and "more" in r.stderr
    assert "online.smooth is now online.smooth.enabled" in r.stderr
    saved = tomllib.loads((tmp_path / "R" / "config.toml").read_text())
    assert saved["online"]["loop"]["every"] == 4 and "loop_every" not in saved["online"]
    assert json.loads((tmp_path / "R" / "metrics.json").read_text())["pipeline"] == "online"
    # the saved file runs again, silently, to the same poses
    r2 = cli("run", log, "--config", tmp_path / "R" / "config.toml", "--out", tmp_path / "S")
    assert r2.returncode == 0 and "renamed" not in r2.stderr, r2.stderr
    assert (tmp_path / "R" / "trajectory.tum").read_text() == (
        tmp_path / "S" / "trajectory.tum"
    ).read_text()


def test_every_old_setting_lands_where_its_value_and_default_were():
    """The old file holds every setting of the earlier version: each lands at its new place
    with its value, and the new place's default is the old one (a swapped pair of targets
    would move a value or a default)."""
    old = flatten(tomllib.loads(OLD.read_text()))
    changed = {  # the file's settings that are not at their defaults
        "online.loop_every",
        "online.final_rounds",
        "online.smooth",
        "online.field_resolution",
        "online.front_population",
        "online.loop_sigma",
    }
    new = flatten(RunConfig.model_validate(tomllib.loads(OLD.read_text())).model_dump())
    defaults = flatten(RunConfig().model_dump())
    moved = [k for k in old if k in RENAMED]
    assert len(moved) == len(RENAMED) - 1  # all but the budget, which was unset (None)
    for k in moved:
        value = old[k]
        assert new[RENAMED[k]] == (tuple(value) if isinstance(value, list) else value), k
        if k not in changed:
            assert defaults[RENAMED[k]] == new[RENAMED[k]], k


def test_experiments_keep_their_tests_seeds_and_old_names():
    """A test that varies a moved setting is named by today's names and keeps its identity
    and so its seeds (ch5-compare's stored HOM run 0 on the loops world had seed
    130346830), and an experiment file's old flat online names still resolve."""
    from evoslam.experiments.spec import load_experiment

    exp = load_experiment(Path(__file__).parents[1] / "experiments" / "ch5" / "compare.toml")
    test = next(
        t for t in exp.tests() if t.params["method"] == "hom" and t.params["world"] == "loops"
    )
    assert test.params["budget.max_evaluations"] == 5000
    assert '"budget.max_evaluations": 5000' in test.key and "ga." not in test.key
    assert exp.run_seed(test, 0) == 130346830
    assert canonical_key("loop_every", "x") == "online.loop.every"
    with pytest.raises(ConfigError, match=r"online\.loop\.every"):
        canonical_key("every", "x")  # a section's own name needs its dots: says which


def test_settings_say_their_layout_and_are_migrated_once(tmp_path):
    """A file without ``schema_version`` is of the flat layout and is read through the
    migrations; what evoslam writes says the version it wrote, so reading it back moves
    nothing; a file of a newer layout is refused, naming it."""
    flat = tomllib.loads(OLD.read_text())
    data, moved = upgrade(flat, "old.toml: ")
    assert data["schema_version"] == SCHEMA_VERSION and len(moved) == len(RENAMED) - 1
    assert upgrade(data) == (data, [])  # once: at the current version nothing moves again
    cfg = RunConfig.model_validate(flat)
    written = to_toml_dict(cfg)
    assert written["schema_version"] == SCHEMA_VERSION
    path = tmp_path / "config.toml"
    path.write_text(tomli_w.dumps(written))
    assert load_config(RunConfig, path) == cfg
    path.write_text(tomli_w.dumps({**written, "schema_version": SCHEMA_VERSION + 1}))
    with pytest.raises(ConfigError, match=r"config\.toml: schema_version 3: written by a newer"):
        load_config(RunConfig, path)
    with pytest.raises(ConfigError, match="schema_version must be a whole number"):
        RunConfig.model_validate({"schema_version": "2"})
    # a dict of old names on top of a file of the current layout is migrated too
    path.write_text(tomli_w.dumps(written))
    with pytest.warns(UserWarning, match="online.loop_every is now online.loop.every"):
        both = load_config(RunConfig, path, {"online": {"loop_every": 3}})
    assert both.online.loop.every == 3 and both.online.final == cfg.online.final


def test_a_setting_given_under_its_old_and_new_name_must_agree():
    same = {"online": {"loop_every": 4, "loop": {"every": 4}}}
    assert migrate(same)[0] == {"online": {"loop": {"every": 4}}}
    with pytest.raises(ConfigError, match=r"online\.loop_every .*online\.loop\.every"):
        migrate({"online": {"loop_every": 4, "loop": {"every": 5}}})
    with pytest.raises(ConfigError, match="different values"):  # True == 1, but not here
        migrate({"online": {"loop_every": 1, "loop": {"every": True}}})
    with pytest.raises(ConfigError, match=r"^f\.toml: online\.loop must be a table"):
        migrate({"online": {"loop": "x", "loop_every": 2}}, "f.toml: ")
    # an old flag named like a new section moves before the section's other keys arrive
    out, moved = migrate({"online": {"smooth_sigma_xy": 0.05, "smooth": False}})
    assert out == {"online": {"smooth": {"enabled": False, "sigma_xy": 0.05}}}
    assert set(moved) == {"online.smooth", "online.smooth_sigma_xy"}
    # and a new file is left as it is
    new = {"online": {"smooth": {"enabled": False}}, "budget": {"max_evaluations": 5}}
    assert migrate(new) == (new, [])


def test_the_path_methods_share_the_chromosome_and_the_budget():
    cfg = RunConfig(
        pipeline="path",
        method="rmhc",
        ga={"segment_length": 1.0, "max_evaluations": 300},  # the old places
    )
    assert cfg.chromosome.segment_length == 1.0 and cfg.evaluations() == 300
    assert RunConfig(pipeline="path", method="ga").evaluations() == 40 + 80 * 39  # nominal


def test_a_former_default_in_an_unread_section_is_not_a_setting_given():
    """A results folder of an earlier version holds ``online.backend.scan_icp = 0.0``, the
    default then; a path run that does not read it takes that file as it is, and still
    refuses a value that was never the default."""
    from evoslam.config.methods import unused_settings

    cfg = RunConfig.model_validate({"pipeline": "path", "method": "odometry"})
    assert unused_settings(cfg, {"online": {"backend": {"scan_icp": 0.0}}}) == []
    assert unused_settings(cfg, {"online": {"backend": {"scan_icp": "auto"}}}) == []
    assert unused_settings(cfg, {"online": {"backend": {"scan_icp": 3.0}}}) == [
        "online.backend.scan_icp"
    ]


@pytest.mark.parametrize(
    "value, needle",
    [
        (-1, 'neither a number ≥ 0 nor "auto"'),
        (float("nan"), 'neither a number ≥ 0 nor "auto"'),
        ([1, 2], 'neither a number ≥ 0 nor "auto"'),
        ("x", "'x' is not a number or 'auto'"),
        (True, "true is not a number or 'auto'"),
    ],
)
def test_the_scan_edges_kappa_is_a_number_or_auto(value, needle):
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match=needle):
        RunConfig.model_validate({"online": {"backend": {"scan_icp": value}}})
    for ok, kappa in (("auto", "auto"), (0, 0.0), ("3", 3.0), (2.5, 2.5)):
        cfg = RunConfig.model_validate({"online": {"backend": {"scan_icp": ok}}})
        assert cfg.online.backend.scan_icp == kappa


def test_every_run_flag_sets_the_setting_it_names_and_is_refused_where_unread(cli, tmp_path):
    from evoslam.api import settings
    from evoslam.config.flags import RUN_FLAGS, overrides, unread

    for name, f in RUN_FLAGS.items():  # each names a setting that exists
        *sec, key = f.key.split(".")
        model = type(getattr(RunConfig(), sec[0])) if sec else RunConfig
        assert key in model.model_fields, (name, f.key)
    # each flag lands on its setting (path GA with HOM's settings read too: LBGAOM's hom)
    given = {"pipeline": "path", "method": "lbgaom", "mutation": "hom", "epsilon": 0.3}
    cfg = settings(None, {**given, "seed": 4, "resolution": 0.2, "generations": 3, "q": 4})
    assert (cfg.seed, cfg.grid.resolution, cfg.ga.generations, cfg.ga.q) == (4, 0.2, 3, 4)
    assert (cfg.lbgaom.mutation, cfg.hom.epsilon) == ("hom", 0.3)
    assert overrides({"q": 2, "seed": None, "threads": 1}) == {"ga": {"q": 2}, "threads": 1}
    # spelt as typed; the run's own settings are read by every run
    online = RunConfig()
    assert unread(online, {"p_crossover": 0.5, "q": 3, "seed": 1, "threads": 2}) == [
        "--p-crossover",
        "--q",
    ]
    with pytest.raises(ConfigError, match=r"--q, settings: ga\.q: settings that the online"):
        settings({"ga": {"q": 5}}, {"q": 3})
    # the command's options are the table's, each one reaching its setting
    r = cli("run", "--help")
    assert all(f.flag(n) in r.stdout for n, f in RUN_FLAGS.items())
