"""ASCII floor plans: a text format for simulator worlds.

A plan file has a header of ``key: value`` lines, then a line ``plan:``, then
the plan itself, one text row per line. The top text row is the highest y.

Header (each key at most once; blank lines and lines starting with ``#``
are ignored in the header only)::

    name: thesis          world name (default: the file name without suffix)
    resolution: 0.05      output grid resolution [m] (default 0.05)
    cell: 0.5             metres per plan character, a multiple of resolution
                          (default 0.5)
    origin: 0,0           world x,y of the plan's lower-left corner (default 0,0)
    pillar: 0.15          radius of ``o`` pillars, half side of ``x`` boxes [m]
                          (default 0.15)
    heading: 0.0          start heading [rad] (default: towards the first waypoint
                          that differs from the start)
    route: S 1 2 A 1 S    labels in driving order, labels may repeat
                          (default: S, then every other label in ASCII order)
    path: 1,2 3.5,2 ...   waypoints in metres instead of labels and route
    sim.<field>: value    a per-world default of any SimConfig field,
                          e.g. ``sim.scan_every: 3``

Plan characters::

    #     wall: the whole character cell is occupied
    .     free
    o     free cell with a pillar (disc of radius ``pillar``) at its centre
    x     free cell with a box (square of half side ``pillar``) at its centre
    S     the start: a free cell; the robot starts at its centre
    other letters and digits
          free cells with named waypoints at their centres

Every plan row must have the same length. Errors name the file and line.
"""

from __future__ import annotations

import math
import string
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from evoslam.errors import InputError
from evoslam.sim.config import SimConfig
from evoslam.sim.world import World, add_circle, add_rectangle

_LABELS = set(string.ascii_letters + string.digits) - {"o", "x"}
_KEYS = {"name", "resolution", "cell", "origin", "pillar", "heading", "route", "path"}


def _floats(value: str, n: int | None, what: str, src: str, line: int) -> list[float]:
    try:
        vals = [float(v) for v in value.replace(",", " ").split()]
    except ValueError:
        raise InputError(f"expected {what}, got '{value}'", src, line) from None
    if n is not None and len(vals) != n:
        raise InputError(f"expected {what}, got '{value}'", src, line)
    return vals


def _header(lines: list[str], src: str) -> tuple[dict[str, tuple[str, int]], int]:
    """Header entries key -> (value, line number) and the index of the first plan line."""
    head: dict[str, tuple[str, int]] = {}
    for i, raw in enumerate(lines):
        text = raw.strip()
        if not text or text.startswith("#"):
            continue
        if text == "plan:":
            return head, i + 1
        key, sep, value = text.partition(":")
        key = key.strip()
        if not sep or not (key in _KEYS or key.startswith(("sim.", "route."))):
            raise InputError(
                f"expected 'key: value' with key one of {sorted(_KEYS)}, "
                f"route.<name> or sim.<field>, or 'plan:', got '{text}'",
                src,
                i + 1,
            )
        if key in head:
            raise InputError(f"'{key}' given twice (first on line {head[key][1]})", src, i + 1)
        head[key] = (value.strip(), i + 1)
    raise InputError(
        "no 'plan:' line: expected the plan after a line 'plan:'", src, len(lines) or None
    )


def _sim_defaults(head: dict[str, tuple[str, int]], src: str) -> dict[str, Any]:
    entries = {k[4:]: v for k, v in head.items() if k.startswith("sim.")}
    values = {k: v for k, (v, _) in entries.items()}
    try:
        cfg = SimConfig(**values)
    except ValidationError as err:
        first = err.errors()[0]
        key = str(first["loc"][0]) if first["loc"] else next(iter(entries))
        line = entries[key][1] if key in entries else None
        raise InputError(f"sim.{key}: {first['msg']}", src, line) from None
    return {k: getattr(cfg, k) for k in values}


def routes(head: dict[str, tuple[str, int]]) -> list[str]:
    """Names of the alternative routes a plan defines (``route.NAME: ...`` header lines)."""
    return sorted(k[6:] for k in head if k.startswith("route."))


def parse_plan(text: str, source: str = "<plan>", route: str | None = None) -> World:
    """Parse a floor plan (see the module docstring) into a :class:`World`.

    ``route`` picks one of the plan's named routes (``route.NAME``) instead of its
    ``route``; the world is then called ``NAME:route``.
    """
    lines = text.splitlines()
    head, start = _header(lines, source)
    if route is not None:
        if f"route.{route}" not in head:
            raise InputError(
                f"no route '{route}' in this plan (named routes: "
                f"{', '.join(routes(head)) or 'none'})",
                source,
            )
        head["route"] = head[f"route.{route}"]
        head.pop("path", None)

    def num(key: str, default: float) -> float:
        if key not in head:
            return default
        v = _floats(head[key][0], 1, f"one number for '{key}'", source, head[key][1])[0]
        if key != "heading" and v <= 0:
            raise InputError(f"expected a positive '{key}', got {v}", source, head[key][1])
        return v

    res, cell, pillar = num("resolution", 0.05), num("cell", 0.5), num("pillar", 0.15)
    k = round(cell / res)
    if k < 1 or abs(k * res - cell) > 1e-9 * cell:
        raise InputError(
            f"expected 'cell' to be a whole multiple of resolution {res}, got {cell}",
            source,
            head["cell"][1] if "cell" in head else None,
        )
    origin = (
        _floats(head["origin"][0], 2, "'origin: x,y'", source, head["origin"][1])
        if "origin" in head
        else [0.0, 0.0]
    )

    rows = [(i + 1, ln.rstrip()) for i, ln in enumerate(lines[start:], start)]
    # blank lines around the plan are ignored, inside it they are an error
    while rows and not rows[-1][1]:
        rows.pop()
    while rows and not rows[0][1]:
        rows.pop(0)
    if not rows:
        raise InputError(
            "the plan is empty: expected rows of '#', '.', 'o', 'x' and labels", source, start
        )
    width = len(rows[0][1])
    nr = len(rows)
    walls = np.zeros((nr, width), dtype=bool)
    labels: dict[str, tuple[float, float]] = {}
    items: list[tuple[str, float, float]] = []
    for r, (ln, row) in enumerate(rows):
        if not row:
            raise InputError("blank line inside the plan: expected a plan row", source, ln)
        if len(row) != width:
            raise InputError(
                f"plan row has {len(row)} characters, expected {width} like the first row",
                source,
                ln,
            )
        y = origin[1] + (nr - 1 - r + 0.5) * cell  # top text row = highest y
        for c, ch in enumerate(row):
            x = origin[0] + (c + 0.5) * cell
            if ch == "#":
                walls[nr - 1 - r, c] = True
            elif ch in "ox":
                items.append((ch, x, y))
            elif ch in _LABELS:
                if ch in labels:
                    raise InputError(f"label '{ch}' appears twice in the plan", source, ln)
                labels[ch] = (x, y)
            elif ch != ".":
                raise InputError(
                    f"unexpected character '{ch}' in column {c + 1}: expected "
                    "'#', '.', 'o', 'x' or a letter/digit label",
                    source,
                    ln,
                )

    # each plan character becomes a k × k block of grid cells
    occ = np.kron(walls, np.ones((k, k), dtype=bool))
    name = head["name"][0] if "name" in head else Path(source).stem
    if route is not None:
        name = f"{name}:{route}"
    world = World(
        occupied=occ,
        resolution=res,
        origin=np.array(origin),
        name=name,
        sim_defaults=_sim_defaults(head, source),
        routes=routes(head),
    )
    for ch, x, y in items:
        if ch == "o":
            add_circle(world, x, y, pillar)
        else:
            add_rectangle(world, x - pillar, y - pillar, x + pillar, y + pillar)

    world.waypoints = _waypoints(head, labels, source)
    if "heading" in head:
        world.start_heading = num("heading", 0.0)
    else:
        world.start_heading = initial_heading(world.waypoints)
    return world


def _waypoints(
    head: dict[str, tuple[str, int]], labels: dict[str, tuple[float, float]], src: str
) -> np.ndarray:
    if "path" in head and "route" in head:
        raise InputError("give either 'path' or 'route', not both", src, head["route"][1])
    if "path" in head:
        value, line = head["path"]
        v = _floats(value, None, "'path: x,y x,y ...'", src, line)
        if len(v) < 2 or len(v) % 2:
            raise InputError(f"expected 'path: x,y x,y ...', got '{value}'", src, line)
        return np.array(v).reshape(-1, 2)
    if "route" in head:
        value, line = head["route"]
        route = value.split()
        for lab in route:
            if lab not in labels:
                raise InputError(
                    f"route label '{lab}' is not in the plan (labels: {''.join(sorted(labels))})",
                    src,
                    line,
                )
    else:
        if labels and "S" not in labels:
            raise InputError("the plan has labels but no start 'S'", src, None)
        route = (["S"] if labels else []) + sorted(lab for lab in labels if lab != "S")
    return np.array([labels[lab] for lab in route], dtype=np.float64).reshape(-1, 2)


def initial_heading(waypoints: np.ndarray, eps: float = 1e-6) -> float:
    """Heading from the first waypoint towards the first one that differs from it (else 0)."""
    for p in waypoints[1:]:
        d = p - waypoints[0]
        if math.hypot(d[0], d[1]) > eps:
            return math.atan2(d[1], d[0])
    return 0.0


def load_plan(path: str | Path, route: str | None = None) -> World:
    """Read a floor plan file into a :class:`World` (``route``: one of its named routes)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"cannot read floor plan: {err}", p) from None
    return parse_plan(text, str(p), route)
