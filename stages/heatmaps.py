"""heatmaps: a language heatmap per augmented sample, plus its centroid features.

The backend is `perception.backend`. The `similarity` backend needs the rendered label
weights, which are re-rendered from the sample's state (the renderer is deterministic), so
the samples table need not carry them.
"""

from __future__ import annotations

import numpy as np

from stages.common import HeatmapRows, fixed_list, load_heatmap_backend, load_renderer, perception_paths


def heatmap_rows(backend, renderer, rgb: np.ndarray, states: np.ndarray, queries: list[str]):
    """Heatmaps (raw uint8, turbo uint8) and features (B, 4) of a batch, grouped per query."""
    from singer.perception.colormap import turbo
    from singer.perception.features import centroid_features_batch

    n = len(rgb)
    maps = np.zeros(rgb.shape[:3], np.float32)
    for query in sorted(set(queries)):
        idx = np.array([i for i in range(n) if queries[i] == query])
        weights = None
        if backend.needs_label_weights:
            weights = np.stack([renderer.render_state(states[i]).label_weights for i in idx])
        maps[idx] = backend.heatmaps(rgb[idx], weights, query)
    feats = centroid_features_batch(maps)
    raw = np.clip(np.round(maps * 255.0), 0, 255).astype(np.uint8)
    return raw, turbo(maps), feats


def run(ctx):
    import pyarrow as pa
    import pyarrow.parquet as pq
    import torch

    # One thread: the same split of float reductions as the rollout workers' heatmaps.
    torch.set_num_threads(1)
    kind = str(ctx.cfg.perception.backend)
    width, height = int(ctx.cfg.camera.width), int(ctx.cfg.camera.height)
    pp = perception_paths(ctx, kind)
    backend = load_heatmap_backend(**pp)
    renderer = load_renderer(pp["ply"], pp["meta"], width, height)
    source = pq.ParquetFile(ctx.input("augment.samples"))
    total = source.metadata.num_rows
    rows = HeatmapRows()
    batches = source.iter_batches(batch_size=256, columns=["sample_id", "rgb", "state", "query"])
    done = 0
    for batch in ctx.progress(batches, total=(total + 255) // 256, desc="heatmaps"):
        table = pa.Table.from_batches([batch])
        rgb = np.stack([np.frombuffer(b, np.uint8) for b in table.column("rgb").to_pylist()]).reshape(-1, height, width, 3)
        states = fixed_list(table, "state")
        raw, colored, feats = heatmap_rows(backend, renderer, rgb, states, table.column("query").to_pylist())
        rows.add(table.column("sample_id").to_pylist(), raw, colored, feats)
        done += len(rgb)
    rows.write(ctx.output("heatmaps"))
    conf = np.asarray(rows.columns["confidence"])
    ctx.summary.update(backend=kind, samples=done, mean_confidence=float(conf.mean()) if done else 0.0)
