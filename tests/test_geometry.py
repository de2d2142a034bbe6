"""SE(2) pose algebra: group laws, integrate/increments round trip, alignment."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from evoslam import geometry as g

finite = st.floats(-50, 50, allow_nan=False)
poses = arrays(np.float64, (5, 3), elements=finite)


@given(poses, poses)
def test_compose_inverse_is_identity(a, b):
    np.testing.assert_allclose(g.compose(a, g.inverse(a)), np.zeros_like(a), atol=1e-9)
    back = g.compose(a, g.relative(a, b))
    np.testing.assert_allclose(back[:, :2], b[:, :2], atol=1e-8)
    np.testing.assert_allclose(g.wrap(back[:, 2] - b[:, 2]), 0, atol=1e-9)


def test_compose_known_value():
    a = np.array([1.0, 2.0, np.pi / 2])
    b = np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(g.compose(a, b), [1.0, 3.0, np.pi / 2], atol=1e-12)


def test_wrap_range():
    a = np.linspace(-20, 20, 1001)
    w = g.wrap(a)
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)


@settings(max_examples=50)
@given(arrays(np.float64, (2, 30, 3), elements=st.floats(-3, 3, allow_nan=False)))
def test_integrate_inverts_increments(path):
    rec = g.integrate(path[:, 0], g.increments(path))
    np.testing.assert_allclose(rec[..., :2], path[..., :2], atol=1e-8)
    np.testing.assert_allclose(g.wrap(rec[..., 2] - path[..., 2]), 0, atol=1e-9)


def test_align_recovers_transform():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-10, 10, (100, 3))
    T = np.array([3.0, -2.0, 0.7])
    moved = g.compose(T, pts)
    est = g.align_se2(pts, moved)
    np.testing.assert_allclose(est, T, atol=1e-9)


def test_quaternion_round_trip():
    th = np.linspace(-3.1, 3.1, 50)
    np.testing.assert_allclose(g.quaternion_to_yaw(g.yaw_to_quaternion(th)), th, atol=1e-12)


def test_single_pose_path_gives_the_array_path_bits():
    """compose/inverse of one pose take a float path (numpy's cos/sin of a float); it must give the
    broadcast path's bits, or a run fed scan by scan would drift from the batch run."""
    rng = np.random.default_rng(7)
    a = rng.normal(0, 50, (20000, 3))
    b = rng.normal(0, 5, (20000, 3))
    a[::97, 2] = np.pi
    a[::89, 2] = -np.pi
    b[::83] = 0.0
    whole_c, whole_i = g.compose(a, b), g.inverse(a)
    one_c = np.array([g.compose(p, q) for p, q in zip(a, b, strict=True)])
    one_i = np.array([g.inverse(p) for p in a])
    assert np.array_equal(whole_c, one_c) and np.array_equal(whole_i, one_i)
    # not finite: the array path, NaN through as before
    bad = np.array([1.0, 2.0, np.inf])
    with np.errstate(invalid="ignore"):
        assert np.isnan(g.compose(bad, b[0])[:2]).all()
        assert np.isnan(g.inverse(bad)).any()
