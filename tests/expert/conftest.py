"""A one-object world for the expert tests: a small sphere of Gaussians (the green clock) in a 6 x 5 m room."""

import numpy as np
import pytest

from singer.sim.camera import Camera
from singer.sim.collision import DistanceField
from singer.sim.scene import Scene, Target

BOUNDS = np.array([[0.0, 0.0, 0.0], [6.0, 5.0, 2.5]])
CENTROID = np.array([4.5, 2.5, 1.2])


@pytest.fixture(scope="module")
def world():
    """(scene, field, camera) with the target at CENTROID."""
    rng = np.random.default_rng(0)
    d = rng.normal(size=(400, 3))
    pts = CENTROID + 0.15 * d / np.linalg.norm(d, axis=1, keepdims=True)
    n = len(pts)
    scene = Scene(
        means=pts.astype(np.float32), log_scales=np.full((n, 3), np.log(0.03), np.float32),
        quats=np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)), opacity_logits=np.full(n, 4.0, np.float32),
        sh=np.zeros((n, 1, 3), np.float32), labels=np.zeros(n, np.int32), label_names=["green clock"],
        bounds=BOUNDS, targets=[Target("green clock", 0, CENTROID, r1=1.2, r2=0.3)])
    return scene, DistanceField.from_points(pts, BOUNDS, voxel=0.05), Camera.scaled(64, 36)
