"""``evoslam simulate``: write a simulated log with its ground truth.

Files: ``log.clf`` (ODOM + FLASER, CARMEN; ROBOTLASER1 lines instead when the
beams are not FLASER's, e.g. with ``interlace`` > 1), ``truth.tum`` (true pose at every
scan), ``truth_map.pgm`` + ``truth_map.yaml`` (the world's occupancy, map_server
format) and ``world.png`` (world, obstacles, true path, odometry). The same
world, settings and seed give byte-identical files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from evoslam.config import load_config
from evoslam.io.carmen_writer import write_carmen
from evoslam.io.mapfile import FREE, OCCUPIED, MapImage, write_map
from evoslam.io.trajectory import write_tum

# the truth files the simulator writes beside its log; ``evoslam run`` and ``eval`` find them there
TRUTH_TRAJECTORY = "truth.tum"
TRUTH_MAP = "truth_map.yaml"


def truth_map(world) -> MapImage:
    """The true map of a simulated world: every cell known, occupied or free."""
    occ = np.where(world.occupied, OCCUPIED, FREE).astype(np.uint8)
    return MapImage(occ, world.resolution, np.asarray(world.origin))


def write_simulation(
    folder: Path, world: str, seed: int, config: Path | None = None, make_dir: bool = False
):
    """Simulate ``world`` (built-in name or file) with ``seed`` and write its files."""
    from evoslam.plots import plot_world
    from evoslam.sim import SimConfig, load_world, simulate

    w = load_world(world)
    cfg = load_config(SimConfig, config) if config is not None else None
    res = simulate(w, cfg, seed)
    if make_dir:
        folder.mkdir(parents=True, exist_ok=False)
    write_carmen(
        folder / "log.clf",
        res.log,
        odometry=True,
        header=f"simulated by evoslam: world {w.name}, seed {seed}",
    )
    write_tum(folder / TRUTH_TRAJECTORY, res.log.times, res.truth)
    write_map(folder / TRUTH_MAP, truth_map(w))
    plot_world(
        folder / "world.png",
        w.occupied,
        w.resolution,
        np.asarray(w.origin),
        res.truth,
        res.log.odom,
        np.asarray(w.waypoints),
        title=f"world {w.name}: true path (green), odometry (red)",
    )
    return res
