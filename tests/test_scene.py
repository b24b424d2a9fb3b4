"""Scene loading (docs/reference.md): strict validation, image maps, shipped scenes."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from hfmpc.common.errors import InputError
from hfmpc.common.grid import build_domain
from hfmpc.common.png import write_png
from hfmpc.common.scene import load_scene
from scene_texts import UNIT, UNIT_BLOCK, UNIT_LOW_BOX, UNIT_SCENE, scene_text

SCENES = Path(__file__).resolve().parents[1] / "scenes"


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def load_text(tmp_path: Path, text: str):
    return load_scene(write(tmp_path, text))


def error_of(tmp_path: Path, text: str) -> InputError:
    with pytest.raises(InputError) as info:
        load_text(tmp_path, text)
    return info.value


def test_base_scene_loads_every_field(tmp_path):
    path = write(tmp_path, UNIT_SCENE)
    s = load_scene(path)
    assert s.name == "unit" and s.resolution == 0.1 and s.timeout_s == 60.0
    np.testing.assert_array_equal(s.workspace_min, [0, -1, 0])
    np.testing.assert_array_equal(s.workspace_max, [4, 1, 2])
    assert s.vehicle.inflation == pytest.approx(0.15)
    np.testing.assert_array_equal(s.goal.center, [3.5, 0, 1])
    assert s.goal.radius == 0.3
    assert s.obstacle_names == ("block", "obstacle-1")
    np.testing.assert_array_equal(s.obstacles_lo, [[1.5, -1, 0], [2.5, 0.4, 0]])
    np.testing.assert_array_equal(s.obstacles_hi, [[2, 0.2, 2], [2.8, 1, 1.2]])
    np.testing.assert_array_equal(s.starts, [[0.5, 0, 1], [0.5, 0.5, 0.5]])
    assert [p.name for p in s.passages] == ["gap"]
    np.testing.assert_array_equal(s.passages[0].box_max, [2, 1, 2])
    assert s.image is None and s.goal_pixels_xy.shape == (0, 2, 2)
    assert s.content_hash == hashlib.sha256(path.read_bytes()).hexdigest()
    assert s.source == path.resolve()
    with pytest.raises(ValueError):
        s.obstacles_lo[0, 0] = 9.0     # loaded arrays are read-only


def test_episode_timeout_and_integer_numbers(tmp_path):
    s = load_text(tmp_path, scene_text(grid={"resolution": 1}, episode={"timeout_s": 400}))
    assert s.timeout_s == 400.0 and s.resolution == 1.0 and isinstance(s.resolution, float)


def test_content_hash_changes_with_the_text(tmp_path):
    a = load_text(tmp_path, UNIT_SCENE)
    b = load_text(tmp_path, UNIT_SCENE + "# comment\n")
    assert a.content_hash != b.content_hash


def low_box(**changes) -> list[dict]:
    """The unit scene's obstacles with its second (the low box) changed."""
    return [UNIT_BLOCK, {**UNIT_LOW_BOX, **changes}]


INF, NAN = float("inf"), float("nan")
GAP = UNIT["passages"][0]


@pytest.mark.parametrize("text, field, reason", [
    ("schema = 1\nname = [", "scene", "malformed TOML"),
    (UNIT_SCENE + "[workspace]\nmin = [0.0, 0.0, 0.0]\n", "scene", "malformed TOML"),
    (scene_text(obstacles=[{**UNIT_BLOCK, "mni": [0, 0, 0]}, UNIT_LOW_BOX]), "obstacle[0].mni", "unknown key"),
    (scene_text(obstacles=low_box(mni=1)), "obstacle[1].mni", "unknown key"),
    (scene_text(colour=3), "colour", "unknown key"),
    (scene_text(passages=[{**GAP, "colour": 3}]), "passage[0].colour", "unknown key"),
    (scene_text(goal={"radious": 1}), "goal.radious", "unknown key"),
    (scene_text(schema=2), "schema", "integer 1"),
    (scene_text(schema=True), "schema", "integer 1"),
    (scene_text(schema=1.0), "schema", "integer 1"),
    (scene_text(schema=None), "schema", "integer 1"),
    (scene_text(name=3), "name", "string"),
    (scene_text(grid={"resolution": "0.1"}), "grid.resolution", "number"),
    (scene_text(grid={"resolution": True}), "grid.resolution", "number"),
    (scene_text(grid={"resolution": NAN}), "grid.resolution", "finite"),
    (scene_text(grid={"resolution": -0.1}), "grid.resolution", "> 0"),
    (scene_text(grid={"resolution": 0}), "grid.resolution", "> 0"),
    (scene_text(vehicle={"safety_margin": -0.05}), "vehicle.safety_margin", ">= 0"),
    (scene_text(vehicle={"body_radius": INF}), "vehicle.body_radius", "finite"),
    (scene_text(vehicle={"body_radius": None}), "vehicle.body_radius", "missing"),
    (scene_text(goal={"center": [3.5, 0.0]}), "goal.center", "3 numbers"),
    (scene_text(goal={"center": [3.5, 0.0, "1"]}), "goal.center", "3 numbers"),
    (scene_text(goal={"center": 3.5}), "goal.center", "3 numbers"),
    (scene_text(obstacles=low_box(min=[2.5, NAN, 0.0])), "obstacle[1].min", "finite"),
    (scene_text(obstacles=low_box(max=[2.8, 1.0, -INF])), "obstacle[1].max", "finite"),
    (scene_text(obstacles=low_box(max=[2.8, 0.4, 1.2])), "obstacle[1].max", "min < max"),
    (scene_text(workspace={"max": [4.0, 1.0, 0.0]}), "workspace.max", "min < max"),
    (scene_text(obstacles=UNIT_LOW_BOX), "obstacle", "array of tables"),
    (scene_text(workspace=None), "workspace", "missing"),
    (scene_text(vehicle=3), "vehicle", "table"),
    (scene_text(passages=[GAP, {"name": "gap", "box_min": [0.0, 0.0, 0.0], "box_max": [1.0, 1.0, 1.0]}]),
     "passage[1].name", "duplicate"),
    (scene_text(goal={"center": [4.5, 0.0, 1.0]}), "goal.center", "outside the workspace"),
    (scene_text(goal={"center": [1.8, -0.5, 1.0]}), "goal.center", "'block'"),
    (scene_text(goal={"center": [2.1, -0.5, 1.0]}), "goal.center", "inflated obstacle"),
    (scene_text(starts=[[0.5, 0.0, 1.0], [0.5, 1.5, 0.5]]), "start[1].position", "outside the workspace"),
    (scene_text(starts=[[0.5, 0.0, 1.0], [0.5, 0.5]]), "start[1].position", "3 numbers"),
    (scene_text(starts=[[0.5, 0.0, 1.0], {"pos": [0.5, 0.5, 0.5]}]), "start[1].pos", "unknown key"),
])
def test_invalid_scenes_name_the_key(tmp_path, text, field, reason):
    err = error_of(tmp_path, text)
    assert err.field == field, str(err)
    assert reason in str(err)


def test_goal_error_names_the_goal_point(tmp_path):
    err = error_of(tmp_path, scene_text(goal={"center": [2.1, -0.5, 1.0]}))
    assert err.value == [2.1, -0.5, 1.0] and "block" in err.reason


def test_unreadable_files_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="cannot read") as info:
        load_scene(tmp_path / "missing.toml")
    assert info.value.field == "scene"
    with pytest.raises(InputError, match="cannot read"):
        load_scene(tmp_path)
    (tmp_path / "latin.toml").write_bytes(b'name = "\xe9"\n')
    with pytest.raises(InputError, match="UTF-8"):
        load_scene(tmp_path / "latin.toml")


# --------------------------------------------------------------------------------------------------- image maps

IMAGE = {
    "schema": 1,
    "name": "img",
    "vehicle": {"body_radius": 0.1, "safety_margin": 0.05},
    "grid": {"resolution": 0.1},
    "goal": {"center": [2.25, 0.45, 1.0], "radius": 0.2},
    "image": {"path": "map.png", "meters_per_pixel": 0.3, "origin": [0.0, -0.6], "z": [0.0, 2.0]},
    "starts": [[0.45, -0.15, 1.0]],
}
IMAGE_SCENE = scene_text(IMAGE)


def _map() -> np.ndarray:
    grey = np.full((6, 9), 128, dtype=np.uint8)      # 2.7 m x 1.8 m
    grey[2:6, 3] = 0          # a wall from the bottom, open at the top rows
    grey[0:2, 5:7] = 0        # a block at the top
    grey[3, 7] = 255          # goal pixel
    return grey


def test_image_map_boxes_cover_exactly_the_obstacle_pixels(tmp_path):
    grey = _map()
    write_png(tmp_path / "map.png", grey)
    s = load_text(tmp_path, IMAGE_SCENE)
    np.testing.assert_allclose(s.workspace_min, [0.0, -0.6, 0.0])
    np.testing.assert_allclose(s.workspace_max, [2.7, 1.2, 2.0])
    assert s.image.pixels.shape == (6, 9) and s.image.meters_per_pixel == 0.3
    assert len(s.obstacles_lo) == 2
    # rasterise the boxes back: pixel (r, c) centre is covered iff it is an obstacle pixel
    cols, rows = np.meshgrid(np.arange(9), np.arange(6))
    cx, cy = 0.0 + 0.3 * (cols + 0.5), -0.6 + 0.3 * (6 - rows - 0.5)
    covered = np.zeros((6, 9), dtype=bool)
    for lo, hi in zip(s.obstacles_lo, s.obstacles_hi):
        covered |= (cx > lo[0]) & (cx < hi[0]) & (cy > lo[1]) & (cy < hi[1])
        assert lo[2] == 0.0 and hi[2] == 2.0
    np.testing.assert_array_equal(covered, grey == 0)
    np.testing.assert_allclose(s.goal_pixels_xy, [[[2.1, 0.0], [2.4, 0.3]]])
    png_bytes = (tmp_path / "map.png").read_bytes()
    toml_bytes = (tmp_path / "s.toml").read_bytes()
    assert s.content_hash == hashlib.sha256(toml_bytes + png_bytes).hexdigest()


def test_image_goal_pixels_become_goal_voxels(tmp_path):
    write_png(tmp_path / "map.png", _map())
    d = build_domain(load_text(tmp_path, IMAGE_SCENE))
    c = [d.grid.axis_centers(a) for a in range(3)]
    over_pixel = ((c[0] >= 2.1) & (c[0] < 2.4))[:, None, None] & ((c[1] >= 0.0) & (c[1] < 0.3))[None, :, None]
    over_pixel = np.broadcast_to(over_pixel, d.grid.shape)
    assert np.all(d.goal[over_pixel & ~d.unsafe])
    assert np.count_nonzero(d.goal & over_pixel) > np.count_nonzero(d.goal & ~over_pixel)


def test_colour_image_converts_to_grey(tmp_path):
    grey = _map()
    rgb = np.stack([grey] * 3, axis=-1)
    rgb[grey == 128] = (200, 30, 90)                # any colour that is neither black nor white is free
    write_png(tmp_path / "map.png", rgb)
    s = load_text(tmp_path, IMAGE_SCENE)
    assert len(s.obstacles_lo) == 2 and len(s.goal_pixels_xy) == 1


def test_image_workspace_is_intersected_with_the_given_workspace(tmp_path):
    write_png(tmp_path / "map.png", _map())
    s = load_text(tmp_path, scene_text(IMAGE, workspace={"min": [-5.0, -0.3, 0.5], "max": [2.6, 5.0, 1.8]}))
    np.testing.assert_allclose(s.workspace_min, [0.0, -0.3, 0.5])
    np.testing.assert_allclose(s.workspace_max, [2.6, 1.2, 1.8])
    err = error_of(tmp_path, scene_text(IMAGE, workspace={"min": [5.0, 0.0, 0.0], "max": [6.0, 1.0, 1.0]}))
    assert err.field == "workspace" and "image extent" in err.reason


@pytest.mark.parametrize("changes, field, reason", [
    ({"image": {"path": "none.png"}}, "image.path", "cannot read"),
    ({"image": {"z": [2.0, 0.0]}}, "image.z", "z_min < z_max"),
    ({"image": {"meters_per_pixel": 0}}, "image.meters_per_pixel", "> 0"),
    ({"image": {"origin": [0.0, -0.6, 0.0]}}, "image.origin", "2 numbers"),
    ({"goal": {"center": [0.95, 0.45, 1.0]}}, "goal.center", "image-box"),
])
def test_image_map_errors(tmp_path, changes, field, reason):
    write_png(tmp_path / "map.png", _map())
    err = error_of(tmp_path, scene_text(IMAGE, **changes))
    assert err.field == field and reason in str(err), str(err)


def test_image_that_is_not_a_png_is_an_input_error(tmp_path):
    (tmp_path / "map.png").write_bytes(b"hello")
    err = error_of(tmp_path, IMAGE_SCENE)
    assert err.field == "image.path" and "not a readable PNG" in err.reason


# ------------------------------------------------------------------------------------------------ shipped scenes

@pytest.mark.parametrize("name, starts, h, timeout", [
    ("structured3d", 50, 0.08, 60.0), ("maze", 10, 0.30, 400.0), ("maze_image", 10, 0.30, 400.0),
    ("arena", 1, 0.04, 40.0)])
def test_shipped_scenes_load_and_every_start_is_in_omega(name, starts, h, timeout):
    s = load_scene(SCENES / f"{name}.toml")
    assert len(s.starts) == starts and s.resolution == h and s.timeout_s == timeout
    d = build_domain(s)
    d.require_in_omega(s.starts, "start")
    assert np.all(d.in_omega(s.starts))


def test_structured3d_matches_its_design():
    s = load_scene(SCENES / "structured3d.toml")
    np.testing.assert_array_equal(s.workspace_min, [0, -3, 0])
    np.testing.assert_array_equal(s.workspace_max, [12, 3, 3])
    np.testing.assert_array_equal(s.goal.center, [11.0, 0.0, 1.2])
    gates = {p.name: p for p in s.passages}
    assert set(gates) == {"gate-neg-y", "gate-pos-y"}
    neg, pos = gates["gate-neg-y"], gates["gate-pos-y"]
    assert neg.box_max[1] < 0 < pos.box_min[1]
    area = [float(np.prod((p.box_max - p.box_min)[1:])) for p in (neg, pos)]
    assert area[0] > 1.5 * area[1]
    for p in (neg, pos):                   # each gate is an opening in a wall at x ≈ 9
        assert 8.5 < p.box_min[0] < p.box_max[0] < 9.5
    starts = s.starts
    assert np.all(starts[:, 0] < 3.0)      # Zone A
    assert np.ptp(starts[:, 1]) > 4.0 and np.ptp(starts[:, 2]) > 1.5
    assert len({tuple(p) for p in starts}) == 50
    assert build_domain(s).near_ties == 0 and build_domain(s, 0.04).near_ties == 0


def test_structured3d_forces_climbing_or_descending():
    """Straight horizontal lanes through the Zone B wall and beam exist only at the two window heights, so a start
    at a middle height has to climb or descend."""
    s = load_scene(SCENES / "structured3d.toml")
    d = build_domain(s)
    g = d.grid
    zone_b = (g.axis_centers(0) > 2.9) & (g.axis_centers(0) < 4.8)
    lane_free = d.omega[zone_b].all(axis=0)                # (ny, nz): free along x through the whole of zone B
    open_z = g.axis_centers(2)[lane_free.any(axis=0)]
    assert open_z.min() < 1.0 and open_z.max() > 2.0        # a low and a high passage ...
    assert not np.any((open_z > 1.0) & (open_z < 2.0))     # ... and none in between
    mid_height_starts = np.count_nonzero((s.starts[:, 2] > 1.0) & (s.starts[:, 2] < 2.0))
    assert mid_height_starts >= 10


def test_structured3d_baffle_keeps_the_side_of_the_window():
    """Zone C's baffle is open only at both sides: no free lane through it at |y| < 0.9."""
    s = load_scene(SCENES / "structured3d.toml")
    d = build_domain(s)
    g = d.grid
    baffle = (g.axis_centers(0) > 6.8) & (g.axis_centers(0) < 7.0)
    open_y = g.axis_centers(1)[d.omega[baffle].any(axis=(0, 2))]
    assert open_y.min() < -1.5 and open_y.max() > 1.5
    assert not np.any(np.abs(open_y) < 0.9)


def test_arena_has_boxes_that_force_a_detour():
    s = load_scene(SCENES / "arena.toml")
    assert 3 <= len(s.obstacles_lo) <= 4
    assert s.starts[0, 2] >= 0.3
    np.testing.assert_allclose(s.workspace_max - s.workspace_min, [4, 4, 2])
    # the straight segment start -> goal crosses an inflated box
    t = np.linspace(0, 1, 2001)[:, None]
    line = s.starts[0] + t * (s.goal.center - s.starts[0])
    d = build_domain(s)
    assert not np.all(d.in_omega(line))
