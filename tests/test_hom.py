"""HOM's mutation and the baselines (RMHC, PF, DE, ES): behaviour and honest counts."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from evoslam.config import (
    ChromosomeConfig,
    DEConfig,
    ESConfig,
    FitnessConfig,
    GAConfig,
    HOMConfig,
    PFConfig,
    RMHCConfig,
)
from evoslam.evolve.baselines import run_de, run_es, run_pf, run_rmhc, systematic_resample
from evoslam.evolve.chromosome import PathChromosome
from evoslam.evolve.core import resample_one, spread
from evoslam.evolve.ga import run_ga
from evoslam.evolve.hom import drift_particles, hom_mutation, run_hom_mean
from evoslam.fitness.grid import FitnessResult, PathFitness
from evoslam.sim import load_world, simulate


class Counting:
    """A fitness that records how many rows it computed (wraps a real PathFitness)."""

    def __init__(self, inner):
        self.inner, self.rows = inner, 0

    def __call__(self, paths, **kw):
        r = self.inner(paths, **kw)
        self.rows += len(r.values)
        return r


@pytest.fixture(scope="module")
def room():
    sim = simulate(load_world("room"), None, 1)
    cfg = GAConfig(population=12, generations=6)
    chrom = PathChromosome.from_odometry(sim.log.odom, ChromosomeConfig(segment_length=1.0))
    return cfg, chrom, PathFitness(sim.log, FitnessConfig(layer=2))


def test_spread_narrows_for_better_ranked_individuals():
    cfg = HOMConfig(epsilon=0.5, sigma_min=0.05)
    bounds = np.array([0.04, 0.02, 0.04, 0.03])
    rank = np.linspace(0, 1, 11)
    s = spread(rank, bounds, cfg.epsilon, cfg.sigma_min)
    assert np.all(np.diff(s, axis=0) < 0)  # strictly narrower as rank rises
    np.testing.assert_allclose(s[-1], 0.05 * bounds)
    np.testing.assert_allclose(s[0], 0.55 * bounds)
    # and the particles drawn follow it: worst-ranked spread wider than best-ranked
    rng = np.random.default_rng(0)
    mut = hom_mutation(
        HOMConfig(n_mutation=200, keep_parent=False, epsilon=0.5, sigma_min=0.05, window=0.0),
        1.0,
        bounds,
    )
    seen = {}

    def score(g):
        seen.setdefault("batch", []).append(g)
        return FitnessResult(np.zeros(len(g)))

    mut(np.zeros((2, 4)), np.array([0.0, 1.0]), score, rng)
    batch = seen["batch"][0]
    worst, best = batch[:200], batch[200:400]
    assert np.all(worst.std(0) > 3 * best.std(0))


def test_window_mode_moves_a_contiguous_block_by_one_offset():
    bounds = np.tile([0.04, 0.02], 40)
    mut = hom_mutation(HOMConfig(n_mutation=5, window=0.25), 0.05, bounds)
    seen = []

    def score(g):
        seen.append(g)
        return FitnessResult(np.zeros(len(g)))

    mut(np.zeros((30, 80)), np.linspace(0, 1, 30), score, np.random.default_rng(5))
    lengths = []
    for particle in seen[0]:
        moved = np.flatnonzero(particle.reshape(40, 2)[:, 1] != 0)
        assert moved.size and np.all(np.diff(moved) == 1)  # one contiguous window
        d = particle.reshape(40, 2)[moved]
        clipped = np.isclose(np.abs(d), bounds[:2])
        assert np.allclose(d[:, 1], d[0, 1]) or clipped.any()  # a common heading offset
        lengths.append(moved.size)
    assert min(lengths) >= 1 and max(lengths) <= 10  # up to 25 % of 40 segments


@pytest.mark.parametrize(
    ("a", "fine", "small"),
    [(0.0, 0.5, 0.197), (1.0, 0.5, 0.599), (1.0, 1.0, 1.0), (1.0, 0.0, 0.197)],
)
def test_a_share_of_the_window_particles_shrink_their_spread_by_window_length(a, fine, small):
    # best-ranked children, all mutated by a drift window; bounds wide enough never to clip
    bounds = np.tile([1.0, 1.0], 64)
    cfg = HOMConfig(
        n_mutation=2, window=1.0, window_scale=a, fine_share=fine, epsilon=0.0, sigma_min=0.01
    )
    seen = []

    def score(g):
        seen.append(g)
        return FitnessResult(np.zeros(len(g)))

    hom_mutation(cfg, 0.05, bounds)(
        np.zeros((4000, 128)), np.ones(4000), score, np.random.default_rng(3)
    )
    heading = seen[0].reshape(-1, 64, 2)[:, :, 1]
    w = (heading != 0).sum(axis=1)
    offset = np.abs(heading).max(axis=1) / 0.01  # in units of the unshrunk spread
    # windows of ≥ 16 segments: a shrunk particle (÷ w) stays below 0.25 σ, an unshrunk one
    # does with P(|N(0,1)| < 0.25) = 0.197; with a coin per particle the share is
    # fine + (1 − fine) × that
    share = np.mean(offset[w >= 16] < 0.25)
    assert share == pytest.approx(small, abs=0.05)


def test_resampling_prefers_fitter_particles():
    rng = np.random.default_rng(1)
    values = np.array([0.0, 0.5, 1.0, 2.0])
    picks = np.bincount([resample_one(values, 1.0, rng) for _ in range(4000)], minlength=4)
    assert picks[3] > picks[2] > picks[1] > picks[0]
    w = rng.random(1000) ** 3
    counts = np.bincount(systematic_resample(w, rng), minlength=1000)
    expected = 1000 * w / w.sum()
    assert np.all(np.abs(counts - expected) < 1.0)  # systematic: floor or ceil of N·w


@pytest.mark.parametrize("keep", [True, False])
def test_hom_counts_every_particle(room, keep):
    cfg, chrom, f = room
    fit = Counting(f)
    hom = hom_mutation(HOMConfig(n_mutation=3, keep_parent=keep), 0.1, chrom.bounds)
    res = run_ga(chrom, fit, cfg, np.random.default_rng(2), mutation=hom)
    assert res.evaluations == fit.rows == res.history[-1]["evaluations"]
    assert res.evaluations > cfg.population + cfg.generations * (cfg.population - 1)
    best = [h["best"] for h in res.history]
    assert all(b >= a for a, b in itertools.pairwise(best))


def test_hom_mutation_with_parent_never_worsens_a_child(room):
    _, chrom, f = room
    rng = np.random.default_rng(3)
    children = rng.uniform(-0.5, 0.5, (8, chrom.n_genes)) * chrom.bounds
    base = f(chrom.decode(children)).values
    hom = hom_mutation(HOMConfig(n_mutation=4, keep_parent=True, tau=1e-6), 0.2, chrom.bounds)
    out, fit, used = hom(children, np.linspace(0, 1, 8), lambda g: f(chrom.decode(g)), rng)
    assert used == 8 * 4  # every child had genes chosen (p = 0.2 over its genes)
    assert np.all(fit.values >= base - 1e-12)
    np.testing.assert_allclose(f(chrom.decode(out)).values, fit.values)


@pytest.mark.parametrize("method", ["rmhc", "pf", "de", "es"])
def test_baselines_respect_budget_count_honestly_and_improve(room, method):
    _, chrom, f = room
    fit = Counting(f)
    rng = np.random.default_rng(4)
    if method == "rmhc":
        res = run_rmhc(chrom, fit, 300, RMHCConfig(), rng)
    elif method == "pf":
        res = run_pf(chrom, fit, 300, PFConfig(), rng)
    elif method == "de":
        res = run_de(chrom, fit, 300, GAConfig(population=10), DEConfig(), rng)
    else:
        res = run_es(chrom, fit, 300, ESConfig(offspring=10), rng)
    assert res.evaluations == fit.rows == res.history[-1]["evaluations"]
    assert res.evaluations <= 300 + 10
    raw = f(chrom.decode(np.zeros(chrom.n_genes))).values[0]
    assert res.best["fitness"] > raw
    np.testing.assert_allclose(f(res.path).values[0], res.best["fitness"])


class _Identity:
    """A stand-in chromosome whose "path" is the genes themselves (for a known optimum)."""

    def __init__(self, bounds):
        self.bounds, self.n_genes = bounds, len(bounds)

    def decode(self, genes):
        return np.atleast_2d(genes)[:, None, :]


def test_es_converges_on_a_sphere_and_is_deterministic():
    """On −Σ((g − t)/bound)², sep-CMA-ES closes in on t by orders of magnitude within the
    box; the same seed gives the same result."""
    rng = np.random.default_rng(9)
    bounds = rng.uniform(0.01, 0.1, 120)
    target = rng.uniform(-0.8, 0.8, 120) * bounds
    chrom = _Identity(bounds)

    def sphere(paths):
        return FitnessResult(-np.sum(((paths[:, 0] - target) / bounds) ** 2, axis=1), {})

    runs = [run_es(chrom, sphere, 8000, ESConfig(), np.random.default_rng(3)) for _ in range(2)]
    np.testing.assert_array_equal(runs[0].genes, runs[1].genes)
    start = -sphere(np.zeros((1, 1, 120))).values[0]
    assert -runs[0].best["fitness"] < 1e-5 * start
    assert runs[0].evaluations == runs[0].history[-1]["evaluations"] == 8000


def test_drift_particles_move_one_window_by_one_offset_per_gene_kind():
    cfg = HOMConfig(window=0.25, window_scale=1.0, fine_share=0.5)
    spread = np.full(3000, 0.5)
    d = drift_particles(3000, 40, spread, cfg, np.random.default_rng(2)).reshape(3000, 40, 2)
    w = []
    for particle in d:
        moved = np.flatnonzero(particle[:, 1] != 0)
        assert moved.size and np.all(np.diff(moved) == 1)
        assert np.allclose(particle[moved], particle[moved[0]])  # one offset per gene kind
        assert np.all(particle[np.setdiff1d(np.arange(40), moved)] == 0)
        w.append(moved.size)
    w = np.array(w)
    assert w.min() == 1 and w.max() <= 10
    # long windows: half keep the spread (|offset| often above 0.25), half are ÷ w (below)
    big = np.abs(d[w >= 8, :, 1]).max(axis=1)
    share_small = np.mean(big < 0.5 / 8 * 3)
    assert 0.35 < share_small < 0.75


def test_hom_mean_search_counts_every_path_is_deterministic_and_improves(room):
    _, chrom, f = room
    runs = []
    for _ in range(2):
        fit = Counting(f)
        runs.append(
            (
                run_hom_mean(
                    chrom, fit, 600, HOMConfig(), ESConfig(offspring=10), np.random.default_rng(8)
                ),
                fit.rows,
            )
        )
    (res, rows), (res2, _) = runs
    assert res.evaluations == rows == res.history[-1]["evaluations"] <= 600
    np.testing.assert_array_equal(res.genes, res2.genes)
    assert np.all(np.abs(res.genes) <= chrom.bounds + 1e-12)
    raw = f(chrom.decode(np.zeros(chrom.n_genes))).values[0]
    assert res.best["fitness"] > raw
    np.testing.assert_allclose(f(res.path).values[0], res.best["fitness"])


def test_es_learns_per_gene_scales_on_an_ellipsoid():
    """Scales 1–100 between genes: the per-gene (diagonal) covariance and the separable
    variant's learning rates are what get sep-CMA-ES below 5e-4 of the start here (4e-5; a
    scalar covariance or the full-covariance rates stay near 1e-2)."""
    n = 60
    bounds = np.ones(n)
    target = np.random.default_rng(4).uniform(-0.5, 0.5, n)
    scale = 10.0 ** np.linspace(0, 2, n)

    def ellipsoid(paths):
        return FitnessResult(-np.sum((scale * (paths[:, 0] - target)) ** 2, axis=1), {})

    res = run_es(
        _Identity(bounds),
        ellipsoid,
        6000,
        ESConfig(),
        np.random.default_rng(1),
    )
    start = -ellipsoid(np.zeros((1, 1, n))).values[0]
    assert -res.best["fitness"] < 5e-4 * start


def test_injected_steps_are_shortened_to_a_gaussian_steps_length():
    """Hansen's injection rule: an injected offspring far from the mean enters the update with
    Mahalanobis length √n + 2n/(n + 2); a Gaussian offspring is used as drawn."""
    from evoslam.evolve.es import SepCMA

    n = 20
    for injected, expect in ((True, np.sqrt(n) + 2 * n / (n + 2)), (False, None)):
        es = SepCMA(n, 4, 0.1)
        es.diag = np.linspace(0.5, 2.0, n)
        far = np.zeros((4, n))
        far[0] = 0.9  # the best offspring, 9 σ from the mean in every gene
        mask = np.array([injected, False, False, False])
        es.tell(far, np.array([1.0, 0.0, 0.0, 0.0]), mask)
        step = es.mean / 0.1 / es.w[0]  # only offspring 0 moved: mean = σ·w0·y0
        length = np.linalg.norm(step / np.sqrt(np.linspace(0.5, 2.0, n)))
        if expect is None:
            assert length == pytest.approx(np.linalg.norm(9.0 / np.sqrt(np.linspace(0.5, 2.0, n))))
        else:
            assert length == pytest.approx(expect)
