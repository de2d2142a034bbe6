"""Load a world by name or file: built-in floor plans, ``.txt`` plans, PGM/PNG maps.

:func:`load_world` accepts

- a built-in name (:func:`builtin_worlds`: the plans in ``sim/worlds/``);
- a floor plan ``*.txt`` (format: :mod:`evoslam.sim.plan`);
- a map image ``*.pgm`` / ``*.png``, or a ROS map_server ``*.yaml`` naming one.

Images are read top row = highest y. With a map_server YAML (the ``.yaml``
given, or a sidecar with the image's name and suffix ``.yaml``) its
``resolution`` and ``origin`` (x, y; yaw must be 0) are used and a pixel p
is occupied when its occupancy (255 − p)/255 (p/255 with ``negate: 1``)
exceeds ``occupied_thresh`` (default 0.65); occupancies between
``free_thresh`` (default 0.196) and ``occupied_thresh`` are unknown (beams
pass, generated paths avoid them). Without a YAML, pixels < 128 are
occupied, the resolution is the ``resolution`` argument (default 0.05 m)
and the origin is (0, 0). An image carries no path: one is generated
deterministically through its free space (:func:`evoslam.sim.paths.default_path`).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np

from evoslam.errors import InputError
from evoslam.sim.paths import default_path
from evoslam.sim.plan import initial_heading, load_plan, parse_plan
from evoslam.sim.world import World

_IMAGE_SUFFIXES = {".pgm", ".png"}


def _worlds_dir():
    return resources.files("evoslam.sim") / "worlds"


def builtin_worlds() -> list[str]:
    """Names of the built-in worlds (sorted)."""
    return sorted(p.name[:-4] for p in _worlds_dir().iterdir() if p.name.endswith(".txt"))


def load_world(spec: str | Path, resolution: float | None = None) -> World:
    """A world from a built-in name, a floor plan, a map image or a map_server YAML.

    ``NAME:ROUTE`` (a built-in world or a plan file, then a colon) drives one of the
    plan's named routes. ``resolution`` applies to images without a YAML only.
    """
    s = str(spec)
    route = None
    base, sep, tail = s.rpartition(":")
    if sep and tail and (base in builtin_worlds() or base.lower().endswith(".txt")):
        s, route = base, tail
    if s in builtin_worlds():
        ref = _worlds_dir() / f"{s}.txt"
        return parse_plan(ref.read_text(encoding="utf-8"), str(ref), route)
    p = Path(s)
    suffix = p.suffix.lower()
    if suffix in _IMAGE_SUFFIXES | {".txt", ".yaml", ".yml"} and not p.is_file():
        raise InputError(f"no such world file (built-in worlds: {', '.join(builtin_worlds())})", p)
    if suffix == ".txt":
        return load_plan(p, route)
    if suffix in _IMAGE_SUFFIXES | {".yaml", ".yml"}:
        return load_image(p, resolution)
    raise InputError(
        f"unknown world '{s}': expected a built-in world "
        f"({', '.join(builtin_worlds())}) or an existing .txt floor plan, "
        ".pgm/.png image or map_server .yaml file"
    )


def read_map_yaml(path: Path) -> dict[str, str]:
    """The ``key: value`` lines of a map_server YAML (flat, as map_server writes them).

    Parsed by hand: the format is six flat keys and the project declares no YAML library.
    """
    out: dict[str, str] = {}
    for i, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        text = raw.split("#", 1)[0].strip()
        if not text:
            continue
        key, sep, value = text.partition(":")
        if not sep:
            raise InputError(f"expected 'key: value', got '{text}'", path, i)
        out[key.strip()] = value.strip().strip("'\"")
    return out


def _yaml_float(meta: dict[str, str], key: str, default: float, path: Path) -> float:
    try:
        return float(meta.get(key, default))
    except ValueError:
        raise InputError(f"expected a number for '{key}', got '{meta[key]}'", path) from None


def load_image(path: str | Path, resolution: float | None = None) -> World:
    """A world from a PGM/PNG map (or the map_server YAML naming one); see the module docstring."""
    from PIL import Image  # local: only image worlds need pillow

    p = Path(path)
    meta: dict[str, str] = {}
    yaml_path = None
    if p.suffix.lower() in (".yaml", ".yml"):
        yaml_path = p
        meta = read_map_yaml(p)
        if "image" not in meta:
            raise InputError("expected an 'image:' key naming the map image", p)
        p = (yaml_path.parent / meta["image"]).resolve()
    elif p.with_suffix(".yaml").is_file():
        yaml_path = p.with_suffix(".yaml")
        meta = read_map_yaml(yaml_path)
    try:
        with Image.open(p) as im:
            pix = np.asarray(im.convert("L"), dtype=np.float64)
    except OSError as err:
        raise InputError(f"cannot read map image: {err}", p) from None
    pix = pix[::-1]  # image top row = highest y; grid row 0 = lowest y
    origin = np.zeros(2)
    unknown = None
    if yaml_path is not None:
        res = _yaml_float(meta, "resolution", 0.0, yaml_path)
        if res <= 0:
            raise InputError("expected a positive 'resolution'", yaml_path)
        vals = meta.get("origin", "[0, 0, 0]").strip("[]").split(",")
        try:
            ox, oy, yaw = (float(v) for v in vals)
        except ValueError:
            raise InputError(
                f"expected 'origin: [x, y, yaw]', got '{meta['origin']}'", yaml_path
            ) from None
        if abs(yaw) > 1e-9:
            raise InputError(
                f"rotated maps are not supported: expected origin yaw 0, got {yaw}", yaml_path
            )
        origin = np.array([ox, oy])
        occ_t = _yaml_float(meta, "occupied_thresh", 0.65, yaml_path)
        free_t = _yaml_float(meta, "free_thresh", 0.196, yaml_path)
        negate = meta.get("negate", "0").strip().lower() in ("1", "true")
        occupancy = pix / 255.0 if negate else (255.0 - pix) / 255.0
        occupied = occupancy > occ_t
        unknown = ~occupied & (occupancy >= free_t)
    else:
        res = 0.05 if resolution is None else float(resolution)
        occupied = pix < 128
    world = World(occupied=occupied, resolution=res, origin=origin, name=p.stem, unknown=unknown)
    world.waypoints = default_path(world)
    world.start_heading = initial_heading(world.waypoints)
    return world
