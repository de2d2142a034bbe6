"""GA operators: selection pressure, crossover, mutation bounds, elitism, determinism."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from evoslam.config import ChromosomeConfig, GAConfig
from evoslam.evolve.chromosome import PathChromosome
from evoslam.evolve.ga import run_ga
from evoslam.evolve.operators import crossover, fixed_mutation, tournament
from evoslam.fitness.grid import FitnessResult


def test_selection_pressure_grows_with_q():
    rng = np.random.default_rng(0)
    fitness = np.arange(50, dtype=float)
    means = [fitness[tournament(fitness, 20000, q, rng)].mean() for q in (1, 2, 3, 5, 8)]
    assert all(b > a + 1.0 for a, b in itertools.pairwise(means))
    assert means[0] == pytest.approx(24.5, abs=0.6)  # q = 1 is uniform selection


@pytest.mark.parametrize("kind", ["uniform", "one_point", "two_point"])
def test_crossover_keeps_gene_multisets_per_position(kind):
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(30, 40)), rng.normal(size=(30, 40))
    c1, c2 = crossover(a, b, kind, 1.0, rng)
    np.testing.assert_array_equal(np.sort(np.stack([a, b]), 0), np.sort(np.stack([c1, c2]), 0))
    assert not np.array_equal(c1, a)
    if kind != "uniform":  # segment genes (pairs) stay together
        swapped = c1 != a
        np.testing.assert_array_equal(swapped[:, 0::2], swapped[:, 1::2])


def test_crossover_probability_zero_copies_parents():
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(10, 8)), rng.normal(size=(10, 8))
    c1, c2 = crossover(a, b, "uniform", 0.0, rng)
    np.testing.assert_array_equal(c1, a)
    np.testing.assert_array_equal(c2, b)


def test_mutation_respects_bounds_and_rate():
    rng = np.random.default_rng(3)
    bounds = np.linspace(0.01, 0.1, 50)
    genes = rng.uniform(-1, 1, (400, 50)) * bounds
    out, mask = fixed_mutation(genes, 0.1, 0.6 * bounds, bounds, rng)
    assert np.all(np.abs(out) <= bounds + 1e-15)
    assert mask.mean() == pytest.approx(0.1, abs=0.01)
    np.testing.assert_array_equal(out[~mask], genes[~mask])
    moved = np.abs(out - genes)[mask]
    assert np.all(moved <= 0.6 * np.broadcast_to(bounds, genes.shape)[mask] + 1e-15)


def _toy(seed_target=0):
    """A chromosome over a straight path and a fitness peaked at known genes."""
    odom = np.stack([np.linspace(0, 20, 101), np.zeros(101), np.zeros(101)], -1)
    chrom = PathChromosome.from_odometry(odom, ChromosomeConfig(segment_length=2.0))
    target = np.random.default_rng(seed_target).uniform(-1, 1, chrom.n_genes) * chrom.bounds

    def fitness(paths):
        # score how close the decoded end pose lies to the target's end pose
        goal = chrom.decode(target)[0, -1]
        d = np.linalg.norm(paths[:, -1, :2] - goal[:2], axis=1)
        return FitnessResult(-d, {"distance": d})

    return chrom, fitness


def test_elitism_never_loses_the_best_and_history_counts():
    chrom, fitness = _toy()
    cfg = GAConfig(population=12, generations=15, elitism=1)
    res = run_ga(chrom, fitness, cfg, np.random.default_rng(5))
    best = [h["best"] for h in res.history]
    assert all(b >= a for a, b in itertools.pairwise(best))
    assert best[-1] > best[0]
    assert res.history[-1]["evaluations"] == res.evaluations == 12 + 15 * 11
    assert all(h["worst"] <= h["mean"] <= h["best"] for h in res.history)


def test_same_seed_same_history():
    chrom, fitness = _toy()
    cfg = GAConfig(population=10, generations=8)
    a = run_ga(chrom, fitness, cfg, np.random.default_rng(7))
    b = run_ga(chrom, fitness, cfg, np.random.default_rng(7))
    c = run_ga(chrom, fitness, cfg, np.random.default_rng(8))
    assert a.history == b.history
    np.testing.assert_array_equal(a.genes, b.genes)
    assert a.history != c.history


def test_decode_zero_genes_is_odometry_and_genes_act():
    rng = np.random.default_rng(4)
    steps = np.c_[rng.uniform(0.05, 0.2, 200), np.zeros(200), rng.normal(0, 0.05, 200)]
    from evoslam import geometry

    odom = geometry.integrate(np.array([555.0, -3.0, 0.4]), steps)
    chrom = PathChromosome.from_odometry(odom, ChromosomeConfig(segment_length=1.0))
    np.testing.assert_allclose(chrom.decode(np.zeros(chrom.n_genes))[0], odom, atol=1e-9)
    genes = np.zeros(chrom.n_genes)
    genes[0::2] = 0.03  # every segment 3 % longer
    path = chrom.decode(genes)[0]
    length = np.hypot(*np.diff(path[:, :2], axis=0).T).sum()
    assert length == pytest.approx(1.03 * steps[:, 0].sum())
    genes = np.zeros(chrom.n_genes)
    genes[1::2] = 0.01  # every segment turns 0.01 rad more
    assert path.shape == odom.shape
    turned = chrom.decode(genes)[0]
    assert turned[-1, 2] - odom[-1, 2] == pytest.approx(0.01 * chrom.n_segments)


def test_decode_is_the_integral_of_the_corrected_increments():
    """The numba decoder against the definition: scale each step's translation, add its share
    of the segment's heading correction, compose with geometry.integrate."""
    from evoslam import geometry

    rng = np.random.default_rng(5)
    steps = np.c_[rng.uniform(0.05, 0.2, 300), rng.normal(0, 0.01, 300), rng.normal(0, 0.1, 300)]
    odom = geometry.integrate(np.array([2.0, 1.0, 3.0]), steps)
    chrom = PathChromosome.from_odometry(odom, ChromosomeConfig(segment_length=1.5))
    chrom.start = np.array([2.0, 1.0, 3.0 + 4 * np.pi])  # an unwrapped start heading
    genes = rng.uniform(-1, 1, (7, chrom.n_genes)) * chrom.bounds
    scale = 1.0 + genes[:, 0::2][:, chrom.segment]
    corrected = np.broadcast_to(chrom.steps, (7, *chrom.steps.shape)).copy()
    corrected[..., :2] *= scale[..., None]
    corrected[..., 2] += genes[:, 1::2][:, chrom.segment] * chrom.share
    np.testing.assert_allclose(
        chrom.decode(genes), geometry.integrate(chrom.start, corrected), atol=1e-9
    )


def test_genes_of_a_decoded_path_are_its_genes():
    """genes_of inverts decode, beyond the bounds too (the analyses fit it to true paths)."""
    from evoslam import geometry

    rng = np.random.default_rng(6)
    steps = np.c_[rng.uniform(0.05, 0.2, 300), rng.normal(0, 0.01, 300), rng.normal(0, 0.1, 300)]
    odom = geometry.integrate(np.array([-4.0, 7.0, 2.5]), steps)
    chrom = PathChromosome.from_odometry(odom, ChromosomeConfig(segment_length=1.5))
    genes = rng.uniform(-3, 3, chrom.n_genes) * chrom.bounds
    np.testing.assert_allclose(chrom.genes_of(chrom.decode(genes)[0]), genes, atol=1e-9)
    np.testing.assert_allclose(chrom.genes_of(odom), 0.0, atol=1e-9)


def test_an_initial_population_hook_replaces_the_random_start():
    chrom, fitness = _toy()
    cfg = GAConfig(population=8, generations=1)
    start = np.tile(chrom.bounds * 0.3, (8, 1))

    def initial(ch, size, spread, rng):
        assert ch is chrom and size == 8 and spread == cfg.init_spread
        return start.copy()

    res = run_ga(chrom, fitness, cfg, np.random.default_rng(1), initial=initial)
    # generation 0 is the hook's population: all eight individuals score alike
    assert res.history[0]["best"] == pytest.approx(res.history[0]["worst"])
    assert res.history[0]["best"] == pytest.approx(fitness(chrom.decode(start[:1])).values[0])
