"""Deterministic default paths through the free space of a world (for image worlds).

An image map carries no robot path, so :func:`default_path` makes one:

1. Safe space: free, known cells at least ``clearance`` from any occupied
   or unknown cell (and from the grid edge), on a planning grid of about ``plan_cell``
   metres; keep its largest 8-connected component.
2. Goals: in each ``spacing`` × ``spacing`` block, the safe cell farthest from
   obstacles (ties: lowest index).
3. Tour: start at the goal with the most clearance; repeatedly drive the
   shortest safe route (Dijkstra) to the nearest unvisited goal, until every
   goal is visited or the path exceeds ``max_length``; then return to the
   start, which closes loops for SLAM.
4. Waypoints: the goals, and between two goals the route's cell centres
   shortened by line of sight (a shortcut is taken only if every point on
   it, sampled every half cell, is safe).

Everything is a pure function of the grid: the same map gives the same path.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from evoslam.errors import InputError
from evoslam.sim.world import World

Array = NDArray[np.float64]


def _safe_grid(world: World, clearance: float, plan_cell: float):
    """Coarse safe mask, its block factor and its clearance (in metres)."""
    blocked = world.occupied.copy()
    if world.unknown is not None:
        blocked |= world.unknown
    # keep clear of unknown cells as of walls; the grid edge counts as a wall: pad first
    dist = ndimage.distance_transform_edt(np.pad(~blocked, 1, constant_values=False))
    dist = dist[1:-1, 1:-1] * world.resolution
    # distance between cell centres; subtract a cell diagonal to bound the true clearance
    ok = (dist - world.resolution * np.sqrt(2.0) >= clearance) & ~blocked
    f = max(1, round(plan_cell / world.resolution))
    nr, nc = ok.shape[0] // f, ok.shape[1] // f
    blocks = ok[: nr * f, : nc * f].reshape(nr, f, nc, f)
    safe = blocks.all(axis=(1, 3))
    clear = dist[: nr * f, : nc * f].reshape(nr, f, nc, f).min(axis=(1, 3))
    return safe, f, clear, ok


def _graph(mask: NDArray[np.bool_]):
    """Sparse 8-neighbour graph over the True cells of ``mask``; node ids = flat indices."""
    nr, nc = mask.shape
    idx = np.arange(nr * nc).reshape(nr, nc)
    rows, cols, wts = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        # cell (r, c) links to (r + dr, c + dc); dr >= 0
        ra, rb = slice(0, nr - dr), slice(dr, nr)
        ca, cb = slice(max(0, -dc), nc - max(0, dc)), slice(max(0, dc), nc - max(0, -dc))
        both = mask[ra, ca] & mask[rb, cb]
        rows.append(idx[ra, ca][both])
        cols.append(idx[rb, cb][both])
        wts.append(np.full(int(both.sum()), np.hypot(dr, dc)))
    r, c, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(wts)
    n = nr * nc
    return coo_matrix((np.r_[w, w], (np.r_[r, c], np.r_[c, r])), shape=(n, n)).tocsr()


def _route(pred: NDArray[np.intp], src: int, dst: int) -> list[int]:
    out = [dst]
    while out[-1] != src:
        out.append(int(pred[out[-1]]))
    return out[::-1]


def _line_of_sight(ok: NDArray[np.bool_], world: World, a: Array, b: Array) -> bool:
    n = max(2, int(np.ceil(np.hypot(*(b - a)) / (0.5 * world.resolution))) + 1)
    pts = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    rows, cols = world.world_to_cell(pts)
    inside = (rows >= 0) & (rows < ok.shape[0]) & (cols >= 0) & (cols < ok.shape[1])
    return bool(inside.all() and ok[rows, cols].all())


def default_path(
    world: World,
    clearance: float = 0.45,
    spacing: float = 3.0,
    max_length: float = 200.0,
    plan_cell: float = 0.2,
) -> Array:
    """Waypoints (K, 2) of a tour through the free space of ``world``; see the module docstring.

    Raises :class:`InputError` when no free space has the required clearance.
    """
    safe, f, clear, ok = _safe_grid(world, clearance, plan_cell)
    lab, n = ndimage.label(safe, structure=np.ones((3, 3)))
    if n == 0:
        raise InputError(
            f"world '{world.name}' has no free space {clearance} m from walls for "
            "a default path; give the path in a floor plan instead"
        )
    sizes = ndimage.sum(safe, lab, index=np.arange(1, n + 1))
    comp = lab == (1 + int(np.argmax(sizes)))
    score = np.where(comp, clear, -1.0)
    # one goal per spacing block: its cell with the most clearance
    b = max(1, round(spacing / (f * world.resolution)))
    goals = []
    for r0 in range(0, comp.shape[0], b):
        for c0 in range(0, comp.shape[1], b):
            blk = score[r0 : r0 + b, c0 : c0 + b]
            k = int(np.argmax(blk))
            if blk.flat[k] >= 0:
                goals.append((r0 + k // blk.shape[1]) * comp.shape[1] + c0 + k % blk.shape[1])
    start = int(np.argmax(score))
    graph = _graph(comp)
    step = f * world.resolution
    legs: list[list[int]] = []
    todo, length, here = set(goals) - {start}, 0.0, start
    near = 3.0 * spacing / step  # search locally first: large maps make full searches slow
    while todo and length < max_length:
        dist, pred = dijkstra(graph, indices=here, return_predecessors=True, limit=near)
        if not np.isfinite(dist[list(todo)]).any():
            dist, pred = dijkstra(graph, indices=here, return_predecessors=True)
        nxt = min(todo, key=lambda g: (dist[g], g))
        legs.append(_route(pred, here, nxt))
        length += dist[nxt] * step
        todo -= set(legs[-1])  # goals passed on the way count as visited
        here = nxt
    if here != start:
        _, pred = dijkstra(graph, indices=here, return_predecessors=True)
        legs.append(_route(pred, here, start))

    out = [world.origin + (np.array(divmod(start, comp.shape[1])[::-1]) + 0.5) * step]
    for leg in legs:
        rows, cols = np.divmod(np.array(leg), comp.shape[1])
        pts = world.origin + (np.stack([cols, rows], axis=-1) + 0.5) * step
        # shorten each leg by line of sight; the goals themselves stay waypoints
        i = 0
        while i < len(pts) - 1:
            j = i + 1
            while j + 1 < len(pts) and _line_of_sight(ok, world, pts[i], pts[j + 1]):
                j += 1
            out.append(pts[j])
            i = j
    return np.array(out)
