import numpy as np
import pytest

from singer.sim import room_checks
from singer.sim.collision import DistanceField
from singer.sim.room import LABEL_NAMES, build_room
from singer.sim.scene import SH_C0


@pytest.fixture(scope="module")
def room():
    return build_room(0)


@pytest.fixture(scope="module")
def field(room):
    return DistanceField.from_scene(room)


_goal_points = room_checks.goal_points


def test_deterministic_in_seed(room):
    again = build_room(0)
    for name in ("means", "log_scales", "quats", "opacity_logits", "sh", "labels"):
        np.testing.assert_array_equal(getattr(again, name), getattr(room, name))
    assert [t.centroid.tolist() for t in again.targets] == [t.centroid.tolist() for t in room.targets]
    other = build_room(1)
    assert not np.array_equal(other.means, room.means)
    assert not np.array_equal(other.sh, room.sh)


def test_arrays_are_well_formed(room):
    n = room.num_gaussians
    assert 30_000 <= n <= 60_000
    assert room.means.shape == (n, 3) and room.means.dtype == np.float32
    assert room.log_scales.shape == (n, 3) and room.quats.shape == (n, 4)
    assert room.sh.shape == (n, 1, 3) and room.sh_degree == 0
    assert room.labels.dtype == np.int32 and room.labels.max() < len(room.label_names)
    np.testing.assert_allclose(np.linalg.norm(room.quats, axis=1), 1.0, atol=1e-5)
    assert np.all(room.opacities() > 0.9)
    rgb = 0.5 + SH_C0 * room.sh[:, 0, :]
    assert rgb.min() >= -1e-6 and rgb.max() <= 1 + 1e-6
    # Flat sheets: the thinnest axis is much thinner than the others.
    scales = np.sort(np.exp(room.log_scales), axis=1)
    assert np.median(scales[:, 0] / scales[:, 1]) < 0.5


def test_density_scales_count():
    sparse = build_room(0, density=0.25)
    assert 0.15 < sparse.num_gaussians / build_room(0).num_gaussians < 0.4
    with pytest.raises(ValueError, match="density"):
        build_room(0, density=0.0)


def test_surfaces_have_texture(room):
    # Images need structure: colour varies within the floor, within the walls, and per label.
    rgb = 0.5 + SH_C0 * room.sh[:, 0, :]
    for name in ("floor", "wall", "ceiling"):
        sel = room.labels == LABEL_NAMES.index(name)
        assert rgb[sel].std(axis=0).mean() > 0.03, name


def test_labels_and_targets(room):
    required = {"floor", "wall", "ceiling", "green clock", "leafblower", "boxes", "green spray bottle",
                "red clock", "cardboard box", "ladder", "shelf", "table", "pillar"}
    assert required <= set(room.label_names)
    counts = np.bincount(room.labels, minlength=len(room.label_names))
    assert np.all(counts > 100)
    assert [t.query for t in room.targets] == ["green clock", "leafblower", "boxes"]
    for t in room.targets:
        assert room.label_names[t.label_id] == t.query
        assert 1.5 <= t.r1 <= 2.5 and t.r2 == pytest.approx(0.45)
        np.testing.assert_allclose(t.centroid, room.means[room.labels == t.label_id].astype(np.float64).mean(axis=0), atol=1e-5)
    clock = room.target("green clock")
    assert 1.5 <= clock.centroid[2] <= 2.0 and clock.centroid[1] > 5.9  # on the north wall
    assert 0.6 < room.target("leafblower").centroid[2] < 1.0  # on its bench
    assert set(room.start_regions) == {"seen", "unseen"}


def test_goal_circles_have_free_space_facing_the_target(room, field):
    for target in room.targets:
        usable = room_checks.usable_goal_poses(room, field, target)
        assert usable >= room_checks.MIN_GOAL_POSES, f"{target.query}: only {usable} usable goal poses"


def test_field_marks_obstacles_occupied_and_middle_free(room, field):
    rng = np.random.default_rng(0)
    for name in ("wall", "floor", "ceiling", "ladder", "shelf", "table", "pillar", "boxes", "leafblower"):
        points = room.means[room.labels == LABEL_NAMES.index(name)].astype(np.float64)
        points = points[rng.choice(len(points), size=min(300, len(points)), replace=False)]
        # Surfaces on the room's shell lie outside the flyable bounds: they collide either way.
        assert np.all(field.collides(points)), name
    assert field.clearance_at(4.0, 3.0, 1.5) > 0.8
    assert not field.collides(np.array([4.0, 3.0, 1.5]))


def test_start_regions_are_free(room, field):
    assert room_checks.start_region_failures(room, field) == []
    for box in room.start_regions.values():
        assert 0.8 <= box[0, 2] and box[1, 2] <= 1.6


def test_targets_reachable_in_sight_and_the_leafblower_behind_obstacles(room, field):
    # Corridors at least 1.2 m wide from both starts to every target's goal circle, and (a
    # policy that sees only the target's heatmap cannot look for it) every target in sight
    # from the seen start.
    assert room_checks.corridor_failures(room, field) == []
    assert room_checks.sight_failures(room) == []
    starts = {name: box.mean(axis=0) for name, box in room.start_regions.items()}

    # Obstacles still stand in the way: no usable leafblower goal is a straight flight with
    # the planner's clearance from either start (the ladder and shelf B flank its corridor).
    for start_name in ("seen", "unseen"):
        start, target = starts[start_name], room.target("leafblower")
        goals = [g for g in _goal_points(target, start[2]) if field.in_bounds(g) and field.clearance_at(*g) >= target.r2]
        assert goals
        for goal in goals:
            assert not field.segment_clear(start, goal, 0.45, 0.05), f"{start_name} -> leafblower is a straight line"
