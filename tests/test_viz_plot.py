"""`hfmpc plot` (hfmpc.services.viz.plot / plot_cli): the geometry and the jerk estimate against analytic cases, the
scene found from what the recorder stored (and refused when its hash differs), clear errors for missing, cut-short
or incomplete logs, and readable PNGs of non-trivial content from the shipped flight log."""
from __future__ import annotations

import argparse
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest
from matplotlib import image as mpimg
from matplotlib.colors import to_rgb

from hfmpc.common import messages as m
from hfmpc.common.errors import InputError
from hfmpc.common.geometry import box_distances
from hfmpc.common.resources import shipped_scene
from hfmpc.common.scene import load_scene
from hfmpc.common.topics import render
from hfmpc.services.recorder.recorder import McapRecorder
from hfmpc.services.viz import plot, plot_cli
from scene_texts import scene_text

REPO = Path(__file__).resolve().parents[1]
SHORT_MCAP = REPO / "tests" / "data" / "arena_short.mcap"
ARENA = REPO / "scenes" / "arena.toml"
T0_NS = 1_800_000_000_000_000_000
SPEED_MPS = 0.5


def run_plot(*argv: str) -> int:
    parser = argparse.ArgumentParser()
    plot_cli.add_arguments(parser)
    return plot_cli.run(parser.parse_args(list(argv)))


# ---------------------------------------------------------------------------------------------- geometry

@pytest.mark.parametrize("lo, hi, r", [((0.0, 0.0), (2.0, 1.0), 0.15), ((-1.0, 3.0), (-0.5, 3.2), 0.4),
                                       ((1.0, 1.0), (1.0, 1.0), 0.3)])
def test_rounded_rectangle_is_the_outline_of_the_minkowski_sum(lo, hi, r):
    outline = plot.rounded_rectangle(np.array(lo), np.array(hi), r, points_per_corner=32)
    # every vertex lies at distance r from the rectangle (box_distances of the extruded rectangle)
    points = np.column_stack([outline, np.zeros(len(outline))])
    dist = box_distances(points, np.array([[lo[0], lo[1], -1.0]]), np.array([[hi[0], hi[1], 1.0]]))[:, 0]
    np.testing.assert_allclose(dist, r, atol=1e-12)
    # counter-clockwise, and the area of w·h + 2r(w + h) + πr² (inscribed arcs: a little less)
    x, y = outline[:, 0], outline[:, 1]
    area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    w, h = hi[0] - lo[0], hi[1] - lo[1]
    exact = w * h + 2 * r * (w + h) + np.pi * r ** 2
    assert 0 < exact - area <= 0.002 * np.pi * r ** 2
    with pytest.raises(InputError) as info:
        plot.rounded_rectangle(np.array(hi) + 1.0, np.array(lo), r)
    assert info.value.field == "rectangle"


def test_measured_jerk_is_exact_for_constant_jerk():
    t = np.arange(0.0, 2.0, 0.01)
    jerk = np.array([1.5, -0.5, 3.0])
    v = np.array([0.2, 0.0, -0.1]) + np.outer(t, [0.3, 0.1, 0.0]) + 0.5 * np.outer(t ** 2, jerk)
    times, estimate = plot.measured_jerk(t, v, step_s=0.05)
    assert len(times) > 30 and times[0] == pytest.approx(0.05)
    np.testing.assert_allclose(estimate, np.tile(jerk, (len(times), 1)), atol=1e-6)
    with pytest.raises(InputError):
        plot.measured_jerk(t[::-1], v)


# ----------------------------------------------------------------------------------------- a synthetic log

def write_flight(path: Path, scene, poses: int = 200, plans: int = 10) -> None:
    """A straight flight at SPEED_MPS along +x: poses at 100 Hz, a zero-jerk plan every 0.1 s from the pose."""
    start = np.array([-1.5, -1.5, 1.0])
    with McapRecorder(path, scene) as recorder:
        for i in range(poses):
            t_ns = T0_NS + i * 10_000_000
            position = start + [SPEED_MPS * i * 0.01, 0.0, 0.0]
            pose = m.Pose(stamp_ns=t_ns, seq=i, capture_ns=t_ns, position_m=position,
                          orientation_xyzw=[0.0, 0.0, 0.0, 1.0], velocity_mps=[SPEED_MPS, 0.0, 0.0])
            recorder.record(render("pose", vehicle="cf1"), m.encode(pose), t_ns)
            if i % 10 == 0 and i // 10 < plans:
                x0 = np.concatenate([position, [SPEED_MPS, 0.0, 0.0], np.zeros(3)])
                plan = m.Trajectory(stamp_ns=t_ns, seq=i, plan_id=i, epoch_ns=T0_NS, t0_ns=t_ns, dt_s=0.05,
                                    x0=x0, jerk_mps3=np.zeros((12, 3)), committed_stages=2, method="hf",
                                    solve_ms=0.3, x0_source="reference")
                recorder.record(render("accepted", vehicle="cf1"), m.encode(plan), t_ns)


def test_the_recorded_scene_is_found_by_name_when_its_source_is_gone(tmp_path):
    copy = tmp_path / "arena.toml"
    shutil.copy(ARENA, copy)
    write_flight(tmp_path / "flight.mcap", load_scene(copy))
    copy.unlink()
    log = plot.load_flight(tmp_path / "flight.mcap")
    assert log.scene.source == ARENA and log.scene.content_hash == load_scene(ARENA).content_hash
    assert len(log.poses) == 200 and len(log.plans) == 10 and log.t_ref_ns == T0_NS
    # the reference: plans of 0.1 s each (the last one to its horizon's end, 0.9 + 0.6 s), straight at SPEED_MPS
    assert log.reference.start_s == 0.0 and log.reference.end_s == pytest.approx(1.5)
    p, v, _a, j = log.reference.sample(np.linspace(0.0, 1.5, 31))
    np.testing.assert_allclose(p[:, 0], -1.5 + SPEED_MPS * np.linspace(0.0, 1.5, 31), atol=1e-12)
    np.testing.assert_allclose(v, np.tile([SPEED_MPS, 0.0, 0.0], (31, 1)), atol=1e-12)
    np.testing.assert_allclose(j, 0.0)
    paths = plot.plot_flight(log, tmp_path / "figures")
    assert [p.name for p in paths] == list(plot.FIGURES) and all(p.stat().st_size > 10_000 for p in paths)


def test_a_scene_with_another_hash_is_refused(tmp_path):
    changed = tmp_path / "arena.toml"
    arena = tomllib.loads(shipped_scene("arena").read_text())
    changed.write_text(scene_text(base=arena, vehicle={"safety_margin": 0.07}))
    write_flight(tmp_path / "flight.mcap", load_scene(ARENA))
    with pytest.raises(InputError) as info:
        plot.load_flight(tmp_path / "flight.mcap", scene_path=changed)
    assert info.value.field == "--scene" and "differs" in info.value.reason
    write_flight(tmp_path / "other.mcap", load_scene(changed))      # recorded with the changed file ...
    changed.unlink()                                                # ... which is gone: the shipped one differs
    with pytest.raises(InputError) as info:
        plot.load_flight(tmp_path / "other.mcap")
    assert info.value.field == "mcap" and "not found" in info.value.reason and "--scene" in info.value.reason


def test_a_log_without_a_scene_needs_one_given(tmp_path):
    write_flight(tmp_path / "flight.mcap", None)
    with pytest.raises(InputError) as info:
        plot.load_flight(tmp_path / "flight.mcap")
    assert "stored no scene" in info.value.reason
    assert plot.load_flight(tmp_path / "flight.mcap", scene_path=ARENA).scene.name == "arena"


def test_missing_incomplete_and_cut_short_logs_are_input_errors(tmp_path):
    with pytest.raises(InputError) as info:
        run_plot(str(tmp_path / "none.mcap"), "--out", str(tmp_path / "out"))
    assert info.value.field == "mcap" and "no such file" in info.value.reason
    write_flight(tmp_path / "one_pose.mcap", load_scene(ARENA), poses=1, plans=1)
    with pytest.raises(InputError) as info:
        run_plot(str(tmp_path / "one_pose.mcap"), "--out", str(tmp_path / "out"))
    assert "1 poses" in info.value.reason
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(SHORT_MCAP.read_bytes()[: SHORT_MCAP.stat().st_size * 2 // 3])
    with pytest.raises(InputError) as info:
        run_plot(str(cut), "--out", str(tmp_path / "out"))
    assert "cut short" in info.value.reason and "--allow-truncated" in info.value.reason
    assert not (tmp_path / "out").exists()
    assert run_plot(str(cut), "--out", str(tmp_path / "out"), "--allow-truncated") == 0
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(plot.FIGURES)


# ------------------------------------------------------------------------------------------ shipped flight

def _pixels_near(image: np.ndarray, color: str, tol: float = 0.06) -> int:
    rgb = image[..., :3]
    return int((np.abs(rgb - np.array(to_rgb(color))).max(axis=-1) <= tol).sum())


def test_plot_of_the_shipped_flight_writes_readable_figures(tmp_path, capsys):
    out = tmp_path / "figures"
    assert run_plot(str(SHORT_MCAP), "--out", str(out)) == 0
    printed = capsys.readouterr().out.split()
    assert printed == [str(out / name) for name in plot.FIGURES]
    images = {name: mpimg.imread(out / name) for name in plot.FIGURES}
    for name, image in images.items():
        assert image.ndim == 3 and image.shape[0] > 500 and image.shape[1] > 700, name
        assert len(np.unique(image[..., :3].reshape(-1, 3), axis=0)) > 200, name     # not blank
        assert _pixels_near(image, plot.EXECUTED_COLOR) > 200, name
        assert _pixels_near(image, plot.PLANNED_COLOR) > 100, name
    # the four raw boxes (translucent over white) and their inflated outlines
    def fill(alpha: float) -> tuple[float, ...]:
        return tuple(alpha * c + (1.0 - alpha) for c in to_rgb(plot.RAW_COLOR))
    assert _pixels_near(images["top.png"], fill(plot.TOP_RAW_ALPHA), 0.03) > 4 * 2000
    assert _pixels_near(images["top.png"], plot.INFLATED_COLOR, 0.1) > 500
    assert _pixels_near(images["side.png"], fill(plot.SIDE_RAW_ALPHA), 0.03) > 2000
