"""Helpers every stage shares: Parquet I/O, the paths of the world inputs, row writers.

Worker functions passed to `ctx.map` receive plain paths and numbers, and load the scene,
distance field and renderer through the library's caches (`singer.learn.world`), once per
worker process.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

# The world caches and seeding live in the library, so library job code can use them too.
from singer.learn.world import (derive_seed, load_expert, load_field, load_heatmap_backend, load_renderer,  # noqa: F401
                                load_scene, rng_for)

ROW_GROUP = 256  # rows per Parquet row group: the unit the training streams read and buffer


def write_table(path: Path, columns: dict, row_group_size: int = ROW_GROUP) -> int:
    """Write columns (name -> list/array/pyarrow array) as zstd Parquet; returns the row count."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays = {}
    for name, values in columns.items():
        if isinstance(values, (pa.Array, pa.ChunkedArray)):
            arrays[name] = values
        elif isinstance(values, np.ndarray) and values.ndim == 2:
            flat = pa.array(np.ascontiguousarray(values).reshape(-1))
            arrays[name] = pa.FixedSizeListArray.from_arrays(flat, values.shape[1])
        else:
            arrays[name] = pa.array(values)
    table = pa.table(arrays)
    pq.write_table(table, path, compression="zstd", row_group_size=row_group_size)
    return table.num_rows


def read_table(path: Path, columns=None):
    import pyarrow.parquet as pq

    return pq.read_table(path, columns=columns)


def fixed_list(table, name: str, dtype=np.float64) -> np.ndarray:
    """A fixed_size_list column as a (rows, width) array."""
    col = table.column(name).combine_chunks()
    width = col.type.list_size
    return np.array(col.flatten().to_numpy(zero_copy_only=False), dtype=dtype).reshape(-1, width)


def world_paths(ctx) -> dict:
    """The scene inputs every simulating stage declares, as strings for worker processes."""
    return {"ply": str(ctx.input("scene.ply")), "meta": str(ctx.input("scene.meta")),
            "field": str(ctx.input("scene.field"))}


def chunks(items: list, size: int) -> list[list]:
    return [items[i:i + size] for i in range(0, len(items), max(1, size))]


def perception_paths(ctx, kind: str) -> dict:
    """Arguments of load_heatmap_backend for a backend kind, as strings for worker processes."""
    paths = world_paths(ctx)
    clip = ctx.cfg.perception.clipseg.get("path")
    return {"kind": kind, "ply": paths["ply"], "meta": paths["meta"],
            "seg_weights": str(ctx.input("perception_train.weights")),
            "seg_config": str(ctx.input("perception_train.config")),
            "clipseg_path": str(clip) if clip else None,
            "embeddings": str(ctx.input("perception_train.embeddings"))}


class SampleRows:
    """Rows of the samples.parquet schema (docs/data-formats.md), one rollout at a time.

    augment and DAgger's aggregation both write through it, so the tables BC and DAgger
    stream together cannot drift apart.
    """

    def __init__(self, first_id: int = 0):
        self.next_id = first_id
        self.columns = {k: [] for k in ("sample_id", "branch_id", "rep", "step", "t_s", "query", "target_id",
                                        "mass_factor", "thrust_factor", "rgb")}
        self.arrays = {k: [] for k in ("state", "history", "expert_cmd")}
        self.arrival: list[np.ndarray] = []

    def add_rollout(self, *, branch_id: int, rep: int, query: str, target_id: int, times, states, history,
                    expert_cmd, mass_factor: float, thrust_factor: float, images, arrival) -> list[int]:
        """`arrival`: the declared-arrival label per row (`singer.policy.arrival.arrival_labels`)."""
        n = len(times)
        if len(arrival) != n:
            raise ValueError(f"{len(arrival)} arrival labels for {n} rows")
        ids = list(range(self.next_id, self.next_id + n))
        self.next_id += n
        c = self.columns
        c["sample_id"] += ids
        c["branch_id"] += [int(branch_id)] * n
        c["rep"] += [int(rep)] * n
        c["step"] += list(range(n))
        c["t_s"] += [float(t) for t in times]
        c["query"] += [query] * n
        c["target_id"] += [int(target_id)] * n
        c["mass_factor"] += [float(mass_factor)] * n
        c["thrust_factor"] += [float(thrust_factor)] * n
        c["rgb"] += [img.tobytes() for img in images]
        self.arrays["state"].append(np.asarray(states))
        self.arrays["history"].append(np.asarray(history))
        self.arrays["expert_cmd"].append(np.asarray(expert_cmd))
        self.arrival.append(np.asarray(arrival, dtype=np.float32))
        return ids

    def write(self, path: Path) -> int:
        import pyarrow as pa

        out = dict(self.columns)
        for name in ("mass_factor", "thrust_factor"):
            out[name] = pa.array(out[name], pa.float32())
        for name, parts in self.arrays.items():
            out[name] = np.concatenate(parts).astype(np.float32)
        out["arrival"] = pa.array(np.concatenate(self.arrival) if self.arrival else np.zeros(0, np.float32), pa.float32())
        return write_table(path, out)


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


class HeatmapRows:
    """Rows of the heatmaps.parquet schema, row-aligned with a samples table."""

    FEATURES = ("bearing", "elevation", "size", "confidence")

    def __init__(self):
        self.columns = {k: [] for k in ("sample_id", "heatmap", "heatmap_turbo", *self.FEATURES)}

    def add(self, sample_ids, heatmaps_uint8, heatmaps_turbo, features) -> None:
        self.columns["sample_id"] += [int(i) for i in sample_ids]
        self.columns["heatmap"] += [m.tobytes() for m in heatmaps_uint8]
        self.columns["heatmap_turbo"] += [m.tobytes() for m in heatmaps_turbo]
        features = np.asarray(features)
        for j, name in enumerate(self.FEATURES):
            self.columns[name] += features[:, j].tolist()

    def write(self, path: Path) -> int:
        import pyarrow as pa

        out = dict(self.columns)
        for name in self.FEATURES:
            out[name] = pa.array(out[name], pa.float32())
        return write_table(path, out)
