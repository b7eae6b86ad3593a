"""perception_train: train the text-conditioned segmenter on renders from random poses.

Targets are the privileged `similarity` maps (label weights x text similarity), for the
scene's target queries, including frames where the queried object is out of view and
frames where only a distractor of it is visible: the held-out IoU and the distractor
false-positive rate go into the stage summary and metrics.json.
"""

from __future__ import annotations

import json

import numpy as np

from stages.common import load_field, load_renderer, load_scene, rng_for, world_paths


def random_views(scene, field, n: int, rng: np.random.Generator, altitude_band=(0.6, 1.8)) -> np.ndarray:
    """n camera states in free space; half aim at an object of the scene (targets or labels)."""
    from singer.sim import frames

    lo, hi = np.asarray(scene.bounds[0]), np.asarray(scene.bounds[1])
    objects = [np.asarray(t.centroid) for t in scene.targets]
    # Distractors and other objects: centroids of every non-structural label.
    structural = {"floor", "wall", "ceiling"}
    for lid, name in enumerate(scene.label_names):
        mask = scene.labels == lid
        if name not in structural and mask.any():
            objects.append(scene.means[mask].mean(axis=0))
    states = []
    while len(states) < n:
        p = np.array([rng.uniform(lo[0], hi[0]), rng.uniform(lo[1], hi[1]), rng.uniform(*altitude_band)])
        if field.clearance_at(*p) < 0.3:
            continue
        if rng.random() < 0.5:
            aim = objects[rng.integers(len(objects))]
            yaw = np.arctan2(aim[1] - p[1], aim[0] - p[0]) + rng.normal(0, 0.35)
        else:
            yaw = rng.uniform(-np.pi, np.pi)
        states.append(frames.hover_state(p, yaw))
    return np.asarray(states)


def run(ctx):
    from singer.perception.segmenter import save_segmenter, train_segmenter
    from singer.perception.similarity import label_relevance, similarity_heatmap
    from singer.perception.text import get_text_encoder, save_embeddings
    from singer.precision import resolve_precision

    cfg = ctx.cfg.perception.train
    width, height = int(ctx.cfg.camera.width), int(ctx.cfg.camera.height)
    paths = world_paths(ctx)
    scene = load_scene(paths["ply"], paths["meta"])
    field = load_field(paths["field"])
    renderer = load_renderer(paths["ply"], paths["meta"], width, height)
    rng = rng_for(ctx.seed, "perception_train")
    encoder = get_text_encoder()
    queries = [t.query for t in scene.targets]
    query_embeds = encoder.embed(queries)
    label_embeds = encoder.embed(list(scene.label_names))
    # Labels that look like a query to the text model but are not its object: its distractors.
    relevance = [label_relevance(label_embeds, query_embeds[qi]) for qi in range(len(queries))]
    distractors = [[lid for lid in range(len(scene.label_names)) if lid != t.label_id and relevance[qi][lid] > 0]
                   for qi, t in enumerate(scene.targets)]

    n = int(cfg.frames)
    states = random_views(scene, field, n, rng)
    rgb = np.empty((n, height, width, 3), np.uint8)
    targets = np.empty((n, height, width), np.float32)
    query_ids = rng.integers(0, len(queries), n)
    distractor_only = np.zeros(n, bool)
    min_pixels = 0.005 * width * height
    for i in ctx.progress(range(n), total=n, desc="segmenter renders"):
        frame = renderer.render_state(states[i])
        rgb[i] = frame.rgb_uint8()
        qi = int(query_ids[i])
        targets[i] = similarity_heatmap(frame.label_weights, label_embeds, query_embeds[qi])
        own = frame.label_weights[..., scene.targets[qi].label_id].sum()
        other = frame.label_weights[..., distractors[qi]].sum() if distractors[qi] else 0.0
        distractor_only[i] = own < 1.0 and other >= min_pixels
    precision = resolve_precision(str(cfg.precision))
    model, metrics = train_segmenter(rgb, query_ids, targets, query_embeds, epochs=int(cfg.epochs),
                                     batch_size=int(cfg.batch_size), lr=float(cfg.lr), seed=ctx.seed,
                                     val_fraction=float(cfg.val_fraction), distractor_mask=distractor_only,
                                     num_threads=int(ctx.cfg.torch_threads), progress=_epoch_logger(ctx), precision=precision)
    metrics = {**metrics, "precision": precision, "frames": n, "distractor_only_frames": int(distractor_only.sum()), "queries": queries,
               "distractor_labels": {q: [scene.label_names[d] for d in ds] for q, ds in zip(queries, distractors)}}
    save_segmenter(model, ctx.output("weights"), ctx.output("config"))
    # The absent regime's queries too, so no worker loads the text model to embed them.
    texts = list(scene.label_names) + [q for q in queries + list(scene.absent_queries) if q not in scene.label_names]
    save_embeddings(ctx.output("embeddings"), texts, encoder.embed(texts))
    # The training's wall time goes to the run record, not the output: the same inputs must give
    # the same bytes (`singer reproduce` compares them).
    train_seconds = metrics.pop("train_seconds")
    ctx.output("metrics").write_text(json.dumps(metrics, sort_keys=True, indent=1))
    scalars = {k: v for k, v in metrics.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    ctx.summary.update(scalars, train_seconds=train_seconds)
    ctx.log.info("segmenter: %s (trained in %.1f s)", scalars, train_seconds)


def _epoch_logger(ctx):
    def log(row):
        ctx.log.info("segmenter epoch %d/%d: train %.4f val %.4f", row["epoch"], row["epochs"], row["train_loss"],
                     row["val_loss"] if row.get("val_loss") is not None else float("nan"))
    return log
