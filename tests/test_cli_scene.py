"""`hfmpc scene check`: summary, JSON, errors; route lengths against an independent scipy.csgraph Dijkstra."""
from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from hfmpc.common.grid import build_domain
from hfmpc.common.scene import load_scene
from hfmpc.services.cli import main
from scene_texts import scene_text

SCENES = Path(__file__).resolve().parents[1] / "scenes"


def csgraph_routes(omega: np.ndarray, goal: np.ndarray, h: float, voxels: np.ndarray) -> np.ndarray:
    """Shortest 26-connected route (edges h·|move|, no corner cutting) from each voxel to the goal set."""
    shape = omega.shape
    padded = np.pad(omega, 1)
    ids = np.full(padded.shape, -1, dtype=np.int64)
    ids[1:-1, 1:-1, 1:-1][omega] = np.arange(np.count_nonzero(omega))
    n = np.count_nonzero(omega)

    def shifted(a: np.ndarray, c: tuple[int, int, int]) -> np.ndarray:
        return a[tuple(slice(1 + c[k], 1 + c[k] + shape[k]) for k in range(3))]

    src, dst, weight = [], [], []
    for move in itertools.product((-1, 0, 1), repeat=3):
        if move <= (0, 0, 0):            # each undirected edge once
            continue
        block = itertools.product(*[(0, m) if m else (0,) for m in move])
        allowed = omega.copy()
        for corner in block:             # every voxel of the unit block the move spans must be in Ω
            allowed &= shifted(padded, corner)
        src.append(ids[1:-1, 1:-1, 1:-1][allowed])
        dst.append(shifted(ids, move)[allowed])
        weight.append(np.full(np.count_nonzero(allowed), h * np.sqrt(np.abs(move).sum())))
    graph = coo_matrix((np.concatenate(weight), (np.concatenate(src), np.concatenate(dst))), shape=(n, n)).tocsr()
    goal_ids = ids[1:-1, 1:-1, 1:-1][goal]
    cost = dijkstra(graph, directed=False, indices=goal_ids, min_only=True)
    return cost[ids[1:-1, 1:-1, 1:-1][tuple(voxels.T)]]


def check_json(tmp_path: Path, scene: Path) -> dict:
    out = tmp_path / "check.json"
    assert main(["scene", "check", str(scene), "--json", str(out)]) == 0
    return json.loads(out.read_text())


def reference_routes(scene_path: Path) -> np.ndarray:
    s = load_scene(scene_path)
    d = build_domain(s)
    return csgraph_routes(d.omega, d.goal, d.grid.h, d.grid.voxel_of(s.starts))


def test_csgraph_reference_on_a_straight_corridor():
    omega = np.zeros((12, 3, 3), dtype=bool)
    omega[:, 1, 1] = True
    goal = np.zeros_like(omega)
    goal[11, 1, 1] = True
    routes = csgraph_routes(omega, goal, 0.5, np.array([[0, 1, 1], [5, 1, 1]]))
    np.testing.assert_allclose(routes, [5.5, 3.0])
    open_box = np.ones((4, 4, 4), dtype=bool)
    g = np.zeros_like(open_box)
    g[3, 3, 3] = True
    np.testing.assert_allclose(csgraph_routes(open_box, g, 1.0, np.array([[0, 0, 0]])), [3 * np.sqrt(3)])


def test_maze_route_lengths_span_the_required_range(tmp_path, capsys):
    report = check_json(tmp_path, SCENES / "maze.toml")
    routes = np.array([s["route_length_m"] for s in report["starts"]])
    np.testing.assert_allclose(routes, reference_routes(SCENES / "maze.toml"), rtol=1e-12)
    assert len(routes) == 10
    assert 27.0 <= routes.min() <= 30.0 and 91.0 <= routes.max() <= 95.0
    assert np.all(np.diff(np.sort(routes)) > 4.0)          # spread over the range, not clustered
    text = capsys.readouterr().out
    assert "route 92.60 m" in text and "obstacles  120 boxes" in text


def test_structured3d_summary_and_reference_routes(tmp_path, capsys):
    report = check_json(tmp_path, SCENES / "structured3d.toml")
    routes = np.array([s["route_length_m"] for s in report["starts"]])
    np.testing.assert_allclose(routes, reference_routes(SCENES / "structured3d.toml"), rtol=1e-12)
    assert 9.5 <= routes.min() and routes.max() <= 15.0
    assert report["grid"]["shape"] == [150, 75, 38] and report["resolution"] == 0.08
    assert report["obstacles"] == 25 and report["passages"] == ["gate-neg-y", "gate-pos-y"]
    assert report["goal"] == {"center": [11.0, 0.0, 1.2], "radius": 0.3}
    assert report["free_volume_m3"] == pytest.approx(report["voxels"]["omega"] * 0.08 ** 3)
    assert report["warnings"] == []
    text = capsys.readouterr().out
    assert "workspace  (0, -3, 0) .. (12, 3, 3) m" in text and "start[49]" in text


def test_arena_route_is_a_real_detour(tmp_path):
    report = check_json(tmp_path, SCENES / "arena.toml")
    s = load_scene(SCENES / "arena.toml")
    straight = np.linalg.norm(s.goal.center - s.starts[0]) - s.goal.radius
    assert report["starts"][0]["route_length_m"] > 1.15 * straight
    assert report["warnings"] == []


SMALL = {
    "schema": 1,
    "name": "small",
    "workspace": {"min": [0.0, 0.0, 0.0], "max": [3.0, 1.0, 1.0]},
    "vehicle": {"body_radius": 0.1, "safety_margin": 0.05},
    "grid": {"resolution": 0.1},
    "goal": {"center": [2.5, 0.5, 0.5], "radius": 0.2},
    "obstacles": [{"name": "outside", "min": [1.0, -0.5, 0.0], "max": [1.2, 0.4, 1.0]}],
    "starts": [[0.5, 0.5, 0.5], [0.5, 0.2, 0.5]],
}


def test_warnings_for_obstacles_outside_and_starts_near_obstacles(tmp_path, capsys):
    path = tmp_path / "small.toml"
    path.write_text(scene_text(SMALL))
    report = check_json(tmp_path, path)
    warnings = "\n".join(report["warnings"])
    assert "obstacle 'outside' extends outside the workspace" in warnings
    assert "start[1]" in warnings and "start[0]" not in warnings
    assert "tie rule" in warnings        # r = 0.15 = 1.5 h
    assert "warning: obstacle 'outside'" in capsys.readouterr().out


def test_start_outside_omega_exits_2_naming_the_start(tmp_path, capsys):
    cage = {"name": "cage", "min": [0.0, 0.0, 0.0], "max": [0.3, 1.0, 1.0]}
    path = tmp_path / "bad.toml"
    path.write_text(scene_text(SMALL, obstacles=[*SMALL["obstacles"], cage],
                               starts=[*SMALL["starts"], [0.1, 0.5, 0.5]]))
    assert main(["scene", "check", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hfmpc: error: start[2]=[0.1, 0.5, 0.5]") and len(err.splitlines()) == 1


def test_start_in_an_enclosed_pocket_exits_2(tmp_path, capsys):
    walls = [{"name": "w0", "min": [0.6, 0.0, 0.0], "max": [0.7, 1.0, 1.0]},
             {"name": "w1", "min": [1.4, 0.0, 0.0], "max": [1.5, 1.0, 1.0]}]
    path = tmp_path / "pocket.toml"
    path.write_text(scene_text(SMALL, obstacles=walls, starts=[[0.5, 0.5, 0.5], [1.05, 0.5, 0.5]]))
    assert main(["scene", "check", str(path)]) == 2
    assert "start[0]=[0.5, 0.5, 0.5]" in capsys.readouterr().err


@pytest.mark.parametrize("content, needle", [
    ("schema = 1\nname = [", "malformed TOML"),
    (None, "cannot read"),
])
def test_bad_scene_files_exit_2(tmp_path, capsys, content, needle):
    path = tmp_path / "x.toml"
    if content is not None:
        path.write_text(content)
    assert main(["scene", "check", str(path)]) == 2
    assert needle in capsys.readouterr().err


def test_unwritable_json_is_an_input_error(tmp_path, capsys):
    assert main(["scene", "check", str(SCENES / "arena.toml"), "--json", str(tmp_path / "no" / "x.json")]) == 2
    assert "--json" in capsys.readouterr().err
