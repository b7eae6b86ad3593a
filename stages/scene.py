"""scene: build the procedural room (or load a user's 3DGS PLY) and its distance field."""

from __future__ import annotations

from pathlib import Path


def run(ctx):
    from singer.sim.collision import DistanceField
    from singer.sim.ply import SceneFormatError, read_scene, write_scene
    from singer.sim.room import build_room

    cfg = ctx.cfg.scene
    if cfg.kind == "room":
        scene = build_room(seed=int(cfg.seed), density=float(cfg.density))
    elif cfg.kind == "ply":
        if not cfg.get("yaml"):
            # The metadata must be named in the config, so `files: [scene.yaml]` hashes it.
            raise SceneFormatError("scene.yaml is null: name the scene's metadata YAML (default: beside the PLY)")
        scene = read_scene(Path(cfg.path), Path(cfg.yaml), Path(cfg.labels) if cfg.get("labels") else None)
    else:
        raise ValueError(f"scene.kind must be 'room' or 'ply', got {cfg.kind!r}")
    write_scene(scene, ctx.output("ply"), ctx.output("meta"))

    col = ctx.cfg.collision
    field = DistanceField.from_scene(scene, voxel=float(col.voxel_m), opacity_min=float(col.opacity_min),
                                     outlier_neighbors=int(col.outlier_neighbors),
                                     outlier_sigma=float(col.outlier_sigma))
    field.save(ctx.output("field"))
    ctx.summary.update(gaussians=scene.num_gaussians, labels=len(scene.label_names),
                       targets=[t.query for t in scene.targets])
    ctx.log.info("scene %s: %d Gaussians, %d labels, targets %s", scene.name, scene.num_gaussians,
                 len(scene.label_names), [t.query for t in scene.targets])
