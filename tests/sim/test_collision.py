import numpy as np
import pytest

from singer.sim.collision import DistanceField, statistical_outlier_mask
from singer.sim.scene import SH_C0, Scene

VOXEL = 0.05
BOUNDS = np.array([[0.0, 0.0, 0.0], [2.0, 2.0, 2.0]])


@pytest.fixture(scope="module")
def point_field():
    return DistanceField.from_points(np.array([[1.0, 1.0, 1.0]]), BOUNDS, voxel=VOXEL)


def test_single_point_clearance_within_a_voxel(point_field):
    rng = np.random.default_rng(0)
    queries = rng.uniform(0.05, 1.95, size=(2000, 3))
    true = np.linalg.norm(queries - 1.0, axis=1)
    got = point_field.clearance(queries)
    assert np.all(np.abs(got - true) <= VOXEL)
    # Conservative: never over-reports by more than half a voxel.
    assert np.all(got - true <= VOXEL / 2)
    assert point_field.clearance(np.array([1.0, 1.0, 1.0])) == 0.0


def test_plane_clearance():
    xs, ys = np.meshgrid(np.arange(0, 2.001, 0.02), np.arange(0, 2.001, 0.02))
    plane = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 0.5)], axis=1)
    field = DistanceField.from_points(plane, BOUNDS, voxel=VOXEL)
    z = np.linspace(0.0, 2.0, 41)
    queries = np.stack([np.full_like(z, 1.0), np.full_like(z, 0.7), z], axis=1)
    true = np.abs(z - 0.5)
    got = field.clearance(queries)
    assert np.all(np.abs(got - true) <= VOXEL)
    assert np.all(got - true <= VOXEL / 2)
    assert field.collides(np.array([1.0, 1.0, 0.55]))
    assert not field.collides(np.array([1.0, 1.0, 1.2]))


def test_out_of_bounds_is_zero_and_collides(point_field):
    outside = np.array([[-0.01, 1.0, 1.0], [1.0, 2.01, 1.0], [1.0, 1.0, 5.0], [3.0, 3.0, 3.0]])
    assert np.all(point_field.clearance(outside) == 0.0)
    assert all(point_field.clearance_at(*p) == 0.0 for p in outside)
    assert np.all(point_field.collides(outside))
    assert not np.any(point_field.in_bounds(outside))
    assert point_field.in_bounds(np.array([0.0, 2.0, 1.0]))  # inclusive corners
    assert point_field.clearance_at(0.2, 0.2, 0.2) > 0.5


def test_scalar_and_vector_paths_agree(point_field):
    rng = np.random.default_rng(1)
    queries = rng.uniform(-0.2, 2.2, size=(3000, 3))
    queries[:5] = BOUNDS[1]  # exact upper corner exercises the clamped last cell
    vector = point_field.clearance(queries)
    scalar = np.array([point_field.clearance_at(*q) for q in queries.tolist()])
    np.testing.assert_allclose(scalar, vector, atol=1e-6)


def test_segment_clear(point_field):
    assert point_field.segment_clear([0.2, 0.2, 0.2], [1.8, 0.2, 0.2], 0.3)
    # Passes straight through the obstacle point.
    assert not point_field.segment_clear([0.2, 1.0, 1.0], [1.8, 1.0, 1.0], 0.15)
    # Leaves the bounds.
    assert not point_field.segment_clear([1.0, 0.2, 0.2], [1.0, -0.5, 0.2], 0.0)


def test_far_points_cap_clearance_at_pad():
    # A point 3 m outside the padded grid is dropped; clearance must not claim > pad.
    field = DistanceField.from_points(np.array([[1.0, 1.0, 5.0]]), BOUNDS, voxel=0.1, pad=0.3)
    assert field.max_clearance == pytest.approx(0.3)
    assert field.clearance(np.array([1.0, 1.0, 1.9])) <= 0.3 + 1e-6


def test_save_load_roundtrip(tmp_path, point_field):
    path = tmp_path / "field.npz"
    point_field.save(path)
    loaded = DistanceField.load(path)
    np.testing.assert_array_equal(loaded.grid, point_field.grid)
    np.testing.assert_array_equal(loaded.origin, point_field.origin)
    np.testing.assert_array_equal(loaded.bounds, point_field.bounds)
    assert loaded.voxel == point_field.voxel
    assert loaded.clearance_at(0.3, 0.4, 0.5) == pytest.approx(point_field.clearance_at(0.3, 0.4, 0.5))
    second = tmp_path / "again.npz"
    point_field.save(second)
    assert path.read_bytes() == second.read_bytes()


def test_load_rejects_garbage(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(ValueError):
        DistanceField.load(bad)


def test_bad_input_raises():
    with pytest.raises(ValueError, match="points"):
        DistanceField.from_points(np.zeros((4, 2)), BOUNDS)
    with pytest.raises(ValueError, match="bounds"):
        DistanceField.from_points(np.zeros((4, 3)), np.array([[1, 1, 1], [0, 0, 0.0]]))
    with pytest.raises(ValueError, match="NaN"):
        DistanceField.from_points(np.array([[np.nan, 0, 0]]), BOUNDS)


def test_outlier_filter_drops_isolated_points():
    rng = np.random.default_rng(2)
    cluster = rng.normal(1.0, 0.05, size=(500, 3))
    stray = np.array([[0.2, 1.8, 1.8]])
    keep = statistical_outlier_mask(np.vstack([cluster, stray]), neighbors=50, sigma=2.0)
    assert not keep[-1]
    assert keep[:-1].mean() > 0.9


def test_from_scene_ignores_transparent_and_outlier_gaussians():
    ys, zs = np.meshgrid(np.linspace(0, 2, 30), np.linspace(0, 2, 30))
    wall = np.stack([np.full(ys.size, 1.5), ys.ravel(), zs.ravel()], axis=1)
    ghost = np.array([[0.5, 1.0, 1.0]])  # transparent: no collision
    stray = np.array([[0.6, 0.4, 0.4]])  # opaque but isolated: filtered
    means = np.vstack([wall, ghost, stray]).astype(np.float32)
    n = means.shape[0]
    logits = np.full(n, 4.0, dtype=np.float32)
    logits[n - 2] = -4.0
    scene = Scene(
        means=means, log_scales=np.full((n, 3), np.log(0.02), np.float32),
        quats=np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)), opacity_logits=logits,
        sh=np.full((n, 1, 3), (0.5 - 0.5) / SH_C0, np.float32), labels=np.zeros(n, np.int32),
        label_names=["thing"], bounds=BOUNDS.copy(), targets=[])
    field = DistanceField.from_scene(scene, voxel=VOXEL)
    assert field.clearance(np.array([0.5, 1.0, 1.0])) > 0.8
    assert field.clearance(np.array([0.6, 0.4, 0.4])) > 0.8
    assert field.collides(np.array([1.5, 1.0, 1.0]))
