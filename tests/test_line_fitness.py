"""LBGAOM's line fitness: the true path is its optimum, rigid motions leave it unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from evoslam import geometry
from evoslam.config import RunConfig
from evoslam.evolve.pipeline import line_fitness
from evoslam.fitness.lines import merge_blocks
from evoslam.sim import load_world, simulate


@pytest.fixture(scope="module")
def offices():
    sim = simulate(load_world("thesis:offices"), None, 1)
    return sim, line_fitness(sim.log, RunConfig(method="lbgaom"))[0]


def moved(path: np.ndarray, dx: float, dy: float, dphi: float) -> np.ndarray:
    return geometry.compose(np.broadcast_to(np.array([dx, dy, dphi]), path.shape), path)


@pytest.mark.parametrize("directed", [False, True])
@pytest.mark.parametrize("route", ["offices", "lab", "hall"])
def test_rigid_motion_of_the_whole_path_barely_changes_the_score(route, directed):
    sim = simulate(load_world(f"thesis:{route}"), None, 1)
    cfg = RunConfig(method="lbgaom", lbgaom={"directed": directed})
    fit = line_fitness(sim.log, cfg)[0]
    start = sim.truth[0]
    local = geometry.relative(np.broadcast_to(start, sim.truth.shape), sim.truth)
    paths = []
    for a in (0.0, 0.7, 1.5, 2.2, 3.0, 45.0, 90.0):  # turned about the start, then shifted
        for dx, dy in ((0.0, 0.0), (0.02, 0.0), (0.04, 0.03)):
            pose = geometry.compose(start, np.array([dx, dy, np.radians(a)]))
            paths.append(geometry.compose(np.broadcast_to(pose, local.shape), local))
    v = fit(np.stack(paths)).values
    assert v.max() / v.min() < 1.01  # measured ≤ 0.6 %; the bilinear 2 × 2 kernel: 60 %


def test_truth_scores_far_above_odometry_and_perturbed_paths(offices):
    sim, fit = offices
    rng = np.random.default_rng(0)
    noisy = geometry.integrate(
        sim.truth[0],
        geometry.increments(sim.truth)
        + rng.normal(0, [0.002, 0.002, 0.003], (len(sim.truth) - 1, 3)),
    )
    v = fit(np.stack([sim.truth, noisy, sim.log.odom])).values
    assert v[0] > v[1] > v[2]
    assert v[0] > 2 * v[2]


def test_a_wall_along_x_is_one_line_whichever_way_its_orientation_wraps(offices):
    _, fit = offices
    # the same path, turned by ±0.5°: walls along x fall just above 0 or just below π
    base = np.zeros((len(fit.reference_path), 3))
    base[:, :2] = fit.reference_path[:, :2]
    base[:, 2] = fit.reference_path[:, 2]
    a = fit(moved(base, 0.0, 0.0, np.radians(0.5))).values[0]
    b = fit(moved(base, 0.0, 0.0, np.radians(-0.5))).values[0]
    assert a == pytest.approx(b, rel=0.01)  # measured 0.5 %; without the mirroring 1.9 %


def test_merging_consecutive_scans_keeps_the_ranking_with_a_sixth_of_the_primitives(offices):
    sim, merged = offices
    single = line_fitness(sim.log, RunConfig(method="lbgaom", lbgaom={"merge_scans": 1}))[0]
    assert single.primitives == single.n_segments  # nothing merged: one primitive per segment
    assert merged.primitives < 0.2 * single.primitives  # measured 305 of 1984
    assert merged.seg[:, 6].sum() == pytest.approx(single.total_length)  # no length lost
    rng = np.random.default_rng(1)
    paths = np.stack(
        [sim.truth, sim.log.odom]
        + [
            geometry.integrate(
                sim.truth[0],
                geometry.increments(sim.truth)
                + rng.normal(0, [0.003, 0.003, 0.004], (len(sim.truth) - 1, 3)),
            )
            for _ in range(3)
        ]
    )
    a, b = merged(paths).values, single(paths).values
    np.testing.assert_allclose(a, b, rtol=0.15)  # measured: within 14 % (the truth's)
    assert np.array_equal(np.argsort(a), np.argsort(b))  # the same ranking of paths


def test_segments_of_one_wall_merge_across_the_orientation_wrap():
    """A wall along x seen at orientation just above 0 by one scan and just below π by
    another (the same line, its direction reversed) is one primitive, at the mean line."""
    odom = np.zeros((4, 3))
    scan = np.array([0, 1])
    mid = np.array([[0.0, 1.0], [0.5, 1.0]])
    phi = np.array([0.001, np.pi - 0.001])
    merged = merge_blocks(scan, mid, phi, np.array([1.0, 1.0]), odom, 4, 0.03, 0.04)
    assert len(merged) == 1
    assert merged[0, 6] == pytest.approx(2.0)
    assert abs(np.sin(merged[0, 5])) < 1e-6  # the mean orientation is along x
    shifted = mid + np.array([[0.0, 0.0], [0.0, 0.2]])
    apart = merge_blocks(scan, shifted, phi, np.array([1.0, 1.0]), odom, 4, 0.03, 0.04)
    assert len(apart) == 2  # 20 cm apart: two lines


def test_directed_lines_keep_a_thin_walls_two_faces_apart():
    """Stacking Σ L² rewards moving two nearby parallel lines onto one: undirected, the two
    faces of a thin wall (seen from its two sides) are such a pair, and the search bends the
    path to merge them. With lines that have the side they were seen from, the best path the
    chromosome can represent (the true corrections, fitted per segment) outscores the path
    the undirected search finds, as Layer 2 does; undirected it does not."""
    from evoslam.evolve.chromosome import PathChromosome
    from evoslam.evolve.pipeline import optimise

    sim = simulate(load_world("thesis"), None, 4)
    undirected = RunConfig(pipeline="path", method="lbgaom", seed=2, lbgaom={"directed": False})
    chrom = PathChromosome.from_odometry(sim.log.odom, undirected.chromosome)
    best = chrom.decode(np.clip(chrom.genes_of(sim.truth), -chrom.bounds, chrom.bounds))[0]
    lines = line_fitness(sim.log, undirected)[0]
    found = optimise(undirected, chrom, lines, np.random.default_rng(2)).path
    assert lines(best).values[0] < lines(found).values[0]  # measured 2.47 against 2.59
    directed = line_fitness(sim.log, RunConfig(pipeline="path", method="lbgaom"))[0]  # default
    assert directed(best).values[0] > directed(found).values[0]  # measured 2.58 against 2.17


def test_a_segment_listed_either_way_is_the_same_directed_line(offices):
    """Directed lines take their side from where the laser is, not from the order of a
    segment's endpoints: reversing the endpoints of every other scan's segments leaves the
    score unchanged (reversing every segment would not tell, the lattice being symmetric)."""
    from evoslam.fitness.lines import LineFitness
    from evoslam.lines import SCAN, X1, X2, Y1, Y2, Lines

    sim, _ = offices
    lines = line_fitness(sim.log, RunConfig(method="lbgaom"))[0].lines
    t = lines.table.copy()
    odd = t[:, SCAN] % 2 == 1
    t[np.ix_(odd, [X1, Y1, X2, Y2])] = t[np.ix_(odd, [X2, Y2, X1, Y1])]
    args = (sim.log.laser_pose, sim.log.odom)
    a = LineFitness(lines, *args)
    b = LineFitness(Lines(t, lines.n_scans), *args)
    paths = np.stack([sim.log.odom, sim.truth])
    np.testing.assert_allclose(b(paths).values, a(paths).values, rtol=1e-12)
    undirected = LineFitness(Lines(t, lines.n_scans), *args, directed=False)
    assert undirected.directed is False  # (the undirected fitness ignores the order anyway)
