"""Line extraction on synthetic scans of known polygons, and degenerate scans."""

from __future__ import annotations

import numpy as np
import pytest

from evoslam.lines import ALPHA, NPTS, X1, X2, Y1, Y2, LineConfig, R, extract_lines
from evoslam.log import Log


def polygon_ranges(vertices: np.ndarray, angles: np.ndarray, max_range: float) -> np.ndarray:
    """Exact ranges from the origin to a polygon (the origin inside), beam by beam."""
    out = np.full(len(angles), max_range)
    d = np.stack([np.cos(angles), np.sin(angles)], -1)
    for a, b in zip(vertices, np.roll(vertices, -1, axis=0), strict=True):
        e = b - a
        den = d[:, 0] * e[1] - d[:, 1] * e[0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (a[0] * e[1] - a[1] * e[0]) / den
            u = (a[0] * d[:, 1] - a[1] * d[:, 0]) / den
        hit = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
        out = np.where(hit & (t < out), t, out)
    return out


def scan_log(ranges: np.ndarray, angles: np.ndarray, max_range: float) -> Log:
    n = len(ranges)
    return Log(
        times=np.arange(n, dtype=float),
        ranges=ranges,
        angles=angles,
        odom=np.zeros((n, 3)),
        max_range=max_range,
    )


ROOM = np.array([[-2.0, -1.5], [3.0, -1.5], [3.0, 2.5], [-2.0, 2.5]])  # walls of a room


@pytest.mark.parametrize("sigma", [0.0, 0.01])
def test_square_room_gives_its_walls(sigma):
    angles = np.radians(np.arange(-180, 180, 0.5))
    rng = np.random.default_rng(0)
    ranges = polygon_ranges(ROOM, angles, 20.0) + rng.normal(0, sigma, (5, len(angles)))
    lines = extract_lines(scan_log(ranges, angles, 20.0))
    for k in range(5):
        segs = lines.of_scan(k)
        # four walls; the wall cut by the ±180° seam may come out in two pieces
        assert 4 <= len(segs) <= 5
        # every true wall (normal form r, α) is matched by a segment
        true = [(1.5, -np.pi / 2), (3.0, 0.0), (2.5, np.pi / 2), (2.0, np.pi)]
        for r, a in true:
            da = np.abs(np.angle(np.exp(1j * (segs[:, ALPHA] - a))))
            ok = (da < 0.02) & (np.abs(segs[:, R] - r) < 0.02)
            assert ok.any(), (r, a)
        # endpoints lie near the room's corners or the seam, within 5 cm of the walls
        ends = np.concatenate([segs[:, [X1, Y1]], segs[:, [X2, Y2]]])
        dist = np.min(
            [
                np.abs(ends[:, 0] - 3.0),
                np.abs(ends[:, 0] + 2.0),
                np.abs(ends[:, 1] - 2.5),
                np.abs(ends[:, 1] + 1.5),
            ],
            axis=0,
        )
        assert np.all(dist < 0.05)
        assert segs[:, NPTS].sum() > 0.9 * len(angles)


def test_corner_endpoints_within_tolerance():
    # an L-shaped corner ahead: two walls meeting at (2, 1)
    angles = np.radians(np.arange(-90, 90.5, 0.5))
    poly = np.array([[-5.0, -5.0], [2.0, -5.0], [2.0, 1.0], [-5.0, 1.0]])
    ranges = polygon_ranges(poly, angles, 20.0)[None] + np.random.default_rng(1).normal(
        0, 0.01, (1, len(angles))
    )
    segs = extract_lines(scan_log(ranges, angles, 20.0)).of_scan(0)
    ends = np.concatenate([segs[:, [X1, Y1]], segs[:, [X2, Y2]]])
    assert np.min(np.hypot(*(ends - [2.0, 1.0]).T)) < 0.06


def test_degenerate_scans_yield_nothing_and_are_counted():
    angles = np.radians(np.arange(-90, 91, 1.0))
    ranges = np.full((4, len(angles)), 10.0)  # scan 0: all no-returns
    ranges[1, :] = 0.0  # scan 1: all invalid
    ranges[2, :] = 10.0
    ranges[2, 50:53] = 2.0  # scan 2: three points only
    rng = np.random.default_rng(2)
    ranges[3] = rng.uniform(0.5, 9.0, len(angles))  # scan 3: clutter
    lines = extract_lines(scan_log(ranges, angles, 10.0), LineConfig())
    assert len(lines.of_scan(0)) == len(lines.of_scan(1)) == len(lines.of_scan(2)) == 0
    assert lines.scans_without_lines >= 3
