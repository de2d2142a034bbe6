"""The compiled kernels of the online pipeline against plain numpy statements of what they
compute: a faster kernel must still compute the same thing."""

from __future__ import annotations

import numpy as np

from evoslam.online.kernels import jacobians, score_offsets, score_poses, splat
from evoslam.online.quality import UNKNOWN, assess, invert
from evoslam.online.submap import Field, _refield, densify, occupied


def _field(rng: np.random.Generator) -> Field:
    values = np.full((120, 140), 0.3, np.float32)
    wall = np.stack([np.linspace(10, 130, 300), np.full(300, 60.0)], 1)
    post = np.stack([np.full(100, 40.0), np.linspace(10, 110, 100)], 1)
    splat(values, np.concatenate([wall, post]), 0.05, 6)
    return Field(values, np.array([-1.0, -2.0]), 0.05, 0.1)


def test_splat_is_the_distance_to_the_nearest_point_within_its_radius() -> None:
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 30, (40, 2))
    field = np.full((30, 30), 10.0, np.float32)
    splat(field, pts, 0.05, 4)
    rows, cols = np.mgrid[0:30, 0:30]
    centres = np.stack([cols + 0.5, rows + 0.5], -1).reshape(-1, 1, 2)
    d = np.abs(centres - pts[None])  # cells within the splat's square of a point
    inside = (np.floor(pts)[None] - 4 <= centres - 0.5) & (centres - 0.5 <= np.floor(pts)[None] + 4)
    dist = np.where(inside.all(-1), np.hypot(d[..., 0], d[..., 1]) * 0.05, 10.0)
    np.testing.assert_allclose(field.ravel(), dist.min(1), rtol=1e-6)


def test_scores_are_the_mean_likelihood_of_the_nearest_cells() -> None:
    rng = np.random.default_rng(2)
    f = _field(rng)
    pts = rng.uniform(-2, 2, (150, 2))
    poses = np.column_stack([rng.uniform(2, 4, 60), rng.uniform(0, 2, 60), rng.uniform(-3, 3, 60)])
    got = score_poses(f.values, f.origin, f.res, f.sigma, poses, pts)
    want = []
    for x, y, t in poses:
        c, s = np.cos(t), np.sin(t)
        w = pts @ np.array([[c, s], [-s, c]]) + (x, y)
        ij = np.floor((w - f.origin) / f.res).astype(int)
        ok = (ij >= 0).all(1) & (ij[:, 0] < f.values.shape[1]) & (ij[:, 1] < f.values.shape[0])
        d = f.values[ij[ok, 1], ij[ok, 0]].astype(np.float64)
        want.append(np.exp(-(d**2) / (2 * f.sigma**2)).sum() / len(pts))
    np.testing.assert_allclose(got, want, atol=2e-6)  # the tabulated exp
    # with the motion prior, from offsets
    centre, prior = np.array([3.0, 1.0, 0.2]), np.array([3.1, 0.9, 0.1])
    placed, scored = score_offsets(
        f.values, f.origin, f.res, f.sigma, centre, poses - centre, pts, prior, 2.0, 3.0
    )
    np.testing.assert_allclose(placed, poses)
    dth = np.arctan2(np.sin(poses[:, 2] - 0.1), np.cos(poses[:, 2] - 0.1))
    pen = 2.0 * ((poses[:, 0] - 3.1) ** 2 + (poses[:, 1] - 0.9) ** 2) + 3.0 * dth**2
    np.testing.assert_allclose(scored, got - pen, atol=1e-12)


def _densify_reference(
    points: np.ndarray, step: float, gap: float, max_gap: float, tol: float
) -> np.ndarray:
    """Points every ``step`` on joined segments, written out segment by segment."""
    out = [p for p in points]
    for i in range(len(points) - 1):
        a, b = points[i], points[i + 1]
        length = np.hypot(*(b - a))
        join = length < gap
        if not join and 1 <= i <= len(points) - 3 and length < max_gap and max_gap > gap:
            u = (b - a) / length
            p, q = points[i - 1] - a, points[i + 2] - b
            join = (
                abs(u[0] * p[1] - u[1] * p[0]) <= tol
                and abs(u[0] * q[1] - u[1] * q[0]) <= tol
                and u @ p < 0
                and u @ q > 0
            )
        if join:
            n = int(np.ceil(length / step))
            out += [a + j / n * (b - a) for j in range(n)]
    return np.array(out).reshape(-1, 2)


def test_densify_joins_near_neighbours_and_grazing_walls() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        k = int(rng.integers(0, 40))
        th = np.sort(rng.uniform(-1.5, 1.5, k))
        r = np.where(rng.random(k) < 0.4, 100.0, rng.uniform(20, 160, k))
        pts = np.stack([r * np.cos(th), r * np.sin(th)], 1)
        got = densify(pts, 0.5, 6.0, 20.0, 1.0)
        np.testing.assert_allclose(got, _densify_reference(pts, 0.5, 6.0, 20.0, 1.0))
    # a grazing wall: returns 10 cells apart on one line are joined only with max_gap
    wall = np.stack([np.arange(6) * 10.0, np.zeros(6)], 1)
    assert len(densify(wall, 0.5, 6.0)) == 6
    assert len(densify(wall, 0.5, 6.0, 20.0, 1.0)) == 6 + 3 * 20  # the 3 inner segments


def test_the_compiled_assessment_is_the_information_of_its_points() -> None:
    rng = np.random.default_rng(4)
    f = _field(rng)
    pose = np.array([3.0, 1.0, 0.0])
    # returns half a σ beside the wall y = 1 (on the field's slope, not in its valley)
    wall = np.stack([np.linspace(-1.5, 1.5, 80), np.full(80, 0.05)], 1)
    pts = wall + rng.normal(size=wall.shape) * 0.005
    floor = np.array([0.01, 0.01, 0.005])
    q = assess(f, pts, pose, 0.02, 30.0, floor)
    J, e, w, ok = jacobians(f.values, f.origin, f.res, f.sigma, pose, pts)
    n = int(ok.sum())
    assert q.points == n >= 6
    H = (J[ok] * w[ok, None]).T @ J[ok]
    s2 = max(float(np.sum(w[ok] * e[ok] ** 2)) / (n - 3), 0.02**2)
    np.testing.assert_allclose(q.cov, invert(H / (30.0 * s2)) + np.diag(floor**2), rtol=1e-9)
    # one wall: the direction along it carries (almost) no information
    assert q.sigma_weak > 10 * np.sqrt(q.cov[1, 1]) and abs(q.weak[0]) > 0.99
    # the profile bound only widens the covariance
    qb = assess(f, pts, pose, 0.02, 30.0, floor, (0.1, 0.05), 0.05)
    assert np.all(np.linalg.eigvalsh(qb.cov - q.cov) >= -1e-12)
    # too few points: no information at all
    assert np.array_equal(assess(f, pts[:3], pose, 0.02, 30.0, floor).cov, UNKNOWN)


def test_a_field_rebuilt_in_one_pass_is_the_splat_of_its_occupied_cells() -> None:
    """The compiled rebuild equals the reference: reset the window, splat the centres of its
    occupied cells (the rule of :func:`occupied`); cells outside the window stay."""
    rng = np.random.default_rng(5)
    for _ in range(20):
        n = int(rng.integers(8, 60))
        hits = rng.integers(0, 4, (n, n)).astype(np.int32) * (rng.random((n, n)) < 0.2)
        misses = rng.integers(0, 6, (n, n)).astype(np.int32)
        res, radius = float(rng.choice([0.05, 0.1])), int(rng.integers(1, 4))
        before = rng.random((n, n)).astype(np.float32)
        r0, c0 = (int(v) for v in rng.integers(0, n // 2, 2))
        r1, c1 = (int(v) for v in rng.integers(n // 2 + 1, n + 1, 2))
        got = before.copy()
        _refield(got, hits.astype(np.int32), misses, r0, r1, c0, c1, res, radius)
        want = before.copy()
        want[r0:r1, c0:c1] = radius * res
        rows, cols = np.nonzero(occupied(hits[r0:r1, c0:c1], misses[r0:r1, c0:c1]))
        splat(want, np.stack([cols + c0 + 0.5, rows + r0 + 0.5], axis=-1), res, radius)
        assert np.array_equal(got, want)
