"""The evolutionary core: one loop and one set of operators for paths and poses."""

from __future__ import annotations

import numpy as np
import pytest

from evoslam.config import PoseSearchConfig, RunConfig
from evoslam.evolve import core
from evoslam.experiments.spec import canonical_key
from evoslam.fitness.grid import FitnessResult
from evoslam.online.matcher import TEMPERATURE_FLOOR, Search, evolve
from evoslam.online.submap import Field


def bowl(target: np.ndarray):
    """A score peaking at ``target``, counting the genomes it scored."""
    seen = {"rows": 0}

    def score(g: np.ndarray) -> FitnessResult:
        seen["rows"] += len(g)
        return FitnessResult(-((g - target) ** 2).sum(axis=1))

    return score, seen


@pytest.mark.parametrize(
    ("K", "flat_row"), [(2, False), (2, True), (4, True), (1, False), (9, False), (33, False)]
)
def test_batched_resampling_draws_what_one_choice_per_row_draws(K, flat_row):
    # the path optimisers' results stay what they were with one rng.choice per child
    values = np.random.default_rng(0).normal(size=(50, K))
    if flat_row:
        values[7] = 1.0  # a flat row: a uniform draw, as resample_one makes it
        values[9, 0] = -np.inf  # no weights either: a uniform draw, and no warning
    got = core.resample(values, 0.5, np.random.default_rng(9))
    rng = np.random.default_rng(9)
    want = [core.resample_one(v, 0.5, rng) for v in values]
    np.testing.assert_array_equal(got, want)


def test_anneal_shrinks_the_mutation_over_the_generations():
    bounds = np.ones(3)
    steps: list[float] = []

    class Recording(core.GaussianMutation):
        def __call__(self, children, parent_rank, score, rng, scale=1.0):
            steps.append(scale)
            return super().__call__(children, parent_rank, score, rng, scale)

    score, _ = bowl(np.zeros(3))
    genes = core.initial(10, bounds, 1.0, np.random.default_rng(1))
    core.evolve(
        genes,
        score,
        core.Loop(10, 5, anneal=0.8),
        Recording(1.0, 0.2, bounds),
        np.random.default_rng(1),
    )
    np.testing.assert_allclose(steps, [1.0, 0.8, 0.6, 0.4, 0.2])


def test_loop_and_hill_climber_count_every_genome_and_find_the_peak():
    bounds = np.full(4, 2.0)
    target = np.array([0.5, -0.3, 1.1, 0.0])
    score, seen = bowl(target)
    rng = np.random.default_rng(2)
    hom = core.HOMMutation(0.5, 0.05, 3, 0.5, 1.0, bounds)
    out = core.evolve(
        core.initial(16, bounds, 1.0, rng), score, core.Loop(16, 40, anneal=0.8), hom, rng
    )
    assert out.evaluations == seen["rows"] == 16 + 40 * 15 * 3
    assert np.abs(out.genes[out.best] - target).max() < 0.05
    score, seen = bowl(target)
    start = np.zeros((1, 4))
    best, fit, evals = core.hill_climb(
        start,
        score(start),
        score,
        bounds,
        budget=600,
        batch=15,
        sigma=0.3,
        p_gene=1.0,
        rng=rng,
        anneal=0.8,
    )
    assert evals == seen["rows"] == 600
    assert fit.values[0] > score(start).values[0] and np.abs(best[0] - target).max() < 0.2


def pose_problem():
    """A likelihood field with one bright cell row and column (a corner) and points on it."""
    values = np.full((80, 80), 0.3, dtype=np.float32)
    values[40, 10:70] = 0.0
    values[10:70, 40] = 0.0
    fld = Field(values, np.array([-2.0, -2.0]), 0.05, 0.05)
    t = np.linspace(-1.0, 1.0, 30)
    pts = np.concatenate([np.stack([t, np.zeros_like(t)], 1), np.stack([np.zeros_like(t), t], 1)])
    return fld, pts + 0.025


@pytest.mark.parametrize("method", ["hom", "ga", "rmhc"])
def test_the_pose_matcher_is_the_core_on_a_pose_problem(method):
    """The matcher's generic search is the core's loop and operators, draw for draw: the
    same pose from the same generator when the core is called directly (HOM's compiled
    search, the default, draws in another order: it is tested against this one in
    distribution, tests/test_online.py)."""
    fld, pts = pose_problem()
    centre = np.array([0.1, -0.08, 0.05])
    ops = PoseSearchConfig()
    s = Search(method, 12, 6, np.array([0.2, 0.2, 0.1]), ops=ops)
    found = evolve(fld, pts, centre, centre, s, np.random.default_rng(4), compiled=False)

    from evoslam.online.kernels import score_offsets

    def score(g):
        return FitnessResult(
            score_offsets(
                fld.values,
                fld.origin,
                fld.res,
                fld.sigma,
                centre,
                np.ascontiguousarray(g),
                pts,
                centre,
                0.0,
                0.0,
            )[1]
        )

    rng = np.random.default_rng(4)
    genes = core.initial(12, s.window, 1.0, rng)
    if method == "rmhc":
        fit = score(genes)
        j = int(np.argmax(fit.values))
        best, _, evals = core.hill_climb(
            genes[j : j + 1],
            core.take(fit, np.array([j])),
            score,
            s.window,
            budget=12 + 6 * 11,
            batch=11,
            sigma=ops.sigma_rmhc,
            p_gene=1.0,
            rng=rng,
            evaluations=12,
            anneal=ops.anneal,
        )
        gene = best[0]
    else:
        mut = (
            core.GaussianMutation(1.0, ops.sigma_ga, s.window)
            if method == "ga"
            else core.HOMMutation(
                ops.epsilon,
                ops.sigma_min,
                ops.n_mutation,
                ops.tau,
                1.0,
                s.window,
                floor=TEMPERATURE_FLOOR,
                every_gene=True,
            )
        )
        out = core.evolve(genes, score, core.Loop(12, 6, anneal=ops.anneal), mut, rng)
        gene, evals = out.genes[out.best], out.evaluations
    np.testing.assert_array_equal(found.pose, centre + gene)
    assert found.evaluations == evals == len(found.scores)


def test_the_pose_search_settings_change_the_search():
    fld, pts = pose_problem()
    centre = np.zeros(3)
    a, b = (
        evolve(
            fld,
            pts,
            centre,
            centre,
            Search("hom", 12, 6, np.array([0.2, 0.2, 0.1]), ops=PoseSearchConfig(epsilon=eps)),
            np.random.default_rng(4),
        ).poses
        for eps in (0.5, 0.1)
    )
    assert a.shape == b.shape and not np.array_equal(a, b)
    # and the nested key is a setting experiments can vary
    assert canonical_key("online.search.epsilon", "x") == "online.search.epsilon"
    assert canonical_key("search", "x") == "hom.search"  # the nested section is not a key
    assert (
        RunConfig.model_validate({"online": {"search": {"epsilon": 0.1}}}).online.search.epsilon
        == 0.1
    )


def test_every_gene_moves_every_gene_as_choosing_them_all_would():
    """The pose search's shortcut (nothing drawn to choose genes) spreads its particles as
    HOM does with p = 1: same spread per rank, every gene moved."""
    bounds = np.array([1.0, 1.0, 0.5])
    seen: dict[bool, list] = {True: [], False: []}
    for every in (True, False):

        def score(g, every=every):
            seen[every].append(g)
            return FitnessResult(np.zeros(len(g)))

        mut = core.HOMMutation(0.5, 0.05, 400, 0.5, 1.0, bounds, every_gene=every)
        mut(np.zeros((2, 3)), np.array([0.0, 1.0]), score, np.random.default_rng(1), 0.5)
    for every in (True, False):
        batch = seen[every][0]
        worst, best = batch[:400], batch[400:]
        np.testing.assert_allclose(worst.std(0), 0.5 * 0.55 * bounds, rtol=0.15)
        np.testing.assert_allclose(best.std(0), 0.5 * 0.05 * bounds, rtol=0.15)
        assert np.all(batch != 0)
