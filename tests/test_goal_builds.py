"""Fields for new goals built on demand (services/field/goal_builds.py), without a network: a FieldBuild gets the
field of the base field's kind and grid that leads to the new goal, served under a new id once; a goal no plan may
end in, a missing scene, an unknown or foreign base field and a flood of goals are refused with the reason."""
from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest

from hfmpc.common.counters import Counters
from hfmpc.common.messages import LATEST_MAP, FieldBuild, FieldBuilt, MapUpdate, decode, encode
from hfmpc.common.resources import shipped_scene
from hfmpc.common.scene import load_scene
from hfmpc.services.field import goal_builds
from hfmpc.services.field.build import build_field
from hfmpc.services.field.goal_builds import GoalFieldBuilder

H = 0.2     # a coarse grid: the builds here take milliseconds
NEW_GOAL = np.array([1.4, -1.2, 1.2])


@pytest.fixture(scope="module")
def scene():
    return load_scene(shipped_scene("arena"))


@pytest.fixture(scope="module")
def base(scene):
    return build_field(scene, "harmonic", resolution=H)


class Rig:
    def __init__(self, scene, fields):
        self.fields = dict(fields)
        self.counters = Counters(logging.getLogger("test_goal_builds"))
        self.builder = GoalFieldBuilder(scene, lambda: dict(self.fields), self.fields.__setitem__, self.counters)

    def ask(self, center, radius=0.3, base_id="main", seq=7, map_version=LATEST_MAP) -> FieldBuilt:
        request = FieldBuild(stamp_ns=1, seq=seq, center_m=np.asarray(center, dtype=float), radius_m=radius,
                             map_version=map_version)
        return decode(self.builder.handle(encode(request), base_id), FieldBuilt)


def test_a_new_goal_gets_a_field_of_the_same_kind_and_grid_leading_there(scene, base):
    rig = Rig(scene, {"main": base})
    built = rig.ask(NEW_GOAL)
    assert built.error == "" and built.field_id == "main-g1" and built.request_seq == 7 and built.build_ms > 0
    field = rig.fields["main-g1"]
    assert field.method == base.method and field.shape == base.shape and field.h == base.h
    np.testing.assert_allclose(field.meta["goal_center"], NEW_GOAL)
    here = np.array([[0.0, -1.2, 1.2]])         # on the way from the middle to the new goal (+x)
    assert field.directions(here)[0, 0] > 0.5
    assert rig.counters.get("builds") == 1


def test_the_same_goal_again_is_the_field_already_served(scene, base):
    rig = Rig(scene, {"main": base})
    first, again = rig.ask(NEW_GOAL), rig.ask(NEW_GOAL)
    assert again.field_id == first.field_id == "main-g1" and len(rig.fields) == 2
    assert rig.ask(NEW_GOAL, radius=0.25).field_id == "main-g2"       # another radius is another goal
    assert rig.counters.get("builds_reused") == 1 and rig.counters.get("builds") == 2


@pytest.mark.parametrize("center, reason", [
    ((5.0, 5.0, 5.0), "FieldBuild.center_m=[5.0, 5.0, 5.0]: outside the workspace shrunk by the inflation"),
    ((1.4, 1.4, 0.05), "outside the workspace shrunk by the inflation"),
])
def test_a_goal_no_plan_may_end_in_is_refused_with_the_reason(scene, base, center, reason):
    rig = Rig(scene, {"main": base})
    built = rig.ask(center)
    assert built.field_id == "" and reason in built.error and len(rig.fields) == 1
    assert rig.counters.get("builds_refused") == 1


def test_a_goal_inside_an_inflated_box_is_refused(scene, base):
    inside = (scene.obstacles_lo[0] + scene.obstacles_hi[0]) / 2
    built = Rig(scene, {"main": base}).ask(inside)
    assert "inside an inflated obstacle" in built.error


def test_builds_need_the_scene_a_loaded_base_field_of_it_and_room(scene, base, monkeypatch):
    assert "was started without --scene" in Rig(None, {"main": base}).ask(NEW_GOAL).error
    rig = Rig(scene, {"main": base})
    assert "is not a field this service serves" in rig.ask(NEW_GOAL, base_id="other").error
    built = rig.ask(NEW_GOAL)
    from_built = rig.ask((-1.0, 1.2, 1.0), base_id=built.field_id)     # built from the field it descends from
    assert from_built.field_id == "main-g2" and rig.fields["main-g2"].meta["base_field"] == "main"
    moved = dataclasses.replace(scene, content_hash="another scene")
    assert "was built from another scene" in Rig(moved, {"main": base}).ask(NEW_GOAL).error
    monkeypatch.setattr(goal_builds, "MAX_BUILT_FIELDS", 1)
    refused = rig.ask((-1.0, -1.2, 1.0))
    assert "serves 1 built fields already" in refused.error and rig.ask(NEW_GOAL).field_id == built.field_id


def test_an_unreadable_request_is_answered_and_counted(scene, base):
    rig = Rig(scene, {"main": base})
    built = decode(rig.builder.handle(b"\x93not a build", "main"), FieldBuilt)
    assert built.field_id == "" and built.error.startswith("unreadable request")
    assert rig.counters.get("malformed") == 1 and len(rig.fields) == 1


def test_a_map_version_gets_its_own_field_and_older_or_unheard_versions_are_refused(scene, base):
    rig = Rig(scene, {"main": base})
    wall = MapUpdate(stamp_ns=1, seq=1, map_version=1, names=("wall",), min_m=np.array([[0.9, -2.0, 0.0]]),
                     max_m=np.array([[1.1, -0.4, 2.0]]), added=("wall",), removed=())
    assert rig.builder.map.apply(wall)
    built = rig.ask(NEW_GOAL)
    assert built.field_id == "main-g1-m1" and rig.fields["main-g1-m1"].meta["map_version"] == 1
    assert rig.ask(NEW_GOAL, map_version=1).field_id == "main-g1-m1"       # the same goal on the same map
    plain = build_field(dataclasses.replace(scene, goal=dataclasses.replace(scene.goal, center=NEW_GOAL,
                                                                            radius=0.3)), "harmonic", resolution=H)
    behind_the_wall = np.array([[0.7, -1.2, 1.2]])      # the old map's field leads straight through it
    assert plain.directions(behind_the_wall)[0, 0] > 0.5
    assert rig.fields["main-g1-m1"].directions(behind_the_wall)[0, 0] < plain.directions(behind_the_wall)[0, 0]
    assert "stale: the map is at version 1" in rig.ask(NEW_GOAL, map_version=0).error
    assert "not held yet" in rig.ask(NEW_GOAL, map_version=2).error
    assert "inside an inflated obstacle" in rig.ask((1.0, -1.0, 1.0)).error


def test_the_build_process_builds_what_build_field_builds_and_stops_a_build_under_way(scene):
    import threading
    import time

    from hfmpc.common.errors import InputError
    from hfmpc.services.field.build_process import BuildProcess

    builds = BuildProcess()
    try:
        child = builds.build(scene, "harmonic", H)
        here = build_field(scene, "harmonic", resolution=H)
        assert np.array_equal(child.u, here.u) and child.meta["goal_center"] == here.meta["goal_center"]
        with pytest.raises(InputError, match="resolution"):
            builds.build(scene, "harmonic", -1.0)
        outcome = []
        waiting = threading.Thread(target=lambda: outcome.append(_reason(builds, scene)))
        waiting.start()
        time.sleep(0.5)         # the build is under way in the child
    finally:
        builds.close()
    waiting.join(timeout=10.0)
    assert not waiting.is_alive() and outcome and "abandoned" in outcome[0]


def _reason(builds, scene) -> str:
    from hfmpc.common.errors import InputError
    try:
        builds.build(scene, "harmonic", 0.02)        # a fine grid: still under way when the pool stops
    except InputError as exc:
        return exc.reason
    return "built"
