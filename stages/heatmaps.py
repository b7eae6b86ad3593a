"""heatmaps: a language heatmap per augmented sample, plus its centroid features.

The backend is `perception.backend`. The `similarity` backend needs the rendered label
weights, which are re-rendered from the sample's state (the renderer is deterministic), so
the samples table need not carry them.
"""

from __future__ import annotations

import numpy as np

from stages.common import HeatmapRows, fixed_list, heatmap_rows, load_heatmap_backend, load_renderer, perception_paths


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
