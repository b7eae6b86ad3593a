"""The room family: deterministic rooms that vary, every one passing the room checks, and an
impossible family named instead of built."""

from dataclasses import replace

import numpy as np
import pytest

from singer.sim import room_checks
from singer.sim.collision import DistanceField
from singer.sim.family import FamilyParams, RoomFamilyError, build_family_room
from singer.sim.room import LABEL_NAMES, TARGET_RADII, build_room


@pytest.fixture(scope="module")
def rooms():
    return [build_family_room(0, i, density=0.5) for i in range(4)]


@pytest.fixture(scope="module")
def embedded():
    scene = build_room(0)
    return scene, DistanceField.from_scene(scene)


def test_a_room_is_a_function_of_family_seed_and_index(rooms):
    again, record = build_family_room(0, 2, density=0.5)
    scene, first = rooms[2]
    assert record == first
    for name in ("means", "log_scales", "quats", "opacity_logits", "sh", "labels"):
        assert np.array_equal(getattr(again, name), getattr(scene, name)), name
    other, _ = build_family_room(1, 2, density=0.5)
    assert other.means.shape != scene.means.shape or not np.array_equal(other.means, scene.means)


def test_rooms_vary_and_keep_the_task(rooms):
    sizes = {tuple(r["size_m"]) for _, r in rooms}
    lights = {r["light"] for _, r in rooms}
    layouts = {tuple(r["obstacles"]) for _, r in rooms}
    assert len(sizes) == len(rooms) and len(lights) == len(rooms) and len(layouts) >= 2
    for scene, record in rooms:
        assert scene.label_names == LABEL_NAMES
        assert [t.query for t in scene.targets] == list(TARGET_RADII)
        assert [t.r1 for t in scene.targets] == list(TARGET_RADII.values())
        for target in scene.targets:
            assert np.all(scene.bounds[0] - 0.3 <= target.centroid) and np.all(target.centroid <= scene.bounds[1] + 0.3)
        size = np.asarray(record["size_m"])
        np.testing.assert_allclose(scene.bounds[1] - scene.bounds[0], size - 0.6, atol=1e-3)  # record: mm
        # the look-alikes and the table stand in every room; the obstacles drawn are there
        present = {scene.label_names[i] for i in np.unique(scene.labels)}
        assert {"red clock", "cardboard box", "green spray bottle", "table"} <= present
        assert set(record["obstacles"]) <= present


def test_every_room_passes_the_checks_the_embedded_room_passes(rooms, embedded):
    assert room_checks.room_failures(*embedded) == {}
    for scene, record in rooms:
        assert room_checks.room_failures(scene, DistanceField.from_scene(scene)) == {}, record


def test_each_check_names_what_fails(embedded, monkeypatch):
    scene, field = embedded
    inside_the_pillar = replace(scene, start_regions={**scene.start_regions,
                                                      "seen": np.array([[5.8, 4.0, 0.9], [6.0, 4.2, 1.3]])})
    assert "start region 'seen'" in room_checks.start_region_failures(inside_the_pillar, field)[0]
    tiny_circle = replace(scene, targets=[replace(t, r1=0.05) if t.query == "green clock" else t for t in scene.targets])
    assert room_checks.goal_pose_failures(tiny_circle, field)[0].startswith("target 'green clock' has 0 usable")
    # the unseen region, from which the ladder hides the leafblower about 40 % of the time
    behind_the_ladder = replace(scene, start_regions={**scene.start_regions, "seen": scene.start_regions["unseen"]})
    reasons = room_checks.sight_failures(behind_the_ladder)
    assert any(r.startswith("target 'leafblower' is in sight from") for r in reasons)
    assert not any("green clock" in r for r in reasons)
    monkeypatch.setattr(room_checks, "CORRIDOR_CLEARANCE", 3.5)  # no room has 7 m passages
    assert any("cannot be reached" in r for r in room_checks.corridor_failures(scene, field))


def test_an_impossible_family_names_the_check(tmp_path):
    crowded = FamilyParams(size_range=((6.5, 6.5), (5.0, 5.0), (2.7, 2.7)), obstacle_range=(9, 9), max_draws=3)
    with pytest.raises(RoomFamilyError, match="no valid room in 3 draws; failed checks: placement 3"):
        build_family_room(0, 0, density=0.5, params=crowded)
    with pytest.raises(RoomFamilyError, match="size_m"):
        build_family_room(0, 0, params=FamilyParams(size_range=((3.0, 3.0), (5.0, 5.0), (2.7, 2.7))))
    with pytest.raises(RoomFamilyError, match="obstacles"):
        build_family_room(0, 0, params=FamilyParams(obstacle_range=(3, 1)))
