"""Seeded perfect-maze scenes (docs/reference.md `maze.toml`): a recursive-backtracker maze, walls merged into boxes.

Geometry (defaults): cells on a 1.2 m pitch, walls 0.2 m thick, so corridors are 1.0 m wide between wall faces;
the walls are extruded over z ∈ [0, 2] m. Wall line k occupies [k·pitch + margin, k·pitch + margin + wall] on its
axis, and the workspace ends `margin` beyond the outer walls. At h = 0.30 with r = 0.15 the wall faces sit 0.05 m
off the voxel boundaries: every corridor keeps 3 free voxels across, and no x/y voxel is decided by the tie rule.

    python -m hfmpc.common.maze --seed 7 --out scenes/maze.toml [--image-out scenes/maze_image.toml]

writes the box scene and optionally the same maze as an image map (`maze.png` next to it, one pixel = 0.05 m,
wall pixels 0, free 160, a 2×2-pixel goal mark 255). The goal and the 10 starts are chosen so that their shortest
grid routes (the Dijkstra field of `hfmpc.common.dijkstra`) are as close as possible to 10 lengths evenly spaced
over 28.4–92.8 m, the paper's range.
"""
from __future__ import annotations

import argparse
import sys
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.png import write_png
from hfmpc.common.scene import GoalRegion, Scene, Vehicle


@dataclass(frozen=True)
class MazeLayout:
    cells_x: int = 16
    cells_y: int = 16
    pitch_m: float = 1.2
    wall_m: float = 0.2
    margin_m: float = 0.05          # workspace face to the outer wall face
    height_m: float = 2.0
    meters_per_pixel: float = 0.05  # image maps: pitch, wall and margin are whole pixels

    @property
    def extent_m(self) -> tuple[float, float]:
        return (self.cells_x * self.pitch_m + 2 * self.margin_m + self.wall_m,
                self.cells_y * self.pitch_m + 2 * self.margin_m + self.wall_m)

    def cell_center(self, i: int, j: int) -> tuple[float, float]:
        """World xy of the centre of cell (i, j): halfway between its two wall lines on each axis."""
        offset = self.margin_m + 0.5 * (self.pitch_m + self.wall_m)
        return (round(offset + i * self.pitch_m, 9), round(offset + j * self.pitch_m, 9))


@dataclass(frozen=True)
class MazeScene:
    resolution_m: float = 0.30
    body_radius_m: float = 0.10
    safety_margin_m: float = 0.05
    goal_radius_m: float = 0.35     # > h so the ball holds the centre voxel and its 6 neighbours, not the edges
    start_heights_m: tuple[float, ...] = (0.75, 1.05, 1.35)
    goal_height_m: float = 1.05
    route_min_m: float = 28.4
    route_max_m: float = 92.8
    n_starts: int = 10
    timeout_s: float = 400.0


@dataclass(frozen=True, eq=False)
class MazeWalls:
    along_x: np.ndarray     # (cells_y + 1, cells_x) bool: wall on y-line j between cells (i, j−1) and (i, j)
    along_y: np.ndarray     # (cells_x + 1, cells_y) bool: wall on x-line i between cells (i−1, j) and (i, j)


def carve_maze(cells_x: int, cells_y: int, rng: np.random.Generator) -> MazeWalls:
    """Perfect maze (a spanning tree of the cell grid) by the iterative recursive backtracker."""
    if cells_x < 2 or cells_y < 2:
        raise InputError("cells", (cells_x, cells_y), "a maze needs at least 2 x 2 cells")
    along_x = np.ones((cells_y + 1, cells_x), dtype=bool)
    along_y = np.ones((cells_x + 1, cells_y), dtype=bool)
    visited = np.zeros((cells_x, cells_y), dtype=bool)
    start = (int(rng.integers(cells_x)), int(rng.integers(cells_y)))
    visited[start] = True
    stack = [start]
    while stack:
        i, j = stack[-1]
        options = [(di, dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))
                   if 0 <= i + di < cells_x and 0 <= j + dj < cells_y and not visited[i + di, j + dj]]
        if not options:
            stack.pop()
            continue
        di, dj = options[int(rng.integers(len(options)))]
        if di:
            along_y[max(i, i + di), j] = False
        else:
            along_x[max(j, j + dj), i] = False
        visited[i + di, j + dj] = True
        stack.append((i + di, j + dj))
    return MazeWalls(along_x=along_x, along_y=along_y)


def open_neighbours(walls: MazeWalls, i: int, j: int) -> list[tuple[int, int]]:
    """Cells reachable from cell (i, j) in one step (no wall between)."""
    cells_x, cells_y = walls.along_x.shape[1], walls.along_y.shape[1]
    out = []
    if i + 1 < cells_x and not walls.along_y[i + 1, j]:
        out.append((i + 1, j))
    if i > 0 and not walls.along_y[i, j]:
        out.append((i - 1, j))
    if j + 1 < cells_y and not walls.along_x[j + 1, i]:
        out.append((i, j + 1))
    if j > 0 and not walls.along_x[j, i]:
        out.append((i, j - 1))
    return out


def cell_steps(walls: MazeWalls, source: tuple[int, int]) -> np.ndarray:
    """Breadth-first number of cell-to-cell steps from `source` to every cell: (cells_x, cells_y) int."""
    steps = np.full((walls.along_x.shape[1], walls.along_y.shape[1]), -1, dtype=np.int64)
    steps[source] = 0
    queue = deque([source])
    while queue:
        cell = queue.popleft()
        for nxt in open_neighbours(walls, *cell):
            if steps[nxt] < 0:
                steps[nxt] = steps[cell] + 1
                queue.append(nxt)
    return steps


def _runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index runs of True in a 1-D bool array."""
    padded = np.concatenate([[False], flags, [False]]).astype(np.int8)
    edges = np.diff(padded)
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def _unit_boxes(walls: MazeWalls, pitch: int, wall: int, margin: int) -> list[tuple[int, int, int, int]]:
    """Wall boxes in whole pixels as (x0, x1, y0, y1): collinear wall segments merged into one box."""
    boxes = []
    for j, line in enumerate(walls.along_x):
        y0 = j * pitch + margin
        for a, b in _runs(line):
            boxes.append((a * pitch + margin, b * pitch + margin + wall, y0, y0 + wall))
    for i, line in enumerate(walls.along_y):
        x0 = i * pitch + margin
        for a, b in _runs(line):
            boxes.append((x0, x0 + wall, a * pitch + margin, b * pitch + margin + wall))
    return boxes


def _pixel_units(layout: MazeLayout) -> tuple[int, int, int]:
    m = layout.meters_per_pixel
    units = [layout.pitch_m / m, layout.wall_m / m, layout.margin_m / m]
    if any(abs(u - round(u)) > 1e-9 for u in units):
        raise InputError("meters_per_pixel", m, "pitch, wall and margin must be whole numbers of pixels")
    return tuple(int(round(u)) for u in units)


def wall_boxes(walls: MazeWalls, layout: MazeLayout) -> tuple[np.ndarray, np.ndarray]:
    """World wall boxes (lo (B, 3), hi (B, 3)) extruded over [0, height]."""
    per_pitch, wall, margin = _pixel_units(layout)
    m = layout.meters_per_pixel
    units = np.array(_unit_boxes(walls, per_pitch, wall, margin), dtype=np.float64).reshape(-1, 4)
    lo = np.column_stack([np.round(units[:, 0] * m, 9), np.round(units[:, 2] * m, 9), np.zeros(len(units))])
    hi = np.column_stack([np.round(units[:, 1] * m, 9), np.round(units[:, 3] * m, 9),
                          np.full(len(units), layout.height_m)])
    return lo, hi


def wall_pixels(walls: MazeWalls, layout: MazeLayout) -> np.ndarray:
    """(rows, cols) bool wall mask of the image map; row 0 is the top (max y)."""
    per_pitch, wall, margin = _pixel_units(layout)
    cols = walls.along_x.shape[1] * per_pitch + 2 * margin + wall
    rows = walls.along_y.shape[1] * per_pitch + 2 * margin + wall
    mask = np.zeros((rows, cols), dtype=bool)
    for x0, x1, y0, y1 in _unit_boxes(walls, per_pitch, wall, margin):
        mask[rows - y1:rows - y0, x0:x1] = True
    return mask


def maze_scene(walls: MazeWalls, layout: MazeLayout, config: MazeScene, goal_xyz: np.ndarray,
               starts: np.ndarray, name: str = "maze") -> Scene:
    """The in-memory box scene of a maze (what `scene_toml` writes)."""
    lo, hi = wall_boxes(walls, layout)
    ex, ey = layout.extent_m
    return Scene(
        name=name, workspace_min=np.zeros(3), workspace_max=np.array([ex, ey, layout.height_m]),
        vehicle=Vehicle(config.body_radius_m, config.safety_margin_m), resolution=config.resolution_m,
        goal=GoalRegion(np.asarray(goal_xyz, dtype=np.float64), config.goal_radius_m),
        obstacle_names=tuple(f"wall-{k}" for k in range(len(lo))), obstacles_lo=lo, obstacles_hi=hi,
        starts=np.asarray(starts, dtype=np.float64).reshape(-1, 3), timeout_s=config.timeout_s)


def choose_goal_and_starts(walls: MazeWalls, layout: MazeLayout, config: MazeScene
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GoalRegion (3,), starts (S, 3) and their grid route lengths (S,) in m.

    Candidate goal cells are tried from the maze centre outward; the first whose route lengths reach every
    target within 1 m wins. Route lengths are the Dijkstra field's cost at the start voxel.
    """
    # imported here: only the offline generator needs the field code, `common` stays importable without it
    from hfmpc.common.grid import build_domain
    from hfmpc.common.dijkstra import solve_dijkstra

    targets = np.linspace(config.route_min_m, config.route_max_m, config.n_starts)
    cells_x, cells_y = walls.along_x.shape[1], walls.along_y.shape[1]
    cells = [(i, j) for i in range(cells_x) for j in range(cells_y)]
    cells.sort(key=lambda c: ((c[0] - (cells_x - 1) / 2) ** 2 + (c[1] - (cells_y - 1) / 2) ** 2, c))
    for goal_cell in cells:
        if cell_steps(walls, goal_cell).max() * layout.pitch_m < config.route_max_m:
            continue
        goal = np.array([*layout.cell_center(*goal_cell), config.goal_height_m])
        domain = build_domain(maze_scene(walls, layout, config, goal, np.zeros((0, 3))))
        cost = solve_dijkstra(domain.omega, domain.goal, domain.grid.h).cost
        chosen, positions, lengths = set(), [], []
        for k, target in enumerate(targets):
            z = config.start_heights_m[k % len(config.start_heights_m)]
            best = None
            for cell in cells:
                if cell in chosen or cell == goal_cell:
                    continue
                p = np.array([*layout.cell_center(*cell), z])
                length = float(cost[tuple(domain.grid.voxel_of(p))])
                if best is None or abs(length - target) < abs(best[2] - target):
                    best = (cell, p, length)
            chosen.add(best[0])
            positions.append(best[1])
            lengths.append(best[2])
        if np.all(np.abs(np.array(lengths) - targets) <= 1.0):
            return goal, np.array(positions), np.array(lengths)
    raise InputError("seed", None, "no goal cell gives routes over the required range; use a larger maze")


def scene_toml(scene: Scene, comment: str, image: dict | None = None) -> str:
    """TOML text of a maze scene: boxes as [[obstacle]] or, with `image`, an [image] table instead."""
    def vec(v) -> str:
        return "[" + ", ".join(repr(round(float(x), 9)) for x in v) + "]"

    lines = [f"# {line}" if line else "#" for line in comment.splitlines()]
    lines += ["schema = 1", f'name = "{scene.name}"', ""]
    if image is None:   # an image map's workspace is its extent over the slab
        lines += ["[workspace]", f"min = {vec(scene.workspace_min)}", f"max = {vec(scene.workspace_max)}", ""]
    lines += ["[vehicle]", f"body_radius = {scene.vehicle.body_radius!r}",
              f"safety_margin = {scene.vehicle.safety_margin!r}", "",
              "[grid]", f"resolution = {scene.resolution!r}", "",
              "[episode]", f"timeout_s = {scene.timeout_s!r}", "",
              "[goal]", f"center = {vec(scene.goal.center)}", f"radius = {scene.goal.radius!r}", ""]
    if image is not None:
        lines += ["[image]", f'path = "{image["path"]}"', f"meters_per_pixel = {image['meters_per_pixel']!r}",
                  f"origin = {vec(image['origin'])}", f"z = {vec(image['z'])}", ""]
    else:
        for name, lo, hi in zip(scene.obstacle_names, scene.obstacles_lo, scene.obstacles_hi):
            lines += ["[[obstacle]]", f'name = "{name}"', f"min = {vec(lo)}", f"max = {vec(hi)}", ""]
    for p in scene.starts:
        lines += ["[[start]]", f"position = {vec(p)}", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hfmpc.common.maze", description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--out", required=True, help="box scene TOML to write")
    parser.add_argument("--image-out", help="also write this image-map scene TOML (and maze.png next to it)")
    parser.add_argument("--cells", type=int, nargs=2, default=(MazeLayout.cells_x, MazeLayout.cells_y),
                        metavar=("NX", "NY"))
    args = parser.parse_args(argv)
    layout = MazeLayout(cells_x=args.cells[0], cells_y=args.cells[1])
    config = MazeScene()
    try:
        walls = carve_maze(layout.cells_x, layout.cells_y, np.random.default_rng(args.seed))
        goal, starts, lengths = choose_goal_and_starts(walls, layout, config)
    except InputError as exc:
        print(f"maze: error: {exc}", file=sys.stderr)
        return 2
    scene = maze_scene(walls, layout, config, goal, starts)
    command = f"python -m hfmpc.common.maze --seed {args.seed} --cells {layout.cells_x} {layout.cells_y} --out {args.out}"
    if args.image_out:
        command += f" --image-out {args.image_out}"
    routes = ", ".join(f"{x:.1f}" for x in lengths)
    comment = (f"Generated by `{command}` (do not edit by hand).\n"
               f"{layout.cells_x}x{layout.cells_y} perfect maze, {layout.pitch_m} m pitch, {layout.wall_m} m walls "
               f"(1.0 m corridors), extruded {layout.height_m} m.\nGrid route lengths of the starts [m]: {routes}")
    Path(args.out).write_text(scene_toml(scene, comment))
    print(f"wrote {args.out}: {len(scene.obstacles_lo)} boxes, routes {routes} m", file=sys.stderr)
    if args.image_out:
        image_toml = Path(args.image_out)
        png_path = image_toml.with_name("maze.png")
        grey = np.where(wall_pixels(walls, layout), 0, 160).astype(np.uint8)
        _mark_goal(grey, layout, goal)
        write_png(png_path, grey)
        image = {"path": png_path.name, "meters_per_pixel": layout.meters_per_pixel, "origin": (0.0, 0.0),
                 "z": (0.0, layout.height_m)}
        image_scene = maze_scene(walls, layout, config, goal, starts, name="maze-image")
        image_toml.write_text(scene_toml(image_scene, comment.replace("perfect maze", "perfect maze as an image "
                                                                      "map"), image=image))
        print(f"wrote {image_toml} and {png_path}", file=sys.stderr)
    return 0


def _mark_goal(grey: np.ndarray, layout: MazeLayout, goal: np.ndarray) -> None:
    """Paint the 2×2 pixels around the goal's xy with the goal grey (255)."""
    m = layout.meters_per_pixel
    col = int(round(goal[0] / m))
    row = grey.shape[0] - int(round(goal[1] / m))
    grey[row - 1:row + 1, col - 1:col + 1] = 255


if __name__ == "__main__":
    sys.exit(main())
