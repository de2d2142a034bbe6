"""map_server PGM + YAML round trip, orientation and the grid's extent."""

from __future__ import annotations

import numpy as np
import yaml
from PIL import Image

from evoslam.config import GridConfig
from evoslam.grid.occupancy import OccupancyGrid
from evoslam.io.mapfile import FREE, OCCUPIED, UNKNOWN, MapImage, read_map, write_map
from evoslam.log import Log


def test_round_trip_and_top_row_is_highest_y(tmp_path):
    data = np.full((5, 7), UNKNOWN, np.uint8)
    data[0, 0] = OCCUPIED  # lowest y, lowest x
    data[4, 6] = FREE
    img = MapImage(data, 0.05, np.array([555.0, -3.0]))
    write_map(tmp_path / "m.yaml", img)
    meta = yaml.safe_load((tmp_path / "m.yaml").read_text())
    assert meta["image"] == "m.pgm" and meta["origin"] == [555.0, -3.0, 0.0]
    assert {"resolution", "negate", "occupied_thresh", "free_thresh"} <= set(meta)
    raw = np.asarray(Image.open(tmp_path / "m.pgm"))
    assert raw[-1, 0] == OCCUPIED and raw[0, -1] == FREE
    back = read_map(tmp_path / "m.yaml")
    np.testing.assert_array_equal(back.data, data)
    assert back.resolution == 0.05


def test_grid_sized_from_far_data_marks_wall():
    # robot near x = 555 m facing a wall 2 m ahead; beams straight along x
    n = 20
    log = Log(
        times=np.arange(n, dtype=float),
        ranges=np.full((n, 3), 2.0),
        angles=np.array([-0.01, 0.0, 0.01]),
        odom=np.tile([555.0, 0.0, 0.0], (n, 1)),
        max_range=10.0,
    )
    cfg = GridConfig(resolution=0.05)
    grid = OccupancyGrid.from_log(log, log.odom, cfg)
    assert grid.hits.shape[1] < 200  # not sized from the origin
    img = grid.to_image(cfg)
    wall = img.cell_centers(img.occupied)
    assert np.all(np.abs(wall[:, 0] - 557.0) < 0.06)
    free = img.cell_centers(img.data == FREE)
    assert free[:, 0].min() < 555.1 and free[:, 0].max() < 557.0
