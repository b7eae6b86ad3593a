"""Each verification regime's starts satisfy its definition, judged by the simulator's own
in-view test (image, front of camera, line of sight) on the embedded room."""

import numpy as np
import pytest

from singer.learn.regimes import (RegimeError, absent_queries, distractor_starts, free_starts, object_target,
                                  search_starts)
from singer.sim import frames
from singer.sim.camera import Camera
from singer.sim.collision import DistanceField
from singer.sim.episode import Episode
from singer.sim.room import build_room


@pytest.fixture(scope="module")
def world():
    room = build_room(0)
    return room, DistanceField.from_scene(room), Camera.scaled(64, 36)


def _sees(world, target, state):
    scene, field, camera = world
    return Episode(scene, target, state, field=field, camera=camera, max_steps=1).target_in_view(state)


def test_search_starts_have_the_target_out_of_view_and_findable(world):
    scene, field, camera = world
    target = scene.target("green clock")
    starts = search_starts(scene, field, camera, target, 6, np.random.default_rng(1), altitude_band=(1.0, 1.4))
    box = scene.start_regions["seen"]
    for s in starts:
        assert np.all(s[:3] >= box[0]) and np.all(s[:3] <= box[1])
        assert 1.0 <= s[2] <= 1.4 and field.clearance(s[None, :3])[0] >= 0.45
        assert not _sees(world, target, s)
        # Some heading at the same place sees it: a full turn finds the target.
        assert any(_sees(world, target, frames.hover_state(s[:3], y)) for y in np.linspace(-np.pi, np.pi, 72))
    again = search_starts(scene, field, camera, target, 6, np.random.default_rng(1), altitude_band=(1.0, 1.4))
    np.testing.assert_array_equal(np.stack(starts), np.stack(again))


def test_distractor_starts_face_the_look_alike_not_the_target(world):
    scene, field, camera = world
    target = scene.target("green clock")
    distractor = scene.distractors["green clock"][0]
    assert distractor == "red clock"
    starts = distractor_starts(scene, field, camera, target, distractor, 4, np.random.default_rng(2),
                               altitude_band=(1.0, 1.4))
    look_alike = object_target(scene, distractor)
    for s in starts:
        assert _sees(world, look_alike, s) and not _sees(world, target, s)


def test_absent_queries_name_no_label(world):
    scene = world[0]
    queries = absent_queries(scene)
    assert queries == ["red chair", "blue bicycle"]
    names = {n.lower() for n in scene.label_names}
    assert not names & {q.lower() for q in queries}


def test_free_starts_keep_clear_of_obstacles(world):
    scene, field, _ = world
    starts = free_starts(scene, field, 5, np.random.default_rng(3), altitude_band=(1.0, 1.4))
    assert len(starts) == 5 and all(field.clearance(s[None, :3])[0] >= 0.45 for s in starts)


def test_regime_errors_are_bad_input(world):
    scene, field, camera = world
    with pytest.raises(RegimeError, match="no start region 'nowhere'"):
        search_starts(scene, field, camera, scene.targets[0], 1, np.random.default_rng(0), region="nowhere")
    with pytest.raises(RegimeError, match="not in the scene"):
        object_target(scene, "purple cow")
    assert RegimeError.exit_code == 2
