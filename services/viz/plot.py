"""PNG figures of a recorded flight (`hfmpc plot`): top and side views with the raw and inflated obstacles of the
scene the recorder stored, the planned path (the reference the accepted plans define, plus each plan's horizon)
against the executed one (the recorded poses), and speed and jerk over time.

The recorder stores the scene as metadata `hfmpc.scene` (name, content hash, source path) and draws its raw boxes
on `viz/scene`; the inflation radius lives only in the scene file, so the file is looked up (`--scene`, else the
recorded source path, else `scenes/<name>.toml` of this checkout) and accepted only when its content hash matches.
"""
from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")   # files only: no display, and no GUI backend probing on a headless machine

import numpy as np
import zstandard
from matplotlib import pyplot as plt
from matplotlib.collections import PatchCollection
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Polygon, Rectangle
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Metadata
from mcap.stream_reader import StreamReader

from hfmpc.common.errors import InputError
from hfmpc.common.limits import VehicleLimits
from hfmpc.common.log_arrays import PlanLog, PoseLog, accepted_plans, poses
from hfmpc.common.mcap_log import is_complete, messages_on
from hfmpc.common.messages import MapUpdate
from hfmpc.common.reference import reference_of
from hfmpc.common.resources import scenes_dir
from hfmpc.common.scene import Scene, load_scene
from hfmpc.common.topics import DEFAULT_VEHICLE, MAP_UPDATE_KEY
from hfmpc.common.trajectory import Segments

SCENE_METADATA = "hfmpc.scene"
FIGURES = ("top.png", "side.png", "speed_jerk.png")
REFERENCE_SAMPLE_S = 0.01           # the planned path is drawn from exact samples this far apart
# measured jerk: second difference of the measured velocity this far apart (noise ∝ 1/step²)
MEASURED_JERK_STEP_S = 0.15
DPI = 120

RAW_COLOR = "#8c8c99"
INFLATED_COLOR = "#d04040"
PLANNED_COLOR = "#1a66ff"
HORIZON_COLOR = "#9bb8f0"
EXECUTED_COLOR = "#ff7300"
GOAL_COLOR = "#1fcc33"
ADDED_COLOR = "#b05cd6"      # boxes that appeared while flying (hfmpc map)
TOP_RAW_ALPHA = 0.8
SIDE_RAW_ALPHA = 0.3    # side projections stack many boxes: translucent, so that depth still shows


# ------------------------------------------------------------------------------------------------ the log

@dataclass(frozen=True, eq=False)
class FlightLog:
    scene: Scene
    vehicle: str
    t_ref_ns: int                   # time zero of every figure: the first pose or plan start
    poses: PoseLog
    plans: PlanLog
    reference: Segments | None      # the planned reference, seconds since t_ref_ns (None: no accepted plan)
    added_boxes: tuple[tuple[str, np.ndarray, np.ndarray, int], ...] = ()  # (name, min, max, map version) appeared

    def pose_times_s(self) -> np.ndarray:
        return (self.poses.capture_ns - self.t_ref_ns) * 1e-9


def _recorded_scene_meta(path: Path) -> dict[str, str] | None:
    """The `hfmpc.scene` metadata record (written right after the header), or None when the file has none."""
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, emit_chunks=True).records:
                if isinstance(record, Metadata) and record.name == SCENE_METADATA:
                    return dict(record.metadata)
        except (EndOfFile, McapError, struct.error, ValueError, zstandard.ZstdError):
            return None     # cut short (or damaged) before any scene record
    return None


def recorded_scene(mcap_path: str | os.PathLike, scene_path: str | os.PathLike | None = None) -> Scene:
    """The scene file of the flight, checked against the content hash the recorder stored."""
    path = Path(mcap_path)
    meta = _recorded_scene_meta(path)
    if scene_path is not None:
        scene = load_scene(scene_path)
        if meta is not None and meta.get("content_hash") != scene.content_hash:
            raise InputError("--scene", str(scene_path), f"content hash {scene.content_hash[:12]}… differs from "
                                                         f"the recorded scene {meta.get('name')!r} "
                                                         f"({str(meta.get('content_hash'))[:12]}…)")
        return scene
    if meta is None:
        raise InputError("mcap", str(path), "the recorder stored no scene (it ran without --scene): pass --scene")
    candidates = [Path(meta["source"])] if meta.get("source") else []
    candidates.append(scenes_dir() / f"{meta.get('name')}.toml")
    for candidate in candidates:
        if candidate.is_file():
            scene = load_scene(candidate)
            if scene.content_hash == meta.get("content_hash"):
                return scene
    raise InputError("mcap", str(path), f"recorded scene {meta.get('name')!r} (hash "
                                        f"{str(meta.get('content_hash'))[:12]}…) not found at "
                                        f"{', '.join(map(str, candidates))}: pass --scene")


def reference_segments(plans: PlanLog, t_ref_ns: int) -> Segments | None:
    """The reference the streamer flies (hfmpc.common.reference), from the first plan's start to the last horizon's
    end, in seconds since `t_ref_ns`."""
    if len(plans) == 0:
        return None
    history = reference_of(plans.messages, t_ref_ns)
    t_first = int(plans.t0_ns.min())
    t_last = int(max(p.t0_ns + round(p.stages * p.dt_s * 1e9) for p in plans.messages))
    return history.segments(history.seconds(t_first), history.seconds(t_last))


def load_flight(mcap_path: str | os.PathLike, *, vehicle: str = DEFAULT_VEHICLE,
                scene_path: str | os.PathLike | None = None, allow_truncated: bool = False) -> FlightLog:
    """Everything the figures need; InputError for a missing, cut-short (unless `allow_truncated`) or
    incomplete log (no scene, fewer than two poses)."""
    if not isinstance(mcap_path, (str, os.PathLike)) or not Path(mcap_path).is_file():
        raise InputError("mcap", mcap_path, "no such file")
    path = Path(mcap_path)
    if not allow_truncated and not is_complete(path):
        raise InputError("mcap", str(path), "recording was cut short (no summary: the recorder did not finish); "
                                            "--allow-truncated plots what was flushed")
    scene = recorded_scene(path, scene_path)
    pose_log = poses(path, vehicle)
    if len(pose_log) < 2:
        raise InputError("mcap", str(path), f"{len(pose_log)} poses of vehicle {vehicle!r} recorded (need ≥ 2)")
    plans = accepted_plans(path, vehicle)
    t_ref_ns = int(min(pose_log.capture_ns.min(), plans.t0_ns.min() if len(plans) else pose_log.capture_ns.min()))
    return FlightLog(scene, vehicle, t_ref_ns, pose_log, plans, reference_segments(plans, t_ref_ns),
                     added_boxes(path))


def added_boxes(path: Path) -> tuple[tuple[str, np.ndarray, np.ndarray, int], ...]:
    """Every box a recorded map version added, once, with the first version that held it."""
    seen: dict[tuple, tuple[str, np.ndarray, np.ndarray, int]] = {}
    for _t, update in messages_on(path, MAP_UPDATE_KEY, MapUpdate):
        for i, name in enumerate(update.names):
            key = (name, update.min_m[i].tobytes(), update.max_m[i].tobytes())
            seen.setdefault(key, (name, update.min_m[i], update.max_m[i], update.map_version))
    return tuple(seen.values())


# ---------------------------------------------------------------------------------------------- geometry

def rounded_rectangle(lo: np.ndarray, hi: np.ndarray, radius_m: float, points_per_corner: int = 16) -> np.ndarray:
    """Outline (K, 2), counter-clockwise, of the rectangle [lo, hi] grown by `radius_m` as a Minkowski sum with
    a disc (straight sides, quarter-circle corners): the projection of an inflated box onto a coordinate plane."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    if lo.shape != (2,) or hi.shape != (2,) or not (np.isfinite(lo).all() and np.isfinite(hi).all()) \
            or (hi < lo).any():
        raise InputError("rectangle", (lo.tolist(), hi.tolist()), "expected finite 2-D corners with lo <= hi")
    if not (isinstance(radius_m, (int, float)) and np.isfinite(radius_m) and radius_m >= 0):
        raise InputError("radius_m", radius_m, "must be a finite number >= 0")
    corners = ((hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1]), (lo[0], lo[1]))      # start angles 270°, 0, 90, 180
    outline = []
    for k, (cx, cy) in enumerate(corners):
        angles = np.linspace(-0.5 * np.pi + 0.5 * np.pi * k, 0.5 * np.pi * k, points_per_corner)
        outline.append(np.column_stack([cx + radius_m * np.cos(angles), cy + radius_m * np.sin(angles)]))
    return np.concatenate(outline)


def measured_jerk(times_s: np.ndarray, velocity_mps: np.ndarray, step_s: float = MEASURED_JERK_STEP_S
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Jerk estimated from measured velocities: resampled (linear) every `step_s`, then the central second
    difference (v[k+1] − 2 v[k] + v[k−1]) / step². Returns (times (M,), jerk (M, 3)); exact for a velocity
    quadratic in time (constant jerk)."""
    t = np.asarray(times_s, dtype=np.float64)
    v = np.asarray(velocity_mps, dtype=np.float64)
    if t.ndim != 1 or v.shape != (len(t), 3) or len(t) < 2 or (np.diff(t) <= 0).any():
        raise InputError("times_s", t.shape, "need ≥ 2 increasing times and a (M, 3) velocity per time")
    grid = np.arange(t[0], t[-1] + 1e-12, step_s)
    if len(grid) < 3:
        return np.zeros(0), np.zeros((0, 3))
    resampled = np.column_stack([np.interp(grid, t, v[:, axis]) for axis in range(3)])
    jerk = (resampled[2:] - 2.0 * resampled[1:-1] + resampled[:-2]) / step_s ** 2
    return grid[1:-1], jerk


# ----------------------------------------------------------------------------------------------- figures

_VIEWS = {"top": (0, 1), "side_xz": (0, 2), "side_yz": (1, 2)}


def _draw_scene(ax: plt.Axes, scene: Scene, axes: tuple[int, int], raw_alpha: float) -> None:
    i, j = axes
    r = scene.vehicle.inflation
    lo_ws, hi_ws = scene.workspace_min[[i, j]], scene.workspace_max[[i, j]]
    ax.add_patch(Rectangle(lo_ws, *(hi_ws - lo_ws), fill=False, edgecolor="black", linewidth=1.2))
    ax.add_patch(Rectangle(lo_ws + r, *(hi_ws - lo_ws - 2 * r), fill=False, edgecolor=INFLATED_COLOR,
                           linestyle="--", linewidth=0.8))
    raw = [Rectangle(lo[[i, j]], *(hi[[i, j]] - lo[[i, j]])) for lo, hi in zip(scene.obstacles_lo, scene.obstacles_hi)]
    inflated = [Polygon(rounded_rectangle(lo[[i, j]], hi[[i, j]], r), closed=True)
                for lo, hi in zip(scene.obstacles_lo, scene.obstacles_hi)]
    ax.add_collection(PatchCollection(inflated, facecolor="none", edgecolor=INFLATED_COLOR, linestyle="--",
                                      linewidth=0.8))
    ax.add_collection(PatchCollection(raw, facecolor=RAW_COLOR, edgecolor="#55555f", alpha=raw_alpha,
                                      linewidth=0.5))
    ax.add_patch(Circle(scene.goal.center[[i, j]], scene.goal.radius, color=GOAL_COLOR, alpha=0.5))
    ax.set_xlim(lo_ws[0] - 0.1, hi_ws[0] + 0.1)
    ax.set_ylim(lo_ws[1] - 0.1, hi_ws[1] + 0.1)
    ax.set_aspect("equal")
    ax.set_xlabel("xyz"[i] + " [m]")
    ax.set_ylabel("xyz"[j] + " [m]")


def _draw_added(ax: plt.Axes, log: FlightLog, axes: tuple[int, int]) -> None:
    i, j = axes
    for name, lo, hi, version in log.added_boxes:
        ax.add_patch(Rectangle(lo[[i, j]], *(hi[[i, j]] - lo[[i, j]]), facecolor=ADDED_COLOR, alpha=0.45,
                               edgecolor=ADDED_COLOR, hatch="//"))
        ax.add_patch(Polygon(rounded_rectangle(lo[[i, j]], hi[[i, j]], log.scene.vehicle.inflation), closed=True,
                             fill=False, edgecolor=ADDED_COLOR, linestyle="--", linewidth=0.8))
        ax.annotate(f"{name} (m{version})", (lo[i], hi[j]), fontsize=6, color=ADDED_COLOR)


def _draw_paths(ax: plt.Axes, log: FlightLog, axes: tuple[int, int]) -> None:
    i, j = axes
    for plan in log.plans.messages:
        horizon = Segments.from_plan(plan.x0, 0.0, plan.dt_s, plan.jerk_mps3)
        p, *_ = horizon.sample(np.linspace(0.0, horizon.end_s, 4 * plan.stages + 1))
        ax.plot(p[:, i], p[:, j], color=HORIZON_COLOR, linewidth=0.5, alpha=0.6)
    if log.reference is not None:
        times = np.arange(log.reference.start_s, log.reference.end_s, REFERENCE_SAMPLE_S)
        p, *_ = log.reference.sample(np.append(times, log.reference.end_s))
        ax.plot(p[:, i], p[:, j], color=PLANNED_COLOR, linewidth=1.6, label="planned (accepted plans)")
    measured = log.poses.position_m
    ax.plot(measured[:, i], measured[:, j], color=EXECUTED_COLOR, linewidth=1.2, label="executed (poses)")
    ax.plot(*measured[0, [i, j]], "o", color="black", markersize=4, label="first pose")


def _legend_handles(ax: plt.Axes) -> None:
    extra = [Line2D([], [], color=HORIZON_COLOR, linewidth=0.8, label="plan horizons"),
             Line2D([], [], color=INFLATED_COLOR, linestyle="--", label="inflated (body + margin)"),
             Rectangle((0, 0), 1, 1, color=RAW_COLOR, label="raw obstacles")]
    if any(isinstance(p, Rectangle) and p.get_hatch() == "//" for p in ax.patches):
        extra.append(Rectangle((0, 0), 1, 1, color=ADDED_COLOR, alpha=0.45, label="appeared while flying"))
    handles, _labels = ax.get_legend_handles_labels()
    ax.legend(handles=handles + extra, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)


def top_view(log: FlightLog, out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(9, 7))
    _draw_scene(ax, log.scene, _VIEWS["top"], TOP_RAW_ALPHA)
    _draw_added(ax, log, _VIEWS["top"])
    _draw_paths(ax, log, _VIEWS["top"])
    _legend_handles(ax)
    ax.set_title(f"{log.scene.name}: top view (vehicle {log.vehicle}, {len(log.plans)} accepted plans)")
    return _save(fig, out)


def side_view(log: FlightLog, out: Path) -> Path:
    fig, axes = plt.subplots(2, 1, figsize=(10, 7))
    for ax, view in zip(axes, ("side_xz", "side_yz")):
        _draw_scene(ax, log.scene, _VIEWS[view], SIDE_RAW_ALPHA)
        _draw_added(ax, log, _VIEWS[view])
        _draw_paths(ax, log, _VIEWS[view])
    _legend_handles(axes[0])
    axes[0].set_title(f"{log.scene.name}: side views")
    return _save(fig, out)


def speed_jerk(log: FlightLog, out: Path, limits: VehicleLimits = VehicleLimits()) -> Path:
    fig, (ax_v, ax_j) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    t_pose = log.pose_times_s()
    ax_v.plot(t_pose, np.linalg.norm(log.poses.velocity_mps, axis=1), color=EXECUTED_COLOR, linewidth=1.0,
              label="measured")
    order = np.argsort(t_pose, kind="stable")
    t_sorted, keep = np.unique(t_pose[order], return_index=True)
    if len(t_sorted) >= 2:
        t_j, jerk = measured_jerk(t_sorted, log.poses.velocity_mps[order][keep])
        ax_j.plot(t_j, np.linalg.norm(jerk, axis=1), color=EXECUTED_COLOR, linewidth=0.8, alpha=0.8,
                  label=f"measured (2nd difference of velocity, {MEASURED_JERK_STEP_S * 1e3:.0f} ms)")
    ref = log.reference
    if ref is not None:
        times = np.append(np.arange(ref.start_s, ref.end_s, REFERENCE_SAMPLE_S), ref.end_s)
        _p, v, _a, _j = ref.sample(times)
        ax_v.plot(times, np.linalg.norm(v, axis=1), color=PLANNED_COLOR, linewidth=1.4, label="planned")
        ax_j.step(np.append(ref.t0_s, ref.end_s), np.append(np.linalg.norm(ref.jerk, axis=1),
                                                            np.linalg.norm(ref.jerk[-1])),
                  where="post", color=PLANNED_COLOR, linewidth=1.2, label="planned")
    ax_v.axhline(limits.v_max_mps, color=INFLATED_COLOR, linestyle="--", linewidth=0.8, label="v_max")
    ax_j.axhline(limits.j_max_mps3, color=INFLATED_COLOR, linestyle="--", linewidth=0.8, label="j_max")
    ax_v.set_ylabel("speed [m/s]")
    ax_j.set_ylabel("‖jerk‖ [m/s³]")
    ax_j.set_xlabel("time [s] since the first pose or plan start")
    ax_j.set_ylim(0.0, 2.0 * limits.j_max_mps3)     # the measured estimate is noisy: keep the planned one readable
    for ax in (ax_v, ax_j):
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
    ax_v.set_title(f"{log.scene.name}: speed and jerk")
    return _save(fig, out)


def _save(fig: plt.Figure, out: Path) -> Path:
    fig.tight_layout()
    try:
        fig.savefig(out, dpi=DPI)
    except OSError as exc:
        raise InputError("--out", str(out), f"cannot write: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
    return out


def plot_flight(log: FlightLog, out_dir: str | os.PathLike) -> list[Path]:
    """Write FIGURES into `out_dir` (created); returns their paths."""
    directory = Path(out_dir)
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError("--out", str(out_dir), f"cannot create: {exc.strerror or exc}") from None
    top, side, speed = (directory / name for name in FIGURES)
    return [top_view(log, top), side_view(log, side), speed_jerk(log, speed)]
