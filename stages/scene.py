"""scene: build the procedural room (or load a user's 3DGS PLY, or draw a room of a family) and its distance field."""

from __future__ import annotations

from pathlib import Path


def run(ctx):
    from singer.sim.collision import DistanceField
    from singer.sim.ply import SceneFormatError, read_scene, write_scene
    from singer.sim.room import build_room

    cfg = ctx.cfg.scene
    if cfg.kind == "room":
        scene = build_room(seed=int(cfg.seed), density=float(cfg.density))
    elif cfg.kind == "family":
        from singer.sim.family import FamilyParams, build_family_room

        fam = cfg.family
        params = FamilyParams(size_range=[list(r) for r in fam.size_m], obstacle_range=list(fam.obstacles),
                              light_range=list(fam.light), max_draws=int(fam.max_draws))
        col = ctx.cfg.collision
        scene, drawn = build_family_room(
            int(fam.seed), int(fam.index), seed=int(cfg.seed), density=float(cfg.density), params=params,
            field_options=dict(voxel=float(col.voxel_m), opacity_min=float(col.opacity_min),
                               outlier_neighbors=int(col.outlier_neighbors), outlier_sigma=float(col.outlier_sigma)))
        ctx.summary.update(family=drawn)
    elif cfg.kind == "ply":
        if not cfg.get("yaml"):
            # The metadata must be named in the config, so `files: [scene.yaml]` hashes it.
            raise SceneFormatError("scene.yaml is null: name the scene's metadata YAML (default: beside the PLY)")
        scene = read_scene(Path(cfg.path), Path(cfg.yaml), Path(cfg.labels) if cfg.get("labels") else None)
    else:
        raise ValueError(f"scene.kind must be 'room', 'ply' or 'family', got {cfg.kind!r}")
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
