import numpy as np
import pytest

from singer.expert.plan import (
    PlanningError, branch_distance, farthest_point_order, goal_pose, plan_branches, plan_path,
    plan_paths, unseen_launches, _merge_close_nodes)
from singer.sim.collision import DistanceField
from singer.sim.scene import Target

BOUNDS = np.array([[0.0, 0.0, 0.0], [4.0, 3.0, 2.0]])
BAND = (0.7, 1.3)
GOAL = np.array([3.2, 1.5, 1.0])
CLEARANCE = 0.45
NBRANCHES = 12
ITERATIONS = 2000


def _grid(a_range, b_range, step):
    a, b = np.meshgrid(np.arange(*a_range, step), np.arange(*b_range, step))
    return a.ravel(), b.ravel()


def _wall_with_gap():
    # Wall at x = 2 across the room, with a 1.8 m wide gap (y 0.6 .. 2.4); a pillar at (1, 1.5).
    y, z = _grid((0.0, 3.01), (0.0, 2.01), 0.04)
    keep = (y < 0.6) | (y > 2.4)
    wall = np.stack([np.full(keep.sum(), 2.0), y[keep], z[keep]], axis=1)
    angle, z = _grid((0.0, 2 * np.pi), (0.0, 2.01), 0.1)
    pillar = np.stack([1.0 + 0.2 * np.cos(angle), 1.5 + 0.2 * np.sin(angle), z], axis=1)
    return np.concatenate([wall, pillar])


@pytest.fixture(scope="module")
def field():
    return DistanceField.from_points(_wall_with_gap(), BOUNDS)


@pytest.fixture(scope="module")
def branches(field):
    return plan_branches(field, GOAL, nbranches=NBRANCHES, seed=11, altitude_band=BAND,
                         clearance=CLEARANCE, max_iterations=ITERATIONS)


def _dense(polyline, step=0.05):
    pieces = [np.linspace(a, b, max(int(np.ceil(np.linalg.norm(b - a) / step)), 1) + 1)
              for a, b in zip(polyline[:-1], polyline[1:])]
    return np.concatenate(pieces)


# ------------------------------------------------------------------ goal pose
def _cluster(center, half=0.1, step=0.04):
    axis = np.arange(-half, half + 1e-9, step)
    g = np.stack(np.meshgrid(axis, axis, axis), axis=-1).reshape(-1, 3)
    return g + center


def test_goal_pose_on_circle_facing_target():
    centroid = np.array([2.0, 1.5, 0.3])
    field = DistanceField.from_points(_cluster(centroid), BOUNDS)
    target = Target("crate", 1, centroid, r1=1.0, r2=0.45)
    position, yaw = goal_pose(target, field, rng=0)
    assert np.hypot(*(position[:2] - centroid[:2])) == pytest.approx(1.0)
    assert position[2] == pytest.approx(0.8)  # target height clipped into the band
    assert field.clearance(position) >= 0.45 and field.in_bounds(position)
    assert np.allclose([np.cos(yaw), np.sin(yaw)], (centroid[:2] - position[:2]) / 1.0)
    again, _ = goal_pose(target, field, rng=0)
    assert np.array_equal(position, again)
    fixed, _ = goal_pose(target, field, altitude=1.1, rng=0)
    assert fixed[2] == pytest.approx(1.1)


def test_goal_pose_needs_line_of_sight():
    # A screen at x = 2.5 hides the target from the +x candidates, which have the most
    # clearance (0.76 m); walls at y = 0.1, 2.9 and x = 0.25 leave visible ones of ~0.6 m.
    centroid = np.array([2.0, 1.5, 1.0])
    y, z = _grid((1.1, 1.91), (0.0, 2.01), 0.04)
    screen = np.stack([np.full_like(y, 2.5), y, z], axis=1)
    x, z = _grid((0.0, 4.01), (0.0, 2.01), 0.04)
    side_walls = [np.stack([x, np.full_like(x, w), z], axis=1) for w in (0.1, 2.9)]
    y, z = _grid((0.0, 3.01), (0.0, 2.01), 0.04)
    back_wall = np.stack([np.full_like(y, 0.25), y, z], axis=1)
    field = DistanceField.from_points(np.concatenate([screen, back_wall, *side_walls]), BOUNDS)
    target = Target("crate", 1, centroid, r1=1.3, r2=0.45)
    position, _ = goal_pose(target, field, rng=3)
    bearing = np.degrees(np.arctan2(position[1] - centroid[1], position[0] - centroid[0])) % 360
    assert 135 <= bearing <= 225
    assert field.clearance(position) >= 0.45
    assert field.segment_clear(position, centroid + 0.4 * (position - centroid) / 1.3, 0.05, 0.05)


def test_goal_pose_fails_when_target_is_enclosed():
    centroid = np.array([2.0, 1.5, 1.0])
    angle, z = _grid((0.0, 2 * np.pi), (0.0, 2.01), 0.03)
    ring = np.stack([2.0 + 0.6 * np.cos(angle), 1.5 + 0.6 * np.sin(angle), z], axis=1)
    field = DistanceField.from_points(ring, BOUNDS)
    with pytest.raises(PlanningError, match="green clock") as info:
        goal_pose(Target("green clock", 1, centroid, r1=1.2, r2=0.45), field, rng=0)
    assert info.value.exit_code == 2
    assert isinstance(info.value, ValueError)


# ------------------------------------------------------------------ branches
def test_branch_edges_keep_clearance(field, branches):
    for branch in branches:
        dense = _dense(branch)
        assert field.clearance(dense).min() >= CLEARANCE
        assert np.all(field.in_bounds(dense))
        assert np.all((branch[:, 2] >= BAND[0] - 1e-9) & (branch[:, 2] <= BAND[1] + 1e-9))


def test_branches_end_at_goal_and_are_spread(branches):
    assert len(branches) == NBRANCHES
    for branch in branches:
        assert np.array_equal(branch[-1], GOAL)
        assert np.sum(np.linalg.norm(np.diff(branch, axis=0), axis=1)) >= 1.0
    ends = np.array([b[0] for b in branches])
    gaps = np.linalg.norm(ends[:, None] - ends[None], axis=2) + np.eye(NBRANCHES) * 1e9
    assert gaps.min() > 0.5
    # The tree grew through the gap: some branches start behind the wall, far from the goal.
    assert np.any(ends[:, 0] < 1.5)


def test_branches_reproducible_for_a_seed(field, branches):
    again = plan_branches(field, GOAL, nbranches=NBRANCHES, seed=11, altitude_band=BAND,
                          clearance=CLEARANCE, max_iterations=ITERATIONS)
    assert all(np.array_equal(a, b) for a, b in zip(branches, again))
    other = plan_branches(field, GOAL, nbranches=NBRANCHES, seed=12, altitude_band=BAND,
                          clearance=CLEARANCE, max_iterations=ITERATIONS)
    assert not all(a.shape == b.shape and np.array_equal(a, b) for a, b in zip(branches, other))


def test_branches_respect_start_region_avoid_region_and_fixed_altitude(field):
    region = np.array([[0.3, 0.3, 0.8], [1.7, 2.7, 1.2]])
    avoid = np.array([[0.3, 2.0, 0.8], [1.0, 2.7, 1.2]])
    stats = {}
    found = plan_branches(field, GOAL, nbranches=5, seed=2, fixed_altitude=1.0, clearance=CLEARANCE,
                          max_iterations=ITERATIONS, start_region=region, avoid_region=avoid,
                          avoid_margin=0.3, stats=stats)
    assert len(found) == 5 and stats["iterations"] == ITERATIONS
    for branch in found:
        assert np.all(branch[:, 2] == 1.0)
        assert np.all((branch[0] >= region[0]) & (branch[0] <= region[1]))
        dense = _dense(branch, 0.02)
        gap = np.maximum(np.maximum(avoid[0] - dense, dense - avoid[1]), 0.0)
        assert np.linalg.norm(gap, axis=1).min() >= 0.3 - 0.01
        assert field.clearance(dense).min() >= CLEARANCE


def test_branch_errors(field):
    with pytest.raises(PlanningError, match="clearance"):
        plan_branches(field, [2.0, 0.3, 1.0], nbranches=3, seed=0, altitude_band=BAND)
    with pytest.raises(PlanningError, match="outside the flight volume"):
        plan_branches(field, [3.2, 1.5, 1.5], nbranches=3, seed=0, altitude_band=BAND)
    with pytest.raises(PlanningError, match="raise max_iterations"):
        plan_branches(field, GOAL, nbranches=500, seed=0, altitude_band=BAND, max_iterations=100)


def test_merge_drops_close_nodes_in_free_space():
    path = np.stack([np.linspace(0, 2.0, 21), np.zeros(21), np.ones(21)], axis=1)
    merged = _merge_close_nodes(path, lambda a, b: True, 0.25)
    gaps = np.linalg.norm(np.diff(merged, axis=0), axis=1)
    assert np.array_equal(merged[0], path[0]) and np.array_equal(merged[-1], path[-1])
    assert gaps.min() >= 0.25
    # Where no shortcut is valid, every node stays.
    assert len(_merge_close_nodes(path, lambda a, b: False, 0.25)) == 21


def test_farthest_point_order_spreads():
    points = np.array([[0.0, 0, 0], [0.1, 0, 0], [5.0, 0, 0], [0, 5.0, 0], [0.2, 0, 0]])
    order = farthest_point_order(points, 3, np.random.default_rng(0))
    # Whatever the first pick, the two far-away points join it.
    assert {2, 3} <= set(order) and len(set(order)) == 3
    assert order == farthest_point_order(points, 3, np.random.default_rng(0))


# ------------------------------------------------------------------ launches and paths
def test_unseen_launches_off_branches_with_paths(field, branches):
    region = np.array([[0.3, 0.3, 0.8], [1.6, 2.7, 1.2]])
    launches = unseen_launches(field, region, branches, 4, rng=5, min_branch_distance=0.3,
                               goal_position=GOAL, seed=1, altitude_band=BAND)
    assert len(launches) == 4
    launches = np.array(launches)
    assert np.all((launches >= region[0]) & (launches <= region[1]))
    assert field.clearance(launches).min() >= CLEARANCE
    # Independent check of the branch distance on densely sampled polylines.
    dense = np.concatenate([_dense(b, 0.01) for b in branches])
    nearest = np.linalg.norm(launches[:, None] - dense[None], axis=2).min(axis=1)
    assert nearest.min() >= 0.3 - 1e-3
    assert np.allclose(branch_distance(launches, branches), nearest, atol=0.01)
    paths = plan_paths(field, launches, GOAL, seed=1, altitude_band=BAND)
    for start, path in zip(launches, paths):
        assert path is not None
        assert np.array_equal(path[0], start) and np.array_equal(path[-1], GOAL)
        assert field.clearance(_dense(path)).min() >= CLEARANCE
        assert np.linalg.norm(np.diff(path, axis=0), axis=1).max() <= 0.5 + 1e-9


def test_plan_path_through_gap(field):
    start = np.array([0.6, 0.6, 0.9])
    path = plan_path(field, start, GOAL, seed=4, altitude_band=BAND)
    assert np.array_equal(path[0], start) and np.array_equal(path[-1], GOAL)
    dense = _dense(path)
    assert field.clearance(dense).min() >= CLEARANCE
    crossing = dense[np.argmin(np.abs(dense[:, 0] - 2.0))]
    assert 0.6 < crossing[1] < 2.4  # through the gap, not the wall
    with pytest.raises(PlanningError, match="clearance"):
        plan_path(field, [2.0, 0.3, 1.0], GOAL, seed=4, altitude_band=BAND)
