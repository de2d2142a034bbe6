"""Simulated worlds: an occupancy grid with a robot path (thesis ``makegrid``, ``obstacle``).

A :class:`World` is a boolean grid, row = y and column = x, row 0 the lowest
y, with ``origin`` the world coordinate of the lower-left corner of cell
(0, 0). :func:`makegrid` makes an empty world with border walls; the
``add_*`` functions (the thesis' ``obstacle``) draw shapes given in metres
into it, in place. A cell is drawn when its centre lies inside the shape;
shapes too small to contain a centre still mark the cell under them, so a
thin wall or a small pillar is never lost at coarse resolution.

Examples
--------
>>> w = makegrid(10.0, 6.0, resolution=0.1)
>>> add_rectangle(w, 2.0, 2.0, 3.0, 3.0)
>>> w.occupied.shape
(60, 100)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]


@dataclass(frozen=True)
class Obstacle:
    """Record of one drawn shape: ``kind`` and its parameters in metres."""

    kind: str
    params: tuple[float, ...]


@dataclass
class World:
    """A static 2D world for the simulator.

    Attributes
    ----------
    occupied : (rows, cols) bool grid, row = y (row 0 lowest), col = x
    resolution : cell size [m]
    origin : (2,) world coordinate of the lower-left corner of cell (0, 0)
    waypoints : (K, 2) the robot's path; waypoints[0] is the start position
    start_heading : robot heading at the start [rad]
    name : world name, used in log sources (``sim:<name>``)
    obstacles : shapes drawn with the ``add_*`` functions
    unknown : optional (rows, cols) mask of cells of unknown state (image
        maps); beams pass through them, generated paths avoid them
    routes : names of the plan's alternative routes (``load_world("NAME:ROUTE")``)
    sim_defaults : per-world :class:`~evoslam.sim.config.SimConfig` values
        that apply where the caller's configuration does not set a field
    """

    occupied: Mask
    resolution: float
    origin: Array = field(default_factory=lambda: np.zeros(2))
    waypoints: Array = field(default_factory=lambda: np.zeros((0, 2)))
    start_heading: float = 0.0
    name: str = "world"
    obstacles: list[Obstacle] = field(default_factory=list)
    unknown: Mask | None = None
    routes: list[str] = field(default_factory=list)
    sim_defaults: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.occupied = np.asarray(self.occupied, dtype=bool)
        self.origin = np.asarray(self.origin, dtype=np.float64).reshape(2)
        self.waypoints = np.asarray(self.waypoints, dtype=np.float64).reshape(-1, 2)
        if self.occupied.ndim != 2 or self.resolution <= 0:
            raise ValueError("occupied must be 2D and resolution positive")

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.occupied.shape[0]), int(self.occupied.shape[1]))

    @property
    def width_m(self) -> float:
        return self.occupied.shape[1] * self.resolution

    @property
    def height_m(self) -> float:
        return self.occupied.shape[0] * self.resolution

    def world_to_cell(self, xy: ArrayLike) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """(rows, cols) of the cells holding points (..., 2); index ``occupied`` with it.

        Indices are not clipped: use :meth:`in_bounds` for points off the grid.
        """
        p = np.asarray(xy, dtype=np.float64)
        g = np.floor((p - self.origin) / self.resolution).astype(np.intp)
        return g[..., 1], g[..., 0]

    def cell_center(self, rows: ArrayLike, cols: ArrayLike) -> Array:
        """World coordinates (..., 2) of the centres of cells (rows, cols)."""
        r = np.asarray(rows, dtype=np.float64)
        c = np.asarray(cols, dtype=np.float64)
        return np.stack(
            [
                self.origin[0] + (c + 0.5) * self.resolution,
                self.origin[1] + (r + 0.5) * self.resolution,
            ],
            axis=-1,
        )

    def in_bounds(self, xy: ArrayLike) -> Mask:
        rows, cols = self.world_to_cell(xy)
        return (rows >= 0) & (rows < self.shape[0]) & (cols >= 0) & (cols < self.shape[1])

    def is_occupied(self, xy: ArrayLike) -> Mask:
        """Occupancy at points (..., 2); points off the grid count as occupied."""
        rows, cols = self.world_to_cell(xy)
        inside = self.in_bounds(xy)
        out = np.ones(inside.shape, dtype=bool)
        out[inside] = self.occupied[rows[inside], cols[inside]]
        return out

    def clearance(self, xy: ArrayLike) -> Array:
        """Lower bound of the distance [m] from points (..., 2) to the nearest occupied cell.

        Exact distance to occupied cell centres (k-d tree over boundary cells)
        minus half a cell diagonal, which bounds the distance to the cell
        square from below. Points in an occupied cell or off the grid get 0.
        """
        from scipy.spatial import cKDTree  # local: only collision checks need it

        p = np.asarray(xy, dtype=np.float64)
        occ = self.occupied
        # only occupied cells touching free space can be nearest to a free point
        boundary = occ & ~ndimage.binary_erosion(occ, border_value=1)
        rows, cols = np.nonzero(boundary)
        if rows.size == 0:
            d = np.full(p.shape[:-1], np.inf)
        else:
            tree = cKDTree(self.cell_center(rows, cols))
            d, _ = tree.query(p.reshape(-1, 2))
            d = d.reshape(p.shape[:-1]) - self.resolution * np.sqrt(0.5)
        return np.where(self.is_occupied(p), 0.0, np.maximum(d, 0.0))


def makegrid(
    width_m: float,
    height_m: float,
    resolution: float = 0.05,
    origin: ArrayLike = (0.0, 0.0),
    border: bool = True,
    name: str = "grid",
) -> World:
    """An empty world of ``width_m`` × ``height_m`` metres with a one-cell border wall."""
    if width_m <= 0 or height_m <= 0 or resolution <= 0:
        raise ValueError("width, height and resolution must be positive")
    cols = round(width_m / resolution)
    rows = round(height_m / resolution)
    occ = np.zeros((rows, cols), dtype=bool)
    if border:
        occ[0, :] = occ[-1, :] = True
        occ[:, 0] = occ[:, -1] = True
    return World(occupied=occ, resolution=float(resolution), origin=np.asarray(origin), name=name)


def _window(world: World, x0: float, y0: float, x1: float, y1: float):
    """Row/col slices covering a metric box, and the centres of its cells."""
    res, (ox, oy) = world.resolution, world.origin
    nr, nc = world.shape
    c0 = max(int(np.floor((min(x0, x1) - ox) / res)) - 1, 0)
    c1 = min(int(np.ceil((max(x0, x1) - ox) / res)) + 1, nc)
    r0 = max(int(np.floor((min(y0, y1) - oy) / res)) - 1, 0)
    r1 = min(int(np.ceil((max(y0, y1) - oy) / res)) + 1, nr)
    xs = ox + (np.arange(c0, max(c1, c0)) + 0.5) * res
    ys = oy + (np.arange(r0, max(r1, r0)) + 0.5) * res
    return slice(r0, max(r1, r0)), slice(c0, max(c1, c0)), xs[None, :], ys[:, None]


def _mark(world: World, rs: slice, cs: slice, mask: Mask, x: float, y: float) -> None:
    """Set ``mask`` in the window; if it is empty, mark the cell under (x, y)."""
    if mask.any():
        world.occupied[rs, cs] |= mask
    elif world.in_bounds([x, y]):
        r, c = world.world_to_cell([x, y])
        world.occupied[r, c] = True


def add_rectangle(
    world: World,
    x0: float,
    y0: float,
    x1: float,
    y1: float,
    filled: bool = True,
    thickness: float | None = None,
) -> None:
    """Draw an axis-aligned rectangle; ``filled=False`` draws its outline only.

    The outline lies inside the rectangle and is ``thickness`` thick (default
    one cell).
    """
    xa, xb = sorted((x0, x1))
    ya, yb = sorted((y0, y1))
    rs, cs, xs, ys = _window(world, xa, ya, xb, yb)
    inside = (xs >= xa) & (xs <= xb) & (ys >= ya) & (ys <= yb)
    if not filled:
        t = world.resolution if thickness is None else thickness
        core = (xs > xa + t) & (xs < xb - t) & (ys > ya + t) & (ys < yb - t)
        inside &= ~core
    _mark(world, rs, cs, inside, 0.5 * (xa + xb), 0.5 * (ya + yb))
    world.obstacles.append(
        Obstacle("rectangle" if filled else "rectangle_outline", (xa, ya, xb, yb))
    )


def add_circle(world: World, cx: float, cy: float, r: float) -> None:
    """Draw a filled disc of radius ``r`` centred at (cx, cy)."""
    rs, cs, xs, ys = _window(world, cx - r, cy - r, cx + r, cy + r)
    _mark(world, rs, cs, (xs - cx) ** 2 + (ys - cy) ** 2 <= r * r, cx, cy)
    world.obstacles.append(Obstacle("circle", (cx, cy, r)))


def add_segment(
    world: World, x0: float, y0: float, x1: float, y1: float, thickness: float | None = None
) -> None:
    """Draw a wall from (x0, y0) to (x1, y1), ``thickness`` thick (default one cell).

    Cells within max(thickness, resolution)/2 of the segment are drawn: at
    least one cell per column (or row), so the wall is 8-connected and no
    beam slips through it.
    """
    t = world.resolution if thickness is None else max(thickness, world.resolution)
    h = 0.5 * t
    rs, cs, xs, ys = _window(
        world, min(x0, x1) - h, min(y0, y1) - h, max(x0, x1) + h, max(y0, y1) + h
    )
    dx, dy = x1 - x0, y1 - y0
    L2 = dx * dx + dy * dy
    u = (
        np.zeros_like(xs * ys)
        if L2 == 0
        else np.clip(((xs - x0) * dx + (ys - y0) * dy) / L2, 0.0, 1.0)
    )
    d2 = (xs - x0 - u * dx) ** 2 + (ys - y0 - u * dy) ** 2
    _mark(world, rs, cs, d2 <= h * h + 1e-12, x0, y0)
    world.obstacles.append(Obstacle("segment", (x0, y0, x1, y1, t)))


def add_points(world: World, xy: ArrayLike, radius: float = 0.1, square: bool = False) -> None:
    """Point obstacles at (K, 2) positions: pillars (discs) or boxes (``square=True``)."""
    for x, y in np.asarray(xy, dtype=np.float64).reshape(-1, 2):
        if square:
            add_rectangle(world, x - radius, y - radius, x + radius, y + radius)
        else:
            add_circle(world, float(x), float(y), radius)
