"""A capture brought into singer's world: frame transforms (Gaussians and their SH colour), crop,
region labels, label files and the collision filter, through the scene YAML."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from singer.sim import scan
from singer.sim.ply import SceneFormatError, read_scene, write_scene
from singer.sim.room import build_room
from singer.sim.scene import Scene, Target

TRANSFORM = {"quaternion": [0.8, 0.2, -0.4, 0.4], "scale": 2.5, "translation": [1.0, -2.0, 0.5]}


def _unit(q):
    q = np.asarray(q, float)
    return (q / np.linalg.norm(q)).tolist()


def _capture(scene: Scene, transform: scan.Transform, degree: int = 3, seed: int = 0) -> Scene:
    """`scene` with random view-dependent colour, moved by the inverse of `transform`: what a
    capture tool would have written, so that loading it through `transform` gives `scene`."""
    rng = np.random.default_rng(seed)
    k = (degree + 1) ** 2
    sh = np.concatenate([scene.sh[:, :1], rng.normal(0, 0.3, (scene.num_gaussians, k - 1, 3))], axis=1)
    world = {"means": scene.means, "log_scales": scene.log_scales, "quats": scene.quats, "sh": sh}
    moved = scan.apply_transform(world, transform.inverse())
    inv = transform.inverse()
    return Scene(means=moved["means"].astype(np.float32), log_scales=moved["log_scales"].astype(np.float32),
                 quats=moved["quats"].astype(np.float32), opacity_logits=scene.opacity_logits,
                 sh=moved["sh"].astype(np.float32), labels=scene.labels, label_names=scene.label_names,
                 bounds=np.sort(np.stack([inv.apply_points(scene.bounds[0]), inv.apply_points(scene.bounds[1])]),
                                axis=0),
                 targets=scene.targets, name="capture"), sh


def _unlabeled(room: Scene) -> Scene:
    return Scene(**{**room.__dict__, "labels": np.zeros(room.num_gaussians, np.int32), "label_names": ["scene"],
                    "targets": [Target(t.query, 0, t.centroid, t.r1, t.r2) for t in room.targets],
                    "distractors": {}})


@pytest.fixture(scope="module")
def room():
    return build_room(0, density=0.15)


def _write_capture(tmp_path, capture: Scene, world: Scene, meta_extra: dict):
    ply, _ = write_scene(capture, tmp_path / "capture.ply", tmp_path / "written.yaml")
    meta = yaml.safe_load((tmp_path / "written.yaml").read_text())
    meta["bounds"] = world.bounds.tolist()  # every other coordinate is in the world frame
    meta["targets"] = [{"query": t.query, "label": world.label_names[t.label_id], "r1": t.r1, "r2": t.r2}
                       for t in world.targets]
    meta.update(meta_extra)
    (tmp_path / "capture.yaml").write_text(yaml.safe_dump(meta))
    return ply, tmp_path / "capture.yaml"


def test_a_capture_loaded_through_its_transform_renders_the_world_image(room, tmp_path):
    from singer.sim.camera import Camera
    from singer.sim.render import SplatRenderer

    transform = scan.parse_transform(TRANSFORM)
    capture, sh_world = _capture(room, transform)
    ply, meta = _write_capture(tmp_path, capture, room, {"transform": TRANSFORM})
    loaded = read_scene(ply, meta)
    np.testing.assert_allclose(loaded.means, room.means, atol=2e-5)
    np.testing.assert_allclose(loaded.log_scales, room.log_scales, atol=2e-5)
    same_sign = np.sign(np.sum(loaded.quats * room.quats, axis=1))[:, None]
    np.testing.assert_allclose(loaded.quats * same_sign, room.quats, atol=2e-5)
    np.testing.assert_allclose(loaded.sh, sh_world, atol=2e-4)  # all three SH bands rotated back
    for t, u in zip(loaded.targets, room.targets):
        np.testing.assert_allclose(t.centroid, u.centroid, atol=1e-4)
    world = Scene(**{**room.__dict__, "sh": sh_world.astype(np.float32)})
    camera = Camera.scaled(64, 36)
    state = np.array([2.0, 3.0, 1.2, 0, 0, 0, np.cos(0.3), 0, 0, np.sin(0.3)])
    a = SplatRenderer(world, camera).render_state(state).rgb
    b = SplatRenderer(loaded, camera).render_state(state).rgb
    assert np.max(np.abs(a - b)) < 2e-3 and a.std() > 0.05  # the same image, and not a blank one


def test_shorthands_and_matrices_mean_what_they_say():
    r = scan.up_rotation("-y")
    np.testing.assert_allclose(r @ [0, -1, 0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(scan.up_rotation("-z") @ [0, 0, -1], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(scan.up_rotation("z"), np.eye(3))
    m = np.eye(4)
    m[:3, :3] = 0.5 * r
    m[:3, 3] = [1, 2, 3]
    t = scan.parse_transform({"matrix": m.tolist()})
    assert t.scale == pytest.approx(0.5) and np.allclose(t.rotation, r) and np.allclose(t.translation, [1, 2, 3])
    p = np.array([[0.3, -0.2, 0.9]])
    np.testing.assert_allclose(t.inverse().apply_points(t.apply_points(p)), p, atol=1e-12)
    q = scan.matrix_to_quaternion(scan.quaternion_to_matrix(_unit(TRANSFORM["quaternion"])))
    np.testing.assert_allclose(q, _unit(TRANSFORM["quaternion"]), atol=1e-12)


@pytest.mark.parametrize("value, message", [
    ({"rotation": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}, "is not a rotation"),
    ({"rotation": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}, "is not a rotation"),
    ({"matrix": [[1, 0, 0, 0], [0, 2, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "is not a rotation"),
    ({"matrix": [[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "det = -1"),
    ({"up": "w"}, "transform.up must be one of"),
    ({"up": "y", "rotation": np.eye(3).tolist()}, "give one of up, rotation"),
    ({"scale": -1}, "transform.scale must be a positive number"),
    ({"quaternion": [1, 1, 0, 0]}, "unit quaternion"),
    ({"sh": "keep"}, "transform.sh must be one of rotate, drop"),
    ({"shift": [0, 0, 1]}, "unknown keys ['shift']"),
])
def test_a_transform_that_is_not_a_rotation_is_refused(value, message):
    with pytest.raises(scan.ScanError, match=message.replace("[", r"\[").replace("]", r"\]")):
        scan.parse_transform(value)


def test_crop_regions_and_the_collision_filter(room, tmp_path):
    from singer.sim.collision import DistanceField

    unlabeled = _unlabeled(room)
    clock = room.targets[0]
    box = {"center": np.asarray(clock.centroid).tolist(), "size": [0.6, 0.6, 0.6], "yaw_deg": 20}
    ply, _ = write_scene(unlabeled, tmp_path / "s.ply", tmp_path / "w.yaml")
    crop = [[0.0, 0.0, -0.5], [8.0, 6.0, 2.8]]
    ball = np.asarray(room.targets[1].centroid)
    meta = {"bounds": room.bounds.tolist(), "crop": crop, "label_names": ["room"],
            "regions": [{"label": "clock", "box": box},
                        {"label": "ball", "sphere": {"center": ball.tolist(), "radius": 0.5}}],
            "targets": [{"query": "green clock", "label": "clock", "r1": 2.0, "r2": 0.45}],
            "collision_max_scale_m": 0.05}
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(meta))
    scene = read_scene(ply, tmp_path / "s.yaml")
    means = room.means.astype(np.float64)
    kept = np.all((means >= crop[0]) & (means <= crop[1]), axis=1)
    assert scene.num_gaussians == int(kept.sum()) < room.num_gaussians
    assert scene.label_names == ["room", "clock", "ball"]
    in_sphere = np.linalg.norm(scene.means - ball, axis=1) <= 0.5
    assert np.all(scene.labels[in_sphere] == 2) and (scene.labels == 1).sum() > 0
    np.testing.assert_allclose(scene.targets[0].centroid, scene.means[scene.labels == 1].mean(axis=0), atol=1e-5)
    assert scene.collision_max_scale_m == 0.05
    # the filter reaches the written scene and the collision field
    write_scene(scene, tmp_path / "out.ply", tmp_path / "out.yaml")
    again = read_scene(tmp_path / "out.ply", tmp_path / "out.yaml")
    assert again.collision_max_scale_m == 0.05 and again.label_names == scene.label_names
    full = DistanceField.from_scene(Scene(**{**scene.__dict__, "collision_max_scale_m": None}), voxel=0.1)
    filtered = DistanceField.from_scene(scene, voxel=0.1)
    assert (filtered.grid >= full.grid - 1e-9).all() and (filtered.grid > full.grid + 1e-6).any()


def test_bad_crops_regions_and_label_files_name_the_key_and_the_numbers(room, tmp_path):
    unlabeled = _unlabeled(room)
    ply, _ = write_scene(unlabeled, tmp_path / "s.ply", tmp_path / "w.yaml")
    # write_scene always writes a label property: drop it, as a capture tool would
    raw = read_scene(ply, tmp_path / "w.yaml")
    target = [{"query": "green clock", "centroid": [1.0, 1.0, 1.0], "r1": 2.0, "r2": 0.45}]

    def load(extra, labels=None):
        (tmp_path / "s.yaml").write_text(yaml.safe_dump({"bounds": room.bounds.tolist(), "targets": target, **extra}))
        return read_scene(ply, tmp_path / "s.yaml", labels)

    with pytest.raises(SceneFormatError, match=r"crop keeps none of the \d+ Gaussians"):
        load({"crop": [[50, 50, 50], [51, 51, 51]]})
    everything = {"center": room.means.mean(axis=0).tolist(), "size": [50.0, 50.0, 50.0]}
    with pytest.raises(SceneFormatError, match=r"regions\[1\] \('nothing'\) selects no Gaussians"):
        load({"label_names": ["scene"], "regions": [{"label": "a", "box": everything},
                                                    {"label": "nothing", "sphere": {"center": [90, 0, 0], "radius": 1}}]})
    with pytest.raises(SceneFormatError, match="needs exactly one of box, sphere"):
        load({"label_names": ["scene"], "regions": [{"label": "a"}]})
    with pytest.raises(SceneFormatError, match="label_names must name its values before regions"):
        load({"regions": [{"label": "a", "box": everything}]})
    np.save(tmp_path / "l.npy", np.zeros(raw.num_gaussians, np.int64))
    with pytest.raises(SceneFormatError, match="has its own 'label' property"):
        load({"label_names": ["scene"]}, tmp_path / "l.npy")


def _unlabeled_ply(path, n: int, seed: int = 0):
    """A capture's PLY: no `label` property."""
    rng = np.random.default_rng(seed)
    names = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
             "rot_0", "rot_1", "rot_2", "rot_3"]
    table = np.zeros(n, dtype=[(name, "<f4") for name in names])
    for axis in "xyz":
        table[axis] = rng.uniform(0, 4, n)
    table["opacity"], table["rot_0"] = 2.0, 1.0
    for i in range(3):
        table[f"scale_{i}"] = -3.0
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property float {name}" for name in names] + ["end_header"]
    path.write_bytes(("\n".join(header) + "\n").encode("ascii") + table.tobytes())
    return path


def test_a_label_file_labels_an_unlabeled_ply(tmp_path):
    ply = _unlabeled_ply(tmp_path / "c.ply", 60)
    labels = np.arange(60) % 3
    np.save(tmp_path / "labels.npy", labels)
    meta = {"bounds": [[0, 0, 0], [4, 4, 3]], "label_names": ["floor", "green clock", "boxes"],
            "crop": [[0, 0, 0], [4, 4, 2]],
            "targets": [{"query": "green clock", "r1": 2.0, "r2": 0.45}]}
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(meta))
    scene = read_scene(ply, tmp_path / "c.yaml", tmp_path / "labels.npy")
    assert scene.label_names == ["floor", "green clock", "boxes"]
    assert scene.num_gaussians < 60  # the crop came after the labels: they follow their Gaussians
    assert set(scene.labels.tolist()) <= {0, 1, 2}
    np.save(tmp_path / "short.npy", labels[:59])
    with pytest.raises(SceneFormatError, match="59 labels for the PLY's 60 Gaussians"):
        read_scene(ply, tmp_path / "c.yaml", tmp_path / "short.npy")
    np.save(tmp_path / "big.npy", labels + 5)
    with pytest.raises(SceneFormatError, match=r"values outside 0..2"):
        read_scene(ply, tmp_path / "c.yaml", tmp_path / "big.npy")
