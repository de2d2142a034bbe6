"""Line extraction from laser scans: split-and-merge with total-least-squares refit.

Nguyen et al. 2007 recommend split-and-merge for real-time SLAM. Per scan:

1. valid readings (a return below the maximum range) become points, in beam order;
2. the point sequence is cut at gaps (consecutive points farther apart than
   ``gap`` + ``gap_ratio`` × range);
3. each piece is split recursively at the point farthest from the chord through
   its ends while that distance exceeds ``split``;
4. each part is refitted by total least squares (principal axis), and adjacent
   parts that are collinear (normal angles within ``merge_angle``, offsets within
   ``merge_offset``) and close are merged and refitted;
5. segments shorter than ``min_length`` or with fewer than ``min_points`` points
   are dropped.

Each segment keeps its endpoints (projections of its first and last points on
the fitted line), its normal form (r ≥ 0, α), its point count and the RMS of
the orthogonal residuals. Everything runs in one numba kernel over the whole
log. Scans that yield no segment (too few valid points, all no-returns, clutter)
are counted, never an error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from evoslam.config import LineConfig
from evoslam.log import Log

Array = NDArray[np.float64]
# columns of the segment table
SCAN, X1, Y1, X2, Y2, R, ALPHA, NPTS, RESID = range(9)
N_COLS = 9


@numba.njit(cache=True)
def _fit(xs, ys, a, b):
    """TLS line through points a..b-1: (cx, cy, dx, dy, rms)."""
    n = b - a
    cx = 0.0
    cy = 0.0
    for i in range(a, b):
        cx += xs[i]
        cy += ys[i]
    cx /= n
    cy /= n
    sxx = 0.0
    syy = 0.0
    sxy = 0.0
    for i in range(a, b):
        dx = xs[i] - cx
        dy = ys[i] - cy
        sxx += dx * dx
        syy += dy * dy
        sxy += dx * dy
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # principal axis
    ux, uy = np.cos(theta), np.sin(theta)
    ss = 0.0
    for i in range(a, b):
        d = -(xs[i] - cx) * uy + (ys[i] - cy) * ux
        ss += d * d
    return cx, cy, ux, uy, np.sqrt(ss / n)


@numba.njit(cache=True)
def _split(xs, ys, a, b, thr, out_a, out_b, n_out):
    """Iterative end-point fit of points a..b-1 into parts appended to out_a/out_b."""
    stack_a = np.empty(b - a + 1, np.int64)
    stack_b = np.empty(b - a + 1, np.int64)
    top = 0
    stack_a[0], stack_b[0] = a, b
    top = 1
    while top > 0:
        top -= 1
        s, e = stack_a[top], stack_b[top]
        if e - s < 3:
            out_a[n_out], out_b[n_out] = s, e
            n_out += 1
            continue
        x0, y0, x1, y1 = xs[s], ys[s], xs[e - 1], ys[e - 1]
        dx, dy = x1 - x0, y1 - y0
        norm = np.hypot(dx, dy)
        best, at = -1.0, -1
        for i in range(s + 1, e - 1):
            if norm > 1e-12:
                d = abs((xs[i] - x0) * dy - (ys[i] - y0) * dx) / norm
            else:
                d = np.hypot(xs[i] - x0, ys[i] - y0)
            if d > best:
                best, at = d, i
        if best > thr:
            # process the first half first: push the second half below it
            stack_a[top], stack_b[top] = at, e
            top += 1
            stack_a[top], stack_b[top] = s, at + 1
            top += 1
        else:
            out_a[n_out], out_b[n_out] = s, e
            n_out += 1
    return n_out


@numba.njit(cache=True)
def _segment(xs, ys, a, b, scan, row):
    cx, cy, ux, uy, rms = _fit(xs, ys, a, b)
    t0 = (xs[a] - cx) * ux + (ys[a] - cy) * uy
    t1 = (xs[b - 1] - cx) * ux + (ys[b - 1] - cy) * uy
    row[SCAN] = scan
    row[X1], row[Y1] = cx + t0 * ux, cy + t0 * uy
    row[X2], row[Y2] = cx + t1 * ux, cy + t1 * uy
    nx, ny = -uy, ux
    r = cx * nx + cy * ny
    if r < 0:
        r, nx, ny = -r, -nx, -ny
    row[R] = r
    row[ALPHA] = np.arctan2(ny, nx)
    row[NPTS] = b - a
    row[RESID] = rms


@numba.njit(cache=True)
def _extract(ranges, angles, max_r, split, gap, gap_ratio, m_ang, m_off, min_pts, min_len, cap):
    """Segments of scans ``ranges`` (N, B) with beam angles ``angles`` (N, B), one row each."""
    n_scans, n_beams = ranges.shape
    out = np.empty((cap, N_COLS))
    n = 0
    xs = np.empty(n_beams)
    ys = np.empty(n_beams)
    rr = np.empty(n_beams)
    pa = np.empty(n_beams + 1, np.int64)
    pb = np.empty(n_beams + 1, np.int64)
    row = np.empty(N_COLS)
    prev = np.empty(N_COLS)
    for s in range(n_scans):
        k = 0
        for j in range(n_beams):
            r = ranges[s, j]
            if r > 0 and r < max_r:
                xs[k] = r * np.cos(angles[s, j])
                ys[k] = r * np.sin(angles[s, j])
                rr[k] = r
                k += 1
        start = 0
        have_prev = False
        prev_end = 0
        for i in range(1, k + 1):
            if i < k and np.hypot(xs[i] - xs[i - 1], ys[i] - ys[i - 1]) <= gap + gap_ratio * rr[i]:
                continue
            # points start..i-1 form a gap-free run
            if i - start >= min_pts:
                m = _split(xs, ys, start, i, split, pa, pb, 0)
                for q in range(m):
                    a, b = pa[q], pb[q]
                    if b - a < 2:
                        continue
                    _segment(xs, ys, a, b, s, row)
                    if (have_prev and prev_end == a + 1) or (have_prev and prev_end == a):
                        dal = abs(((row[ALPHA] - prev[ALPHA] + np.pi) % (2 * np.pi)) - np.pi)
                        if dal < m_ang and abs(row[R] - prev[R]) < m_off:
                            # collinear neighbours: merge and refit over both
                            a0 = int(prev[NPTS])
                            _segment(xs, ys, prev_end - a0, b, s, prev)
                            prev_end = b
                            continue
                    if have_prev:
                        n = _emit(prev, out, n, min_pts, min_len, cap)
                    prev[:] = row
                    prev_end = b
                    have_prev = True
            if have_prev:
                n = _emit(prev, out, n, min_pts, min_len, cap)
                have_prev = False
            start = i
    return out[:n]


@numba.njit(cache=True)
def _emit(seg, out, n, min_pts, min_len, cap):
    length = np.hypot(seg[X2] - seg[X1], seg[Y2] - seg[Y1])
    if seg[NPTS] >= min_pts and length >= min_len and n < cap:
        out[n, :] = seg
        n += 1
    return n


@dataclass
class Lines:
    """Segments of a whole log (M, 9): scan, x1, y1, x2, y2, r, α, points, residual."""

    table: Array
    n_scans: int

    def __len__(self) -> int:
        return len(self.table)

    def of_scan(self, i: int) -> Array:
        return self.table[self.table[:, SCAN] == i]

    @property
    def lengths(self) -> Array:
        t = self.table
        return np.hypot(t[:, X2] - t[:, X1], t[:, Y2] - t[:, Y1])

    @property
    def scans_without_lines(self) -> int:
        return self.n_scans - len(np.unique(self.table[:, SCAN]))


def extract_lines(log: Log, cfg: LineConfig | None = None) -> Lines:
    """Segments of every scan of ``log`` (laser frame)."""
    cfg = cfg or LineConfig()
    max_r = min(log.max_range, cfg.max_range or np.inf)
    cap = max(16, len(log) * max(4, log.n_beams // 4))
    # (N, B): each scan's own angles (shared ones broadcast), NaN padding never a return
    table = _extract(
        np.ascontiguousarray(log.ranges, dtype=np.float64),
        np.ascontiguousarray(log.angle_table(), dtype=np.float64),
        max_r,
        cfg.split,
        cfg.gap,
        cfg.gap_ratio,
        cfg.merge_angle,
        cfg.merge_offset,
        cfg.min_points,
        cfg.min_length,
        cap,
    )
    return Lines(table, len(log))
