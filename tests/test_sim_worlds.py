"""Simulator worlds: grids and obstacles, floor plans and their errors, built-ins, images."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import evoslam.sim
from evoslam.errors import InputError
from evoslam.sim import (
    SimConfig,
    World,
    add_circle,
    add_points,
    add_rectangle,
    builtin_worlds,
    follow_path,
    load_world,
    makegrid,
    parse_plan,
    path_length,
    robotmove,
    simulate,
)

PLAN = """\
# a test plan
name: tiny
resolution: 0.1
cell: 0.5
pillar: 0.2
sim.range_sigma: 0.0
plan:
##########
#S.....1.#
#...o....#
#.2......#
##########
"""


def _min_wall_distance(world: World, xy: np.ndarray) -> np.ndarray:
    """Exact distance from each point to the nearest occupied cell square (windowed search)."""
    res = world.resolution
    reach = 0.6
    k = int(np.ceil(reach / res)) + 1
    out = np.full(len(xy), np.inf)
    rows, cols = world.world_to_cell(xy)
    for i, (p, r0, c0) in enumerate(zip(xy, rows, cols, strict=True)):
        rs = slice(max(r0 - k, 0), r0 + k + 1)
        cs = slice(max(c0 - k, 0), c0 + k + 1)
        rr, cc = np.nonzero(world.occupied[rs, cs])
        if rr.size == 0:
            continue
        x0 = world.origin[0] + (cc + cs.start) * res
        y0 = world.origin[1] + (rr + rs.start) * res
        dx = np.maximum(np.maximum(x0 - p[0], p[0] - x0 - res), 0.0)
        dy = np.maximum(np.maximum(y0 - p[1], p[1] - y0 - res), 0.0)
        out[i] = np.hypot(dx, dy).min()
    return out


# --- grids and obstacles -----------------------------------------------------------------------


def test_makegrid_has_border_walls_and_geometry():
    w = makegrid(4.0, 3.0, resolution=0.1, origin=(1.0, -2.0))
    assert w.shape == (30, 40) and w.width_m == pytest.approx(4.0)
    assert w.height_m == pytest.approx(3.0)
    assert w.occupied[0].all() and w.occupied[-1].all()
    assert w.occupied[:, 0].all() and w.occupied[:, -1].all()
    assert not w.occupied[1:-1, 1:-1].any()
    rows, cols = w.world_to_cell([[1.05, -1.95], [4.99, 0.99]])
    assert list(rows) == [0, 29] and list(cols) == [0, 39]
    assert np.allclose(w.cell_center(0, 0), [1.05, -1.95])


def test_obstacles_rasterise_where_expected():
    w = makegrid(5.0, 5.0, resolution=0.1, border=False)
    add_rectangle(w, 1.0, 1.0, 2.0, 3.0, filled=False)
    assert w.is_occupied([[1.05, 2.0], [1.5, 1.05]]).all()  # outline
    assert not w.is_occupied([[1.5, 2.0]]).any()  # hollow inside
    add_circle(w, 4.0, 4.0, 0.3)
    assert w.is_occupied([[4.0, 4.0], [4.25, 4.0]]).all()
    assert not w.is_occupied([[4.35, 4.0]]).any()
    add_points(w, [[3.0, 1.0]], radius=0.01)  # smaller than a cell: kept
    assert w.is_occupied([[3.0, 1.0]]).all()
    assert [o.kind for o in w.obstacles] == ["rectangle_outline", "circle", "circle"]


# --- floor plans -------------------------------------------------------------------------------


def test_plan_parses_geometry_labels_and_defaults():
    w = parse_plan(PLAN, "tiny.txt")
    assert w.name == "tiny" and w.resolution == 0.1
    assert w.shape == (25, 50)  # 5 rows x 10 chars of 0.5 m at 0.1 m
    # top text row = highest y: S is in text row 1 of 5, so its centre is y = (5 - 1 - 0.5) * 0.5
    assert np.allclose(w.waypoints, [[0.75, 1.75], [3.75, 1.75], [1.25, 0.75]])
    assert w.start_heading == pytest.approx(0.0)  # towards waypoint 1, straight +x
    assert w.is_occupied([[2.25, 1.25]]).all()  # the pillar 'o'
    assert not w.is_occupied([[2.25 + 0.24, 1.25]]).any()
    assert w.is_occupied([[0.1, 1.0], [4.9, 1.0], [2.0, 0.1], [2.0, 2.4]]).all()
    assert w.sim_defaults == {"range_sigma": 0.0}


def test_plan_path_header_and_route():
    text = PLAN.replace("plan:", "path: 0.75,1.75 3.75,1.75 3.75,0.75\nplan:")
    assert np.allclose(parse_plan(text).waypoints, [[0.75, 1.75], [3.75, 1.75], [3.75, 0.75]])
    text = PLAN.replace("plan:", "route: S 2 1 S\nheading: 1.5\nplan:")
    w = parse_plan(text)
    assert np.allclose(w.waypoints, [[0.75, 1.75], [1.25, 0.75], [3.75, 1.75], [0.75, 1.75]])
    assert w.start_heading == 1.5


@pytest.mark.parametrize(
    "edit, line, message",
    [
        (lambda t: t.replace("#S.....1.#", "#S.....1#"), 9, "expected 10"),
        (lambda t: t.replace("#...o....#", "#...o..?.#"), 10, "unexpected character '?'"),
        (lambda t: t.replace("#.2......#", "#.2....S.#"), 11, "label 'S' appears twice"),
        (lambda t: t.replace("pillar: 0.2", "pilar: 0.2"), 5, "expected 'key: value'"),
        (lambda t: t.replace("cell: 0.5", "cell: 0.55"), 4, "whole multiple"),
        (lambda t: t.replace("cell: 0.5", "cell: half"), 4, "one number for 'cell'"),
        (lambda t: t.replace("sim.range_sigma: 0.0", "sim.range_sigma: -1"), 6, "sim.range_sigma"),
        (lambda t: t.replace("sim.range_sigma: 0.0", "sim.rage_sigma: 1"), 6, "sim.rage_sigma"),
        (lambda t: t.replace("plan:", "route: S 1 Z\nplan:"), 7, "route label 'Z'"),
        (lambda t: t.replace("plan:", "path: 1,2 3\nplan:"), 7, "path: x,y"),
        (lambda t: t.replace("name: tiny", "name: tiny\nname: other"), 3, "given twice"),
        (lambda t: t.replace("#...o....#\n", "#...o....#\n\n"), 11, "blank line inside"),
    ],
)
def test_plan_errors_name_file_and_line(edit, line, message):
    with pytest.raises(InputError) as err:
        parse_plan(edit(PLAN), "bad.txt")
    assert err.value.path == "bad.txt"
    assert err.value.line == line
    assert message in str(err.value)
    assert str(err.value).startswith(f"bad.txt:{line}: ")


def test_plan_without_plan_line_is_an_error():
    with pytest.raises(InputError, match="no 'plan:' line"):
        parse_plan("name: x\nresolution: 0.05\n", "p.txt")


def test_readme_example_and_docstring_agree_with_the_parser(tmp_path):
    readme = Path(evoslam.sim.__file__).parent / "worlds" / "README.md"
    block = re.search(r"Example:\n\n```\n(.*?)```", readme.read_text(), re.S).group(1)
    path = tmp_path / "tiny.txt"
    path.write_text(block)
    w = load_world(str(path))
    assert w.name == "tiny" and len(w.waypoints) == 5
    simulate(w, seed=0)  # drives around its pillar without touching it


# --- loading -----------------------------------------------------------------------------------


def test_unknown_world_lists_builtin_names():
    with pytest.raises(InputError) as err:
        load_world("atlantis")
    for name in ("thesis", "loops"):
        assert name in str(err.value)
    assert {"thesis", "loops"} <= set(builtin_worlds())
    with pytest.raises(InputError, match="no such world file") as err:
        load_world("missing/plan.txt")
    assert err.value.path == "missing/plan.txt"


def test_malformed_plan_file_reports_its_path(tmp_path):
    path = tmp_path / "broken.txt"
    path.write_text(PLAN.replace("#.2......#", "#.2.....#"))
    with pytest.raises(InputError) as err:
        load_world(str(path))
    assert err.value.path == str(path) and err.value.line == 11


# --- built-in worlds ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def motions():
    cfg = SimConfig()
    out = {}
    for name in builtin_worlds():
        for spec in [name] + [f"{name}:{r}" for r in load_world(name).routes]:
            w = load_world(spec)
            out[spec] = (w, robotmove(w, w.waypoints, cfg, np.random.default_rng(0)))
    return out


def test_builtin_paths_are_collision_free(motions):
    for name, (w, m) in motions.items():
        d = _min_wall_distance(w, m.poses[:, :2])
        assert d.min() >= 0.2, f"{name}: {d.min():.3f} m at {m.poses[np.argmin(d), :2]}"


def test_robotmove_refuses_a_path_through_a_wall():
    w = makegrid(6.0, 4.0)
    add_rectangle(w, 2.9, 0.0, 3.1, 3.0)
    with pytest.raises(InputError, match="clearance"):
        robotmove(w, [[1.0, 1.0], [5.0, 1.0]], SimConfig(), np.random.default_rng(0))


def test_thesis_world_size_structure_and_path(motions):
    w, m = motions["thesis"]
    assert 20.0 <= w.width_m <= 30.0 and 15.0 <= w.height_m <= 30.0
    assert 100.0 <= m.length <= 150.0
    assert np.hypot(*(m.poses[-1, :2] - m.poses[0, :2])) < 1.0  # returns near its start
    assert sum(o.kind == "circle" for o in w.obstacles) >= 8  # scattered pillars
    # walls in both directions: interior wall runs of >= 3 m along x and along y
    run = round(3.0 / w.resolution)
    inner = w.occupied[5:-5, 5:-5]
    windows = np.lib.stride_tricks.sliding_window_view
    assert windows(inner, run, axis=1).all(-1).any()  # a horizontal wall
    assert windows(inner, run, axis=0).all(-1).any()  # a vertical wall


def _loop_closures(
    poses: np.ndarray,
    gap: float = 20.0,
    radius: float = 1.0,
    min_area: float = 20.0,
    separation: float = 5.0,
) -> list[np.ndarray]:
    """Places where the path returns within ``radius`` of a point passed more than ``gap``
    metres of path earlier, around a loop enclosing more than ``min_area`` m² (so driving
    back along a corridor is not a loop); closures closer than ``separation`` count once."""
    xy = poses[:, :2]
    s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(xy, axis=0).T))]
    places: list[np.ndarray] = []
    for i in range(0, len(xy), 5):
        for j in np.flatnonzero((s < s[i] - gap) & (np.hypot(*(xy - xy[i]).T) < radius)):
            loop = xy[j : i + 1]
            area = 0.5 * abs(
                np.dot(loop[:, 0], np.roll(loop[:, 1], -1))
                - np.dot(loop[:, 1], np.roll(loop[:, 0], -1))
            )
            if area > min_area:
                if all(np.hypot(*(xy[i] - p)) > separation for p in places):
                    places.append(xy[i])
                break
    return places


def test_loops_world_closes_at_least_three_loops(motions):
    w, m = motions["loops"]
    assert 40.0 <= w.width_m <= 60.0
    assert 250.0 <= m.length <= 400.0
    assert len(_loop_closures(m.poses)) >= 3


def test_loop_detector_ignores_driving_back_along_a_corridor(motions):
    _, m = motions["corridor"]
    assert _loop_closures(m.poses) == []


# --- image worlds ------------------------------------------------------------------------------


def _room_image() -> np.ndarray:
    """240 x 160 px room (12 m x 8 m at 0.05 m): border, an inner wall, a marker block."""
    img = np.full((160, 240), 255, dtype=np.uint8)
    img[:4], img[-4:], img[:, :4], img[:, -4:] = 0, 0, 0, 0
    img[40:160, 120:124] = 0  # wall from the bottom edge up to 2 m below the top
    img[10:20, 10:20] = 0  # marker near the image's top-left corner
    return img


def test_png_world_orientation_default_path_and_simulation(tmp_path):
    path = tmp_path / "room.png"
    Image.fromarray(_room_image()).save(path)
    w = load_world(str(path))
    assert w.name == "room" and w.resolution == 0.05 and w.shape == (160, 240)
    # the image's top row is the highest y: the marker sits at high y, low x
    assert w.is_occupied([[0.75, 8.0 - 0.75]]).all()
    assert not w.is_occupied([[0.75, 0.75]]).any()
    assert len(w.waypoints) >= 3
    again = load_world(str(path))
    assert np.array_equal(w.waypoints, again.waypoints)  # deterministic
    result = simulate(w, SimConfig(), seed=2)
    xy = result.truth[:, :2]
    assert _min_wall_distance(w, xy).min() >= 0.2
    assert path_length(xy) > 15.0
    assert (xy[:, 0] < 6.0).any() and (xy[:, 0] > 6.2).any()  # both halves of the room


def test_pgm_world_with_map_server_yaml(tmp_path):
    img = _room_image()
    img[60:80, 30:50] = 205  # unknown patch
    Image.fromarray(img).save(tmp_path / "map.pgm")
    (tmp_path / "map.yaml").write_text(
        "image: map.pgm\nresolution: 0.1\norigin: [-2.0, 3.0, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    for spec in (tmp_path / "map.pgm", tmp_path / "map.yaml"):
        w = load_world(str(spec), resolution=0.05)  # the YAML's resolution wins
        assert w.resolution == 0.1 and np.allclose(w.origin, [-2.0, 3.0])
        assert w.width_m == pytest.approx(24.0)
        assert w.unknown is not None and w.unknown.sum() == 400
        assert not w.occupied[w.unknown].any()
        rows, cols = w.world_to_cell(follow_path(w.waypoints, w.start_heading, SimConfig())[:, :2])
        assert not w.unknown[rows, cols].any()  # generated paths avoid unknown


def test_image_without_free_space_is_an_error(tmp_path):
    Image.fromarray(np.zeros((20, 20), dtype=np.uint8)).save(tmp_path / "black.png")
    with pytest.raises(InputError, match="no free space"):
        load_world(str(tmp_path / "black.png"))


def test_heading_of_generated_path_faces_first_waypoint(tmp_path):
    Image.fromarray(_room_image()).save(tmp_path / "r.png")
    w = load_world(str(tmp_path / "r.png"))
    d = w.waypoints[1] - w.waypoints[0]
    assert w.start_heading == pytest.approx(math.atan2(d[1], d[0]))


def test_named_routes_are_listed_loaded_and_checked(tmp_path):
    thesis = load_world("thesis")
    assert thesis.routes == ["hall", "lab", "offices"]
    lab = load_world("thesis:lab")
    assert lab.name == "thesis:lab" and lab.routes == thesis.routes
    assert len(lab.waypoints) == 12 and not np.array_equal(
        lab.waypoints[:12], thesis.waypoints[:12]
    )
    with pytest.raises(InputError, match=r"no route 'attic'.*hall, lab, offices"):
        load_world("thesis:attic")
    plan = tmp_path / "two.txt"
    plan.write_text("route: S 1 S\nroute.back: 1 S 1\nplan:\n#####\n#S.1#\n#####\n")
    assert load_world(plan).routes == ["back"]
    back = load_world(f"{plan}:back")
    np.testing.assert_allclose(back.waypoints[0], load_world(plan).waypoints[1])
    with pytest.raises(InputError, match="no route"):
        load_world(f"{plan}:front")
