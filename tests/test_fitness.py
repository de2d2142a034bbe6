"""Map fitness (Layer 1, Layer 2), ray casting kernels and the likelihood field."""

from __future__ import annotations

import numpy as np
import pytest
from skimage.draw import line

from evoslam import geometry
from evoslam.config import FitnessConfig, GridConfig
from evoslam.fitness.grid import PathFitness
from evoslam.grid.likelihood import likelihood_field, scan_fitness
from evoslam.grid.occupancy import OccupancyGrid, scan_endpoints
from evoslam.sim import SimConfig, load_world, simulate


@pytest.fixture(scope="module")
def sim():
    return simulate(load_world("room"), SimConfig(), seed=2)


def corrupt(path: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    steps = geometry.increments(path)
    steps[:, 2] += rng.normal(0, 0.01, len(steps))
    steps[:, :2] *= 1.03
    return geometry.integrate(path[0], steps)


@pytest.mark.parametrize("layer", [1, 2])
@pytest.mark.parametrize("free_samples", [4, 0])
def test_true_path_scores_higher_than_corrupted(sim, layer, free_samples):
    f = PathFitness(sim.log, FitnessConfig(layer=layer, free_samples=free_samples))
    rng = np.random.default_rng(0)
    paths = np.stack([sim.truth] + [corrupt(sim.truth, rng) for _ in range(5)])
    r = f(paths)
    assert np.all(r.values[0] > r.values[1:])
    assert f.evaluations == 6
    assert {"F1", "n_hits", "n_cells", "contradictions"} <= set(r.terms)
    if layer == 2:
        assert np.all(r.terms["f2"][0] > r.terms["f2"][1:])


def test_population_call_equals_single_calls(sim):
    f = PathFitness(sim.log, FitnessConfig(layer=2))
    rng = np.random.default_rng(1)
    paths = np.stack([sim.log.odom, sim.truth, corrupt(sim.truth, rng)])
    together = f(paths).values
    alone = np.array([f(p).values[0] for p in paths])
    np.testing.assert_array_equal(together, alone)


def test_layer2_reference_is_raw_odometry(sim):
    f = PathFitness(sim.log, FitnessConfig(layer=2))
    r = f(sim.log.odom)
    assert r.terms["f1"][0] == pytest.approx(1.0)
    assert r.values[0] == pytest.approx(0.5 + 0.5 * r.terms["f2"][0])


def test_cast_scans_matches_skimage_reference(sim):
    cfg = GridConfig(resolution=0.05, beam_stride=7)
    grid = OccupancyGrid.from_log(sim.log, sim.truth, cfg)
    sensors, ends, hit = scan_endpoints(sim.log, sim.truth, cfg)
    H = np.zeros_like(grid.hits)
    M = np.zeros_like(grid.misses)
    s_cells = np.floor(grid.to_cells(sensors)).astype(int)
    e_cells = np.floor(grid.to_cells(ends)).astype(int)
    for i in range(len(sensors)):
        for j in range(ends.shape[1]):
            rr, cc = line(s_cells[i, 1], s_cells[i, 0], e_cells[i, j, 1], e_cells[i, j, 0])
            np.add.at(M, (rr[:-1], cc[:-1]), 1)
            if hit[i, j]:
                H[rr[-1], cc[-1]] += 1
            else:
                M[rr[-1], cc[-1]] += 1
    np.testing.assert_array_equal(grid.hits, H)
    # same cells per beam; Bresenham variants break exact midpoint ties differently
    # (a tie moves one miss to the neighbouring cell), so compare totals exactly
    # and the cell-wise difference loosely
    assert grid.misses.sum() == M.sum()
    assert np.abs(grid.misses - M).sum() <= 0.05 * M.sum()


def test_likelihood_field_and_scan_fitness(sim):
    occ = np.zeros((50, 50), bool)
    occ[25, :] = True
    field = likelihood_field(occ, 0.1, sigma=0.1)
    assert field[25, 10] == pytest.approx(1.0)
    assert field[26, 10] == pytest.approx(np.exp(-0.5))
    cfg = GridConfig()
    grid = OccupancyGrid.from_log(sim.log, sim.truth, cfg)
    sf = scan_fitness(grid, cfg)
    i = 100
    r = sim.log.ranges[i]
    ok = r < sim.log.max_range
    pts = np.c_[r[ok] * np.cos(sim.log.angles[ok]), r[ok] * np.sin(sim.log.angles[ok])]
    true = sim.truth[i]
    cands = true + np.array([[0, 0, 0], [0.2, 0, 0], [0, 0, 0.1], [-0.3, 0.3, 0]])
    scores = sf(cands, pts).values
    assert np.argmax(scores) == 0 and sf.evaluations == 4
