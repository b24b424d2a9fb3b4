"""Figures like the paper's (matplotlib, Agg, PNG): Structured 3-D cases (a)/(b), all trajectories (c)/(d), the
same-passage box plots, the maze trajectories and the flight (planned vs executed, from the MCAP).

Every plotting function returns the PNG path it wrote; the `*_figures` functions return {figure name: path, or a
note saying why the figure was skipped}.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import PatchCollection  # noqa: E402
from matplotlib.patches import Circle, Rectangle  # noqa: E402

from hfmpc.common.scene import Scene  # noqa: E402
from hfmpc.common.trajectory import Segments  # noqa: E402
from hfmpc.services.experiments.jobs import load_trajectory  # noqa: E402
from hfmpc.services.experiments.structured import METHOD_LABELS, METRIC_LABELS, METRICS  # noqa: E402

COLORS = {"hf": "tab:blue", "dijkstra": "tab:orange", "ipc": "tab:green"}
SAMPLE_STEP_S = 0.05
DPI = 110
# Views: (horizontal axis, vertical axis) of the world frame.
TOP, SIDE = (0, 1), (0, 2)


def positions(traj: Segments, step_s: float = SAMPLE_STEP_S) -> np.ndarray:
    t = np.append(np.arange(traj.start_s, traj.end_s, step_s), traj.end_s)
    return traj.sample(t)[0]


def _draw_scene(ax, scene: Scene, view: tuple[int, int], *, passages: bool = True) -> None:
    a, b = view
    boxes = [Rectangle((lo[a], lo[b]), hi[a] - lo[a], hi[b] - lo[b])
             for lo, hi in zip(scene.obstacles_lo, scene.obstacles_hi)]
    # Overlapping boxes (walls with windows, beams, clutter at several heights) show darker where they stack.
    ax.add_collection(PatchCollection(boxes, facecolor="0.35", edgecolor="0.2", alpha=0.3, linewidth=0.4))
    if passages:
        for p in scene.passages:
            ax.add_patch(Rectangle((p.box_min[a], p.box_min[b]), p.box_max[a] - p.box_min[a],
                                   p.box_max[b] - p.box_min[b], fill=False, linestyle="--", edgecolor="purple",
                                   linewidth=0.8))
    ax.add_patch(Circle((scene.goal.center[a], scene.goal.center[b]), scene.goal.radius, color="red", alpha=0.5))
    ax.set_xlim(scene.workspace_min[a], scene.workspace_max[a])
    ax.set_ylim(scene.workspace_min[b], scene.workspace_max[b])
    ax.set_aspect("equal")
    ax.set_xlabel("xyz"[a] + " [m]")
    ax.set_ylabel("xyz"[b] + " [m]")


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_case(path: Path, scene: Scene, trajectories: dict[str, Segments], title: str) -> Path:
    """One start, several methods: top view and side view."""
    fig, axes = plt.subplots(2, 1, figsize=(9, 7), height_ratios=[2, 1.1])
    for ax, view in zip(axes, (TOP, SIDE)):
        _draw_scene(ax, scene, view)
        for method, traj in trajectories.items():
            p = positions(traj)
            ax.plot(p[:, view[0]], p[:, view[1]], color=COLORS[method], label=METHOD_LABELS[method], linewidth=1.6)
            ax.plot(p[0, view[0]], p[0, view[1]], "ko", markersize=4)
    axes[0].legend(loc="upper left", fontsize=8)
    axes[0].set_title(title)
    return _save(fig, path)


def plot_all(path: Path, scene: Scene, trajectories: list[Segments], method: str, title: str) -> Path:
    fig, ax = plt.subplots(figsize=(9, 5))
    _draw_scene(ax, scene, TOP)
    for traj in trajectories:
        p = positions(traj)
        ax.plot(p[:, 0], p[:, 1], color=COLORS[method], alpha=0.6, linewidth=0.9)
    ax.set_title(title)
    return _save(fig, path)


def plot_same_passage_boxes(path: Path, same: dict) -> Path:
    fig, axes = plt.subplots(1, len(METRICS), figsize=(11, 3.6))
    for ax, metric in zip(axes, METRICS):
        values = [same["absolute"][metric]["hf"], same["absolute"][metric]["dijkstra"]]
        ax.boxplot(values, whis=1.5, widths=0.5)
        for k, (method, v) in enumerate(zip(("hf", "dijkstra"), values), start=1):
            jitter = np.linspace(-0.12, 0.12, len(v)) if len(v) > 1 else np.zeros(len(v))
            ax.plot(k + jitter, v, "o", color=COLORS[method], markersize=3, alpha=0.8)
        ax.set_xticks([1, 2], [METHOD_LABELS["hf"], METHOD_LABELS["dijkstra"]])
        ax.set_title(METRIC_LABELS[metric], fontsize=10)
    fig.suptitle(f"Same-passage starts ({same['pairs']})")
    return _save(fig, path)


def plot_maze(path: Path, scene: Scene, trajectories: dict[int, Segments]) -> Path:
    fig, ax = plt.subplots(figsize=(9, 9))
    _draw_scene(ax, scene, TOP, passages=False)
    colors = plt.cm.viridis(np.linspace(0.0, 0.9, max(1, len(trajectories))))
    for color, (i, traj) in zip(colors, sorted(trajectories.items())):
        p = positions(traj, 0.1)
        ax.plot(p[:, 0], p[:, 1], color=color, linewidth=1.3, label=f"start {i}")
        ax.plot(p[0, 0], p[0, 1], "o", color=color, markersize=4)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
    ax.set_title(f"Maze: {METHOD_LABELS['hf']} trajectories from {len(trajectories)} starts")
    return _save(fig, path)


def plot_flight(path: Path, scene: Scene, planned_t_s: np.ndarray, planned: np.ndarray, measured_t_s: np.ndarray,
                measured: np.ndarray, title: str) -> Path:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), width_ratios=[1, 1.3])
    _draw_scene(axes[0], scene, TOP, passages=False)
    axes[0].plot(planned[:, 0], planned[:, 1], color="tab:blue", label="planned (accepted plans)")
    axes[0].plot(measured[:, 0], measured[:, 1], color="crimson", linestyle="--", linewidth=0.9,
                 label="executed (mocap)")
    axes[0].legend(loc="upper left", fontsize=8)
    for k, axis in enumerate("xyz"):
        axes[1].plot(planned_t_s, planned[:, k], color=f"C{k}", label=f"{axis} planned")
        axes[1].plot(measured_t_s, measured[:, k], color=f"C{k}", linestyle=":", label=f"{axis} executed")
    axes[1].set_xlabel("t [s]")
    axes[1].set_ylabel("position [m]")
    axes[1].legend(fontsize=7, ncols=3)
    fig.suptitle(title)
    return _save(fig, path)


# --------------------------------------------------------------------------------------------------- per suite

def structured_figures(out_dir: Path, scene: Scene, summary: dict) -> dict[str, str]:
    fig_dir = Path(out_dir) / "figures"
    methods = summary["methods"]
    per_start = summary["passages"]["per_start"]
    made: dict[str, str] = {}

    def trajectory(method: str, i: int) -> Segments:
        return load_trajectory(out_dir, "structured", method, i)

    differing = summary["passages"].get("differing_starts")
    if differing is None:
        made["a_different_passage"] = "skipped: needs both hf and dijkstra"
    elif not differing:
        made["a_different_passage"] = "skipped: HF-MPC and Dijkstra-MPC crossed the same opening from every start"
    else:
        i = differing[0]
        made["a_different_passage"] = str(plot_case(
            fig_dir / "a_different_passage.png", scene, {m: trajectory(m, i) for m in ("hf", "dijkstra")},
            f"(a) start {i}: HF-MPC via {per_start[str(i)]['hf']}, Dijkstra-MPC via {per_start[str(i)]['dijkstra']}"))
    same = summary.get("same_passage")
    if same is None or not same["starts"]:
        made["b_same_passage"] = "skipped: no start where HF-MPC and Dijkstra-MPC crossed the same opening"
        made["same_passage_boxplots"] = made["b_same_passage"]
    else:
        i = same["starts"][0]
        shown = [m for m in ("hf", "dijkstra", "ipc") if per_start[str(i)].get(m) is not None]
        made["b_same_passage"] = str(plot_case(
            fig_dir / "b_same_passage.png", scene, {m: trajectory(m, i) for m in shown},
            f"(b) start {i}: both via {per_start[str(i)]['hf']}"
            + ("" if "ipc" in shown else " (no successful Adapted IPC episode from this start)")))
        made["same_passage_boxplots"] = str(plot_same_passage_boxes(fig_dir / "same_passage_boxplots.png", same))
    for letter, method in (("c", "hf"), ("d", "dijkstra")):
        name = f"{letter}_all_{method}"
        ok = [int(i) for i, row in per_start.items() if row.get(method) is not None]
        if method not in methods or not ok:
            made[name] = f"skipped: no successful {METHOD_LABELS[method]} episode"
            continue
        made[name] = str(plot_all(fig_dir / f"{name}.png", scene, [trajectory(method, i) for i in sorted(ok)],
                                  method, f"({letter}) all {len(ok)} successful {METHOD_LABELS[method]} trajectories"))
    return made


def maze_figures(out_dir: Path, scene: Scene, summary: dict) -> dict[str, str]:
    shown = {row["start_index"]: load_trajectory(out_dir, "maze", "hf", row["start_index"])
             for row in summary["rows"] if (row["methods"].get("hf") or {}).get("outcome") is not None}
    if not shown:
        return {"maze": "skipped: no HF-MPC maze episode"}
    return {"maze": str(plot_maze(Path(out_dir) / "figures" / "maze.png", scene, shown))}


def flight_figures(out_dir: Path, scene: Scene, folders: list[Path]) -> dict[str, str]:
    from hfmpc.common.log_arrays import accepted_plans, poses
    from hfmpc.common.reference import reference_of

    if not folders:
        return {"flight": "skipped: no flight"}
    mcap = Path(folders[0]) / "flight.mcap"
    plans, pose_log = accepted_plans(mcap), poses(mcap)
    if len(plans) == 0 or len(pose_log) == 0:
        return {"flight": f"skipped: {mcap} holds no accepted plan or no pose"}
    # The planned reference is what the streamer flies: each accepted plan until the next one starts.
    epoch_ns = int(plans.messages[0].epoch_ns)
    reference = reference_of(plans.messages, epoch_ns)
    t_first = int(plans.t0_ns.min())
    t_last = int(max(p.t0_ns + round(p.stages * p.dt_s * 1e9) for p in plans.messages))
    ref = reference.segments(reference.seconds(t_first), reference.seconds(t_last))
    planned_t = np.append(np.arange(ref.start_s, ref.end_s, SAMPLE_STEP_S), ref.end_s)
    inside = (pose_log.capture_ns >= t_first) & (pose_log.capture_ns <= t_last)
    measured_t = (pose_log.capture_ns[inside] - epoch_ns) * 1e-9
    path = plot_flight(Path(out_dir) / "figures" / "flight.png", scene, planned_t, ref.sample(planned_t)[0],
                       measured_t, pose_log.position_m[inside], f"Flight {Path(folders[0]).name} on {scene.name}")
    return {"flight": str(path)}
