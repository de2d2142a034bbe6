"""The path pipeline end to end: simulate, optimise with the GA, evaluate against the truth."""

from __future__ import annotations

import json

import pytest

from evoslam.config import GAConfig, RunConfig, load_config
from evoslam.errors import ConfigError


@pytest.fixture(scope="module")
def thesis3(tmp_path_factory):
    from tests.conftest import evoslam

    out = tmp_path_factory.mktemp("sim") / "S"
    r = evoslam("simulate", "--world", "thesis", "--seed", "3", "--out", out)
    assert r.returncode == 0, r.stderr
    return out


def test_ga_layer2_halves_odometry_ate(cli, thesis3, tmp_path):
    ga, odo = tmp_path / "R", tmp_path / "O"
    r = cli(
        "run",
        thesis3 / "log.clf",
        "--pipeline",
        "path",
        "--method",
        "ga",
        "--layer",
        "2",
        "--seed",
        "1",
        "--out",
        ga,
    )
    assert r.returncode == 0, r.stderr
    assert {"history.csv", "convergence.png", "map.png", "trajectory.tum"} <= {
        p.name for p in ga.iterdir()
    }
    assert (
        cli(
            "run", thesis3 / "log.clf", "--pipeline", "path", "--method", "odometry", "--out", odo
        ).returncode
        == 0
    )
    ate = {}
    for name, folder in (("ga", ga), ("odometry", odo)):
        e = cli("eval", folder, "--truth", thesis3 / "truth.tum", "--json")
        assert e.returncode == 0, e.stderr
        ate[name] = json.loads(e.stdout)["ate_rmse"]
    assert ate["ga"] <= 0.5 * ate["odometry"], ate
    m = json.loads((ga / "metrics.json").read_text())
    assert m["fitness"]["fitness"] > m["fitness_odometry"]["fitness"]
    assert m["truth"]["ate_rmse"] == pytest.approx(ate["ga"])
    lines = (ga / "history.csv").read_text().splitlines()
    assert lines[0].startswith("generation,evaluations,best,mean,worst")
    assert len(lines) == 1 + 1 + 80


def test_same_seed_same_history_through_cli(cli, thesis3, tmp_path):
    outs = []
    for i in range(2):
        out = tmp_path / f"R{i}"
        r = cli(
            "run",
            thesis3 / "log.clf",
            "--pipeline",
            "path",
            "--method",
            "ga",
            "--generations",
            "4",
            "--population",
            "10",
            "--seed",
            "9",
            "--out",
            out,
        )
        assert r.returncode == 0, r.stderr
        outs.append((out / "history.csv").read_text())
    assert outs[0] == outs[1]


@pytest.mark.parametrize(
    "flags, match",
    [
        (["--p-mutation", "1.5"], "p_mutation"),
        (["--p-crossover", "-0.1"], "p_crossover"),
        (["--q", "50", "--population", "10"], "q = 50 is larger than the population"),
        (["--generations", "0"], "generations"),
        (["--layer", "3"], "layer"),
    ],
)
def test_invalid_ga_parameters_fail_before_work(cli, thesis3, tmp_path, flags, match):
    out = tmp_path / "R"
    r = cli(
        "run", thesis3 / "log.clf", "--pipeline", "path", "--method", "ga", *flags, "--out", out
    )
    assert r.returncode == 2 and match in r.stderr and "Traceback" not in r.stderr
    assert not out.exists()


def test_log_too_short_to_segment(cli, tmp_path):
    p = tmp_path / "short.clf"
    p.write_text(
        "".join(f"FLASER 3 1 2 3 {0.1 * i} 0 0 {0.1 * i} 0 0 {i}.0 h {i}.0\n" for i in range(5))
    )
    r = cli("run", p, "--pipeline", "path", "--method", "ga", "--out", tmp_path / "R")
    assert r.returncode == 2 and "too short for two segments" in r.stderr
    assert f"{p}" in r.stderr


def test_config_file_and_flags_precedence(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text(
        "pipeline = 'path'\nmethod = 'ga'\n[ga]\npopulation = 20\ngenerations = 5\n"
        "[fitness]\nlayer = 1\n"
    )
    cfg = load_config(RunConfig, f, {"ga": {"generations": 7}})
    assert (cfg.ga.population, cfg.ga.generations, cfg.fitness.layer) == (20, 7, 1)
    f.write_text("[ga]\npopulaton = 20\n")
    with pytest.raises(ConfigError, match=r"ga\.populaton"):
        load_config(RunConfig, f)
    with pytest.raises(ValueError, match="elitism"):
        GAConfig(population=3, elitism=3, q=2)


@pytest.mark.parametrize("method", ["hom", "rmhc", "pf", "de", "lbgaom"])
def test_every_path_method_runs_through_the_cli(cli, thesis3, tmp_path, method):
    out = tmp_path / method
    r = cli(
        "run",
        thesis3 / "log.clf",
        "--pipeline",
        "path",
        "--method",
        method,
        "--max-evaluations",
        "1000",
        "--out",
        out,
    )
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    # the PF uses whole rounds of particles × segments that fit the budget
    assert m["method"] == method and 800 <= m["evaluations"] <= 1000 + 80
    assert m["fitness"]["fitness"] > m["fitness_odometry"]["fitness"]
    assert (out / "history.csv").exists() and (out / "convergence.png").exists()


def test_lbgaom_reports_its_lines(cli, thesis3, tmp_path):
    out = tmp_path / "L"
    r = cli(
        "run",
        thesis3 / "log.clf",
        "--pipeline",
        "path",
        "--method",
        "lbgaom",
        "--mutation",
        "hom",
        "--max-evaluations",
        "600",
        "--out",
        out,
    )
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["line_segments"] > 4 * m["scans"] and m["scans_without_lines"] == 0
    # collinear segments of 4 consecutive scans are one primitive: fewer, but at least one per
    # block of scans
    assert m["scans"] / 4 <= m["primitives_per_evaluation"] < 0.7 * m["line_segments"]
    assert "fitness (lines)" in r.stdout


def test_lbgaom_gets_a_larger_population_and_budget_unless_they_are_set():
    from evoslam.config import RunConfig, to_toml_dict
    from evoslam.config.methods import LBGAOM_EVALUATIONS, LBGAOM_POPULATION

    cfg = RunConfig(pipeline="path", method="lbgaom")
    assert (cfg.ga.population, cfg.budget.max_evaluations) == (
        LBGAOM_POPULATION,
        LBGAOM_EVALUATIONS,
    )
    again = RunConfig.model_validate(to_toml_dict(cfg))  # a saved config.toml reproduces it
    assert again.ga == cfg.ga and again.budget == cfg.budget
    mine = RunConfig(pipeline="path", method="lbgaom", ga={"population": 40, "generations": 80})
    assert (mine.ga.population, mine.ga.generations, mine.budget.max_evaluations) == (40, 80, None)
    assert RunConfig(pipeline="path", method="ga").ga.population == 40  # other methods: as set
    assert RunConfig(method="lbgaom").ga.population == 40  # the online front-end: untouched


def test_hom_mean_search_is_rejected_where_it_does_not_apply():
    with pytest.raises(ValueError, match="path pipeline only"):
        RunConfig(pipeline="online", method="hom", hom={"search": "mean"})
    with pytest.raises(ValueError, match="path pipeline only"):
        RunConfig(pipeline="path", method="lbgaom", hom={"search": "mean"})
    assert RunConfig(pipeline="path", method="hom", hom={"search": "mean"}).hom.search == "mean"
