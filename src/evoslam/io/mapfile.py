"""ROS map_server maps: PGM image + YAML metadata.

:class:`MapImage` holds the trinary image with row 0 = lowest y (the grid
convention); files are written top row = highest y, as map_server expects.
Values: 254 free, 0 occupied, 205 unknown.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from numpy.typing import NDArray
from PIL import Image, UnidentifiedImageError

from evoslam.errors import InputError
from evoslam.io.files import atomic_write_text, read_text, regular_file

FREE, OCCUPIED, UNKNOWN = 254, 0, 205
OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.196


@dataclass
class MapImage:
    """A trinary occupancy image: ``data`` uint8 (rows = y upward, cols = x)."""

    data: NDArray[np.uint8]
    resolution: float
    origin: NDArray[np.float64]  # world (x, y) of the lower-left corner of cell (0, 0)

    @classmethod
    def from_probability(
        cls,
        prob: NDArray[np.float64],
        known: NDArray[np.bool_],
        resolution: float,
        origin: NDArray[np.float64],
    ) -> MapImage:
        data = np.full(prob.shape, UNKNOWN, dtype=np.uint8)
        data[known & (prob > OCCUPIED_THRESH)] = OCCUPIED
        data[known & (prob < FREE_THRESH)] = FREE
        return cls(data, float(resolution), np.asarray(origin, dtype=np.float64)[:2])

    @property
    def occupied(self) -> NDArray[np.bool_]:
        return self.data == OCCUPIED

    def cell_centers(self, mask: NDArray[np.bool_]) -> NDArray[np.float64]:
        """World coordinates (K, 2) of the centres of the cells in ``mask``."""
        rows, cols = np.nonzero(mask)
        return self.origin + (np.stack([cols, rows], axis=-1) + 0.5) * self.resolution


def write_map(path_yaml: str | Path, image: MapImage) -> None:
    """Write ``NAME.pgm`` and ``NAME.yaml`` (map_server format) for ``path_yaml``."""
    path_yaml = Path(path_yaml)
    pgm = path_yaml.with_suffix(".pgm")
    tmp = pgm.with_name(f".{pgm.name}.tmp{os.getpid()}")
    Image.fromarray(np.flipud(image.data)).save(tmp, format="PPM")
    os.replace(tmp, pgm)
    meta = {
        "image": pgm.name,
        "resolution": float(image.resolution),
        "origin": [float(image.origin[0]), float(image.origin[1]), 0.0],
        "negate": 0,
        "occupied_thresh": OCCUPIED_THRESH,
        "free_thresh": FREE_THRESH,
        "mode": "trinary",
    }
    atomic_write_text(path_yaml, yaml.safe_dump(meta, sort_keys=False))


def read_map(path_yaml: str | Path) -> MapImage:
    """Read a map_server YAML and its image into a :class:`MapImage` (trinary)."""
    path_yaml = Path(path_yaml)
    try:
        meta = yaml.safe_load(read_text(path_yaml, "map YAML"))
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        what = " ".join(str(getattr(exc, "problem", None) or exc).split())  # one line
        raise InputError(
            f"not valid YAML ({what})", path_yaml, None if mark is None else mark.line + 1
        ) from None
    if not isinstance(meta, dict):
        raise InputError("expected a map_server YAML mapping", path_yaml)
    for key in ("image", "resolution", "origin"):
        if key not in meta:
            raise InputError(
                f"missing key {key!r} (map_server YAML needs image, resolution, origin)", path_yaml
            )

    def real(
        key: str,
        default: float | None = None,
        lo: float = -math.inf,
        hi: float = math.inf,
        open_lo: bool = False,
    ) -> float:
        v = meta.get(key, default)
        ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
        if ok:
            ok = (v > lo if open_lo else v >= lo) and v <= hi
        if not ok:
            span = f"{'(' if open_lo else '['}{lo:g}, {hi:g}]"
            raise InputError(f"{key} is {v!r}, expected a finite number in {span}", path_yaml)
        return float(v)

    res = real("resolution", lo=0.0, hi=1e3, open_lo=True)
    origin = meta["origin"]
    if (
        not isinstance(origin, list)
        or len(origin) not in (2, 3)
        or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            for v in origin
        )
    ):
        raise InputError(f"origin is {origin!r}, expected [x, y, yaw] (finite numbers)", path_yaml)
    negate = meta.get("negate", 0)
    if negate not in (0, 1) or isinstance(negate, float):
        raise InputError(f"negate is {negate!r}, expected 0 or 1", path_yaml)
    occ_t = real("occupied_thresh", OCCUPIED_THRESH, 0.0, 1.0)
    free_t = real("free_thresh", FREE_THRESH, 0.0, 1.0)
    if not isinstance(meta["image"], str) or not meta["image"]:
        raise InputError(f"image is {meta['image']!r}, expected a file name", path_yaml)
    img_path = path_yaml.parent / meta["image"]
    try:
        regular_file(img_path, "map image")
        raw = np.asarray(Image.open(img_path).convert("L"), dtype=np.float64) / 255.0
    except (UnidentifiedImageError, OSError, InputError) as exc:
        raise InputError(f"cannot read map image {img_path} ({exc})", path_yaml) from None
    occ = raw if negate else 1.0 - raw
    data = np.full(raw.shape, UNKNOWN, dtype=np.uint8)
    data[occ > occ_t] = OCCUPIED
    data[occ < free_t] = FREE
    return MapImage(np.flipud(data).copy(), res, np.asarray(origin[:2], dtype=np.float64))
