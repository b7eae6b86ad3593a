"""`singer.sim.scene_check`: the embedded room passes; each impossible task is named."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from singer.sim import scene_check
from singer.sim.camera import Camera
from singer.sim.collision import DistanceField
from singer.sim.room import build_room
from singer.sim.scene import Target

RADIUS = 0.15


@pytest.fixture(scope="module")
def room():
    scene = build_room(0, density=0.3)
    return scene, DistanceField.from_scene(scene)


def test_the_embedded_room_passes_and_its_pictures_show_it(room, tmp_path):
    import cv2

    from singer.sim.render import SplatRenderer

    scene, field = room
    report = scene_check.check_scene(scene, field, Camera.scaled(64, 36), RADIUS)
    assert report.ok, report.reasons
    assert set(report.facts["start_regions"]) == {"seen", "unseen"}
    seen = report.facts["start_regions"]["seen"]["targets_in_view"]
    assert set(seen) == {t.query for t in scene.targets} and all(n > 0 for n in seen.values())
    top = cv2.imread(str(scene_check.draw_map(scene, field, RADIUS, tmp_path / "map.png", report)))
    views = cv2.imread(str(scene_check.view_sheet(scene, SplatRenderer(scene, Camera.scaled(*scene_check.VIEW_SIZE)),
                                                  tmp_path / "views.png")))
    lo, hi = scene.bounds
    assert top.shape[1] == int(np.ceil((hi[0] - lo[0]) * scene_check.MAP_PX_PER_M)) + 1
    assert (top < 100).all(axis=2).mean() > 0.02  # obstacles drawn
    assert views.shape == (2 * 2 * scene_check.VIEW_SIZE[1], len(scene.targets) * 2 * scene_check.VIEW_SIZE[0], 3)
    assert views.std() > 20


def test_every_impossible_task_is_named(room):
    scene, field = room
    pillar = scene.means[scene.labels == scene.label_names.index("pillar")].astype(np.float64)
    inside = pillar[np.argmin(field.clearance(pillar))]  # on the pillar's surface: every sample within 0.09 m
    blocked = np.stack([inside - 0.05, inside + 0.05])
    missing = scene.label_names.index("cardboard box")
    targets = [scene.targets[0],
               dataclasses.replace(scene.targets[1], centroid=np.asarray(scene.targets[1].centroid) + [0, 0, -8.0]),
               Target("ghost", missing, np.asarray(scene.targets[2].centroid), 2.0, 0.45)]
    labels = np.where(scene.labels == missing, 0, scene.labels).astype(np.int32)
    broken = dataclasses.replace(scene, targets=targets, labels=labels,
                                 start_regions={"seen": blocked, "other": scene.start_regions["unseen"]})
    reasons = scene_check.check_scene(broken, field, Camera.scaled(64, 36), RADIUS).reasons
    text = "\n".join(reasons)
    assert "no start region 'unseen'" in text
    assert "start region 'seen' is in collision" in text
    assert "target 'leafblower' is never in view from start region 'other'" in text
    assert "target 'ghost': its label 'cardboard box' has no Gaussians" in text
    assert "target 'green clock' is never in view from start region 'other'" not in text
