"""Field files: round trips, checksum and schema checks, damaged and foreign files, Field validation."""
from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hfmpc.common.errors import InputError
from hfmpc.common.dijkstra import solve_dijkstra
from hfmpc.services.field.fieldfile import Field, _canonical_json, _checksum, load_field, save_field
from hfmpc.services.field.query import dijkstra_directions, harmonic_directions

ORIGIN = np.array([0.0, -1.5, 0.25])
H = 0.125


def provenance(**overrides):
    meta = {"scene_name": "tiny", "scene_hash": "ab" * 32, "goal_center": [0.5, 0.0, 0.5], "goal_radius": 0.2,
            "solver": "fast", "tol": 1e-9, "sweeps": 40, "residual": 3e-10, "build_seconds": 0.01}
    meta.update(overrides)
    return meta


def harmonic_field(seed=0, shape=(6, 5, 4)):
    rng = np.random.default_rng(seed)
    u = -rng.random(shape) * 30.0
    u[rng.random(shape) < 0.3] = -np.inf
    return Field(method="harmonic", meta=provenance(), origin=ORIGIN, h=H, shape=shape, u=u)


def dijkstra_field(seed=0, shape=(6, 5, 4)):
    rng = np.random.default_rng(seed)
    omega = rng.random(shape) < 0.8
    goal = np.zeros(shape, dtype=bool)
    goal[tuple(np.argwhere(omega)[0])] = True
    solution = solve_dijkstra(omega, goal, H)
    return Field(method="dijkstra", meta=provenance(solver="dijkstra", tol=None, sweeps=None, residual=None),
                 origin=ORIGIN, h=H, shape=shape, direction=solution.direction, cost=solution.cost)


def query_points(shape, k=200, seed=5):
    rng = np.random.default_rng(seed)
    return ORIGIN + rng.random((k, 3)) * H * np.array(shape)


def rewrite(path, *, meta=None, drop=(), arrays=None, keep_checksum=True, **meta_changes):
    """Rewrite a field file's npz members: edit metadata/arrays, optionally recomputing a valid checksum."""
    with np.load(path, allow_pickle=False) as npz:
        members = {name: npz[name] for name in npz.files}
    info = json.loads(members["meta"].tobytes()) if meta is None else meta
    info.update(meta_changes)
    meta_bytes = _canonical_json(info)
    members["meta"] = np.frombuffer(meta_bytes, dtype=np.uint8)
    members.update(arrays or {})
    for name in drop:
        members.pop(name)
    if not keep_checksum:
        data = {k: v for k, v in members.items() if k not in ("meta", "checksum")}
        members["checksum"] = np.frombuffer(_checksum(meta_bytes, data).encode(), dtype=np.uint8)
    with open(path, "wb") as f:
        np.savez(f, **members)


@pytest.mark.parametrize("make", [harmonic_field, dijkstra_field])
def test_round_trip_keeps_arrays_metadata_and_answers(tmp_path, make):
    field = make()
    path = tmp_path / "f.field"
    save_field(path, field)
    assert path.exists() and not (tmp_path / "f.field.npz").exists()
    loaded = load_field(path)
    assert loaded.method == field.method and loaded.h == field.h and loaded.shape == field.shape
    np.testing.assert_array_equal(loaded.origin, field.origin)
    for name, array in field.arrays().items():
        np.testing.assert_array_equal(getattr(loaded, name), array)
        assert getattr(loaded, name).dtype == np.float64
    assert loaded.info() == field.info()
    json.dumps(loaded.info())
    points = query_points(field.shape)
    np.testing.assert_array_equal(loaded.directions(points), field.directions(points))


def test_harmonic_field_keeps_minus_inf_and_queries_like_the_free_function(tmp_path):
    field = harmonic_field(3)
    save_field(tmp_path / "h.npz", field)
    loaded = load_field(tmp_path / "h.npz")
    assert np.isneginf(loaded.u).sum() == np.isneginf(field.u).sum() > 0
    points = query_points(field.shape)
    np.testing.assert_array_equal(loaded.directions(points), harmonic_directions(field.u, ORIGIN, H, points))
    dfield = dijkstra_field(3)
    np.testing.assert_array_equal(dfield.directions(points), dijkstra_directions(dfield.direction, ORIGIN, H, points))


def test_info_carries_the_spec_metadata():
    info = harmonic_field().info()
    for key in ("schema", "method", "origin", "h", "shape", "scene_name", "scene_hash", "goal_center", "solver",
                "tol", "sweeps", "residual", "build_seconds"):
        assert key in info
    assert info["schema"] == 1 and info["shape"] == [6, 5, 4] and info["origin"] == ORIGIN.tolist()


def _flip(path, offset):
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


def _member_data_offset(path, member):
    with zipfile.ZipFile(path) as z:
        entry = z.getinfo(member)
    with open(path, "rb") as f:
        f.seek(entry.header_offset + 26)
        name_len, extra_len = np.frombuffer(f.read(4), dtype="<u2")
    return entry.header_offset + 30 + int(name_len) + int(extra_len), entry.compress_size


@pytest.mark.parametrize("member", ["u.npy", "meta.npy", "checksum.npy"])
def test_a_flipped_byte_in_any_member_is_an_input_error_naming_the_file(tmp_path, member):
    path = tmp_path / "f.npz"
    save_field(path, harmonic_field())
    start, size = _member_data_offset(path, member)
    _flip(path, start + size // 2)
    with pytest.raises(InputError) as info:
        load_field(path)
    assert info.value.field == "field file" and info.value.value == str(path)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(position=st.floats(0.0, 1.0, exclude_max=True))
def test_any_flipped_byte_is_detected_or_harmless(tmp_path, position):
    # bytes outside the members' content (zip timestamps, for instance) may change without effect; everything
    # else must be caught: the load either fails with InputError or returns exactly the saved field
    path = tmp_path / "fuzz.npz"
    field = dijkstra_field(1)
    save_field(path, field)
    _flip(path, int(position * path.stat().st_size))
    try:
        loaded = load_field(path)
    except InputError as exc:
        assert exc.field == "field file"
        return
    assert loaded.info() == field.info()
    for name, array in field.arrays().items():
        np.testing.assert_array_equal(getattr(loaded, name), array)


def test_edited_metadata_or_array_without_a_new_checksum_is_rejected(tmp_path):
    path = tmp_path / "f.npz"
    save_field(path, harmonic_field())
    rewrite(path, h=0.25)
    with pytest.raises(InputError, match="checksum"):
        load_field(path)
    save_field(path, harmonic_field())
    u = load_field(path).u.copy()
    u[1, 1, 1] = -1.0
    rewrite(path, arrays={"u": u})
    with pytest.raises(InputError, match="checksum"):
        load_field(path)


def test_wrong_schema_missing_arrays_and_bad_content_are_rejected(tmp_path):
    path = tmp_path / "f.npz"
    cases = [
        (dict(schema=2, keep_checksum=False), "schema"),
        (dict(drop=("u",), keep_checksum=False), "missing array 'u'"),
        (dict(drop=("checksum",)), "missing array 'checksum'"),
        (dict(method="potential", keep_checksum=False), "unknown method"),
        (dict(shape=[6, 5, 5], keep_checksum=False), "invalid content"),
        (dict(arrays={"u": np.full((6, 5, 4), np.nan)}, keep_checksum=False), "invalid content"),
        (dict(arrays={"extra": np.zeros(3)}, keep_checksum=False), "unexpected arrays"),
    ]
    for change, message in cases:
        save_field(path, harmonic_field())
        rewrite(path, **change)
        with pytest.raises(InputError, match=message) as info:
            load_field(path)
        assert info.value.value == str(path)


def test_foreign_missing_and_truncated_files_are_rejected(tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("not a field\n")
    npy = tmp_path / "array.npy"
    np.save(npy, np.zeros(3))
    truncated = tmp_path / "cut.npz"
    save_field(truncated, harmonic_field())
    truncated.write_bytes(truncated.read_bytes()[:200])
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, meta=np.array([{"a": 1}], dtype=object))
    for path in (text, npy, truncated, pickled, tmp_path / "missing.npz", tmp_path):
        with pytest.raises(InputError) as info:
            load_field(path)
        assert info.value.field == "field file" and info.value.value == str(path)


def test_unwritable_destination_is_an_input_error(tmp_path):
    with pytest.raises(InputError):
        save_field(tmp_path / "no" / "such" / "dir.npz", harmonic_field())


def test_field_validates_its_parts_and_is_read_only():
    field = harmonic_field()
    with pytest.raises(ValueError):
        field.u[0, 0, 0] = 0.0
    with pytest.raises(TypeError):
        field.meta["solver"] = "other"
    u = field.u.copy()
    d = dijkstra_field()
    cases = [
        (dict(method="potential", u=u), "method"),
        (dict(method="harmonic", u=u, cost=d.cost), "arrays"),
        (dict(method="dijkstra", u=u), "arrays"),
        (dict(method="harmonic", u=u[:, :, :3]), "u"),
        (dict(method="dijkstra", direction=d.direction, cost=-d.cost), None),
        (dict(method="harmonic", u=u, meta=provenance(h=0.5)), "meta['h']"),
        (dict(method="harmonic", u=u, meta={"scene_name": "x"}), "meta['scene_hash']"),
        (dict(method="harmonic", u=u, meta=provenance(residual=float("nan"))), "meta"),
        (dict(method="harmonic", u=u, shape=(6, 5)), "shape"),
        (dict(method="harmonic", u=u, h=0.0), "h"),
    ]
    for change, field_name in cases:
        kwargs = dict(meta=provenance(), origin=ORIGIN, h=H, shape=(6, 5, 4)) | change
        with pytest.raises(InputError) as info:
            Field(**kwargs)
        if field_name is not None:
            assert info.value.field == field_name
        else:
            assert info.value.field.startswith("cost[")
