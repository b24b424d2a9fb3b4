"""`hfmpc field build|info|query` end to end through hfmpc.services.cli.main on a tiny scene written here."""
from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from hfmpc.services.cli import main
from hfmpc.services.field.fieldfile import load_field
from scene_texts import TINY_SCENE

START = [0.3, 0.3, 0.4]


@pytest.fixture
def scene_path(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY_SCENE)
    return path


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code, err, *fragments):
    """Exit 2 and exactly one error line, the last one on stderr (progress lines may precede it)."""
    assert code == 2
    lines = err.strip().splitlines()
    errors = [line for line in lines if line.startswith("hfmpc: error:")]
    assert len(errors) == 1 and lines[-1] == errors[0], err
    assert all(line.startswith("field build: ") for line in lines[:-1]), err
    for fragment in fragments:
        assert fragment in errors[0]


@pytest.mark.parametrize("method", ["harmonic", "dijkstra"])
def test_build_info_and_query(tmp_path, capsys, scene_path, method):
    out_file = tmp_path / f"tiny-{method}.field"
    report = tmp_path / "report.json"
    code, out, err = run(capsys, "field", "build", scene_path, "--method", method, "--out", out_file,
                         "--json", report)
    assert code == 0, err
    assert "field build:" in err and "domain: 16x12x8" in err           # progress goes to stderr
    assert out_file.exists() and str(out_file) in out
    assert json.loads(report.read_text())["method"] == method

    code, out, err = run(capsys, "field", "info", out_file)
    assert code == 0, err
    info = json.loads(out)
    assert info["method"] == method and info["shape"] == [16, 12, 8] and info["h"] == 0.1
    assert info["scene_name"] == "tiny"
    assert info["scene_hash"] == hashlib.sha256(TINY_SCENE.encode()).hexdigest()
    assert info["origin"] == [0.0, 0.0, 0.0] and info["goal_center"] == [1.3, 0.3, 0.4]
    assert info["omega_voxels"] > 0 and info["build_seconds"] > 0

    rng = np.random.default_rng(0)
    points = np.vstack([START, [0.8, 0.3, 0.4], rng.random((30, 3)) * [1.6, 1.2, 0.8]])
    points_file, directions_file = tmp_path / "p.npy", tmp_path / "d.npy"
    np.save(points_file, points)
    code, out, err = run(capsys, "field", "query", out_file, "--points", points_file, "--out", directions_file)
    assert code == 0, err
    directions = np.load(directions_file)
    assert directions.dtype == np.float64 and directions.shape == points.shape
    np.testing.assert_array_equal(directions, load_field(out_file).directions(points))
    assert directions[0, 1] > 0.3            # at the start the route heads for the gap at +y
    np.testing.assert_array_equal(directions[1], 0.0)          # inside the wall: no guidance
    norms = np.linalg.norm(directions, axis=1)
    assert ((np.abs(norms - 1) < 1e-12) | (norms == 0)).all()


def test_solver_and_tolerance_reach_the_harmonic_solve_and_the_metadata(tmp_path, capsys, scene_path):
    fields = {}
    for solver, tol in (("reference", "1e-7"), ("fast", "1e-10")):
        out_file = tmp_path / f"{solver}.field"
        code, _, err = run(capsys, "field", "build", scene_path, "--method", "harmonic", "--out", out_file,
                           "--solver", solver, "--tol", tol)
        assert code == 0, err
        fields[solver] = load_field(out_file)
        info = fields[solver].info()
        assert info["solver"] == solver and info["tol"] == float(tol)
        assert 0 < info["residual"] <= float(tol) and info["sweeps"] > 0
    assert fields["reference"].info()["sweeps"] > fields["fast"].info()["sweeps"]
    finite = np.isfinite(fields["fast"].u)
    np.testing.assert_array_equal(finite, np.isfinite(fields["reference"].u))
    np.testing.assert_allclose(fields["reference"].u[finite], fields["fast"].u[finite], atol=1e-4)
    code, _, err = run(capsys, "field", "build", scene_path, "--method", "harmonic", "--out", tmp_path / "x.field",
                       "--solver", "magic")
    assert_one_line_error(code, err, "solver", "magic")


def test_resolution_override_and_the_harmonic_only_options(tmp_path, capsys, scene_path):
    out_file = tmp_path / "coarse.field"
    code, _, err = run(capsys, "field", "build", scene_path, "--method", "dijkstra", "--out", out_file,
                       "--resolution", "0.2")
    assert code == 0, err
    assert load_field(out_file).shape == (8, 6, 4)
    code, _, err = run(capsys, "field", "build", scene_path, "--method", "dijkstra", "--out", out_file,
                       "--tol", "1e-8")
    assert_one_line_error(code, err, "tol")


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, scene_path):
    field_file = tmp_path / "f.field"
    assert run(capsys, "field", "build", scene_path, "--method", "dijkstra", "--out", field_file)[0] == 0
    good = np.array([START, START])

    def query(points, *, field=field_file):
        path = tmp_path / "q.npy"
        np.save(path, points)
        return run(capsys, "field", "query", field, "--points", path, "--out", tmp_path / "o.npy")

    assert_one_line_error(*query(good.astype(np.float32))[::2], "--points", "float32")
    assert_one_line_error(*query(good[:, :2])[::2], "--points")
    assert_one_line_error(*query(np.array([START, [0.3, 0.3, 5.0]]))[::2], "points[1]")
    assert_one_line_error(*query(np.array([START, [np.nan, 0.3, 0.4]]))[::2], "points[1]")
    assert_one_line_error(*query(good, field=tmp_path / "missing.field")[::2], "missing.field")
    not_npy = tmp_path / "not.npy"
    not_npy.write_text("1 2 3\n")
    code, _, err = run(capsys, "field", "query", field_file, "--points", not_npy, "--out", tmp_path / "o.npy")
    assert_one_line_error(code, err, "--points")
    damaged = tmp_path / "damaged.field"
    damaged.write_bytes(field_file.read_bytes()[:-100])        # cut into the zip's central directory
    assert_one_line_error(*run(capsys, "field", "info", damaged)[::2], "damaged.field")
    assert_one_line_error(*run(capsys, "field", "build", tmp_path / "nope.toml", "--method", "harmonic",
                               "--out", field_file)[::2], "nope.toml")
    code, _, err = run(capsys, "field", "build", scene_path, "--method", "harmonic", "--out",
                       tmp_path / "no" / "dir" / "f.field")
    assert_one_line_error(code, err, "--out", "cannot write")
