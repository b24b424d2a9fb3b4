"""The vehicles file (hfmpc.common.vehicles, docs/hardware.md): the shipped one, transforms, and every bad file
refused with the dotted key and the value."""
from __future__ import annotations

import numpy as np
import pytest

from hfmpc.common.errors import InputError
from hfmpc.common.resources import deploy_dir
from hfmpc.common.vehicles import FrameTransform, load_vehicles

GOOD = """schema = 1
[vehicles.cf1]
backend = "radio"
uri = "radio://0/80/2M/E7E7E7E7E7"
rigid_body = "cf1"
start_m = [0.5, 0.5, 1.0]
yaw_deg = 90.0
[vehicles.cf1.mocap_to_scene]
translation_m = [1.0, -2.0, 0.0]
rotation_xyzw = [0.7071068, 0.0, 0.0, 0.7071068]
[vehicles.cf2]
backend = "sim"
uri = "udp://127.0.0.1:19851"
rigid_body = "cf2"
"""


def write(tmp_path, text):
    path = tmp_path / "vehicles.toml"
    path.write_text(text)
    return path


def test_the_shipped_file_describes_the_simulated_cf1():
    vehicles = load_vehicles(deploy_dir() / "vehicles.toml").vehicles
    assert list(vehicles) == ["cf1"]
    cf1 = vehicles["cf1"]
    assert (cf1.backend, cf1.uri, cf1.rigid_body, cf1.start_m) == ("sim", "udp://127.0.0.1:19850", "cf1", None)
    assert cf1.mocap_to_scene.is_identity


def test_a_full_file_loads_every_field(tmp_path):
    vehicles = load_vehicles(write(tmp_path, GOOD)).vehicles
    cf1, cf2 = vehicles["cf1"], vehicles["cf2"]
    assert cf1.backend == "radio" and cf1.yaw_deg == 90.0
    np.testing.assert_array_equal(cf1.start_m, [0.5, 0.5, 1.0])
    assert cf2.mocap_to_scene.is_identity and cf2.start_m is None and cf2.yaw_deg == 0.0


def test_a_y_up_transform_maps_the_mocap_vertical_onto_the_scene_z():
    """Motive's default frame is Y-up: R = 90° about x takes its y axis to the scene's z."""
    t = FrameTransform(np.array([1.0, -2.0, 0.0]), np.array([0.7071068, 0.0, 0.0, 0.7071068]))
    np.testing.assert_allclose(t.position(np.array([0.0, 1.5, 0.0])), [1.0, -2.0, 1.5], atol=1e-6)
    np.testing.assert_allclose(t.position(np.array([0.0, 0.0, 1.0])), [1.0, -3.0, 0.0], atol=1e-6)
    p = np.array([0.3, -0.7, 2.2])
    np.testing.assert_allclose(t.position_in_mocap(t.position(p)), p, atol=1e-12)
    # A body level in the Y-up frame (identity there) is level in the scene: its body z along the scene's z.
    level = t.orientation(np.array([0.0, 0.0, 0.0, 1.0]))
    from scipy.spatial.transform import Rotation
    np.testing.assert_allclose(Rotation.from_quat(level).apply([0.0, 1.0, 0.0]), [0.0, 0.0, 1.0], atol=1e-6)


@pytest.mark.parametrize("change, field, reason", [
    (("schema = 1", "schema = 2"), "schema", "must be the integer 1"),
    (('backend = "radio"', 'backend = "wifi"'), "vehicles.cf1.backend", "must be one of sim, radio"),
    (('uri = "radio://0/80/2M/E7E7E7E7E7"', 'uri = "udp://127.0.0.1:1"'), "vehicles.cf1.uri",
     "the radio backend needs a radio://"),
    (('uri = "udp://127.0.0.1:19851"', 'uri = "radio://0/80/2M/E7E7E7E7E7"'), "vehicles.cf2.uri",
     "the sim backend needs a udp://"),
    (('rigid_body = "cf2"', 'rigid_body = "cf1"'), "vehicles.cf1.rigid_body", "names the body of another vehicle"),
    (('rigid_body = "cf2"', 'rigid_body = ""'), "vehicles.cf2.rigid_body", "must be a non-empty name"),
    (('rigid_body = "cf2"', 'rigid_body = "a(b)"'), "vehicles.cf2.rigid_body", "without spaces at its ends or"),
    (("start_m = [0.5, 0.5, 1.0]", "start_m = [0.5, 0.5]"), "vehicles.cf1.start_m", "must be 3 finite numbers"),
    (("start_m = [0.5, 0.5, 1.0]", "start_m = [0.5, nan, 1.0]"), "vehicles.cf1.start_m", "must be 3 finite"),
    (("yaw_deg = 90.0", "yaw_deg = 270.0"), "vehicles.cf1.yaw_deg", "must be a number in [-180, 180]"),
    (("yaw_deg = 90.0", "yaw = 90.0"), "vehicles.cf1.yaw", "unknown key"),
    (("rotation_xyzw = [0.7071068, 0.0, 0.0, 0.7071068]", "rotation_xyzw = [1.0, 0.0, 0.0, 1.0]"),
     "vehicles.cf1.mocap_to_scene.rotation_xyzw", "must be a unit quaternion"),
    (("translation_m = [1.0, -2.0, 0.0]", "translation_m = [1.0, -2.0, inf]"),
     "vehicles.cf1.mocap_to_scene.translation_m", "must be 3 finite numbers"),
    (("translation_m = [1.0, -2.0, 0.0]", "scale = 2.0"), "vehicles.cf1.mocap_to_scene.scale", "unknown key"),
    (("[vehicles.cf2]", "[vehicles.map]"), "vehicles.map", "vehicle id: reserved"),
    (("[vehicles.cf2]", '[vehicles."c f"]'), "vehicles.c f", "vehicle id"),
])
def test_a_bad_file_names_the_key_and_the_value(tmp_path, change, field, reason):
    old, new = change
    assert old in GOOD
    with pytest.raises(InputError) as caught:
        load_vehicles(write(tmp_path, GOOD.replace(old, new, 1)))
    assert caught.value.field == field and reason in caught.value.reason, str(caught.value)


@pytest.mark.parametrize("text, field", [
    ("schema = 1\n", "vehicles"),
    ("schema = 1\nvehicles = 3\n", "vehicles"),
    ("schema = 1\n[vehicles.cf1]\nbackend = \"sim\"\nrigid_body = \"cf1\"\n", "vehicles.cf1.uri"),
    ("schema = 1\nfleet = 2\n", "fleet"),
    ("schema = [1\n", "vehicles"),
    ("vehicles = {}\n", "schema"),
    ("schema = 1\nvehicles = {}\n", "vehicles"),
])
def test_missing_and_malformed_parts_are_named(tmp_path, text, field):
    with pytest.raises(InputError) as caught:
        load_vehicles(write(tmp_path, text))
    assert caught.value.field == field, str(caught.value)


def test_an_unreadable_file_is_named(tmp_path):
    with pytest.raises(InputError) as caught:
        load_vehicles(tmp_path / "absent.toml")
    assert caught.value.field == "vehicles" and "cannot read" in caught.value.reason
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe")
    with pytest.raises(InputError, match="not UTF-8"):
        load_vehicles(tmp_path / "bin.toml")


def test_the_quaternion_product_agrees_with_scipy():
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(5)
    for _ in range(50):
        a, b = Rotation.random(random_state=rng), Rotation.random(random_state=rng)
        t = FrameTransform(rotation_xyzw=a.as_quat())
        got = t.orientation(b.as_quat())
        want = (a * b).as_quat()
        assert min(np.abs(got - want).max(), np.abs(got + want).max()) < 1e-12      # q and -q: one rotation
        back = t.orientation_in_mocap(got)
        assert min(np.abs(back - b.as_quat()).max(), np.abs(back + b.as_quat()).max()) < 1e-12
