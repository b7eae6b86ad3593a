"""Helpers every stage shares: seeds from identities, Parquet I/O, per-process world caches.

Worker functions passed to `ctx.map` receive plain paths and numbers, and load the scene,
distance field and renderer through the caches here, once per worker process.
"""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

import numpy as np

ROW_GROUP = 256  # rows per Parquet row group: the unit the training streams read and buffer


def derive_seed(*parts) -> int:
    """A 63-bit seed from the run seed and an item's identity, independent of worker order."""
    blob = json.dumps([str(p) for p in parts], separators=(",", ":")).encode()
    return int.from_bytes(hashlib.sha256(blob).digest()[:8], "little") >> 1


def rng_for(*parts) -> np.random.Generator:
    return np.random.default_rng(derive_seed(*parts))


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


@functools.lru_cache(maxsize=4)
def load_scene(ply: str, meta: str):
    from singer.sim.ply import read_scene

    return read_scene(Path(ply), Path(meta))


@functools.lru_cache(maxsize=4)
def load_field(field_npz: str):
    from singer.sim.collision import DistanceField

    return DistanceField.load(Path(field_npz))


@functools.lru_cache(maxsize=8)
def load_renderer(ply: str, meta: str, width: int, height: int):
    from singer.sim.camera import Camera
    from singer.sim.render import SplatRenderer

    return SplatRenderer(load_scene(ply, meta), Camera.scaled(width, height), threads=1)


def load_expert(horizon: int, solver: str):
    """The process's MPC expert for these settings, built once and reset for a new rollout."""
    from singer.expert.mpc import get_expert

    return get_expert(horizon=horizon, solver=solver)


def world_paths(ctx) -> dict:
    """The scene inputs every simulating stage declares, as strings for worker processes."""
    return {"ply": str(ctx.input("scene.ply")), "meta": str(ctx.input("scene.meta")),
            "field": str(ctx.input("scene.field"))}


def chunks(items: list, size: int) -> list[list]:
    return [items[i:i + size] for i in range(0, len(items), max(1, size))]


@functools.lru_cache(maxsize=4)
def load_heatmap_backend(kind: str, ply: str, meta: str, seg_weights: str | None, seg_config: str | None,
                         clipseg_path: str | None, embeddings: str | None = None):
    """The one heatmap code path that training data, DAgger and evaluation all go through.

    `embeddings` (perception_train's text embeddings of the labels and queries) spares each
    worker process from loading the text model.
    """
    from singer.perception.backend import make_heatmap_backend
    from singer.perception.segmenter import load_segmenter
    from singer.perception.text import get_text_encoder, load_embeddings

    scene = load_scene(ply, meta)
    encoder = get_text_encoder()
    if embeddings:
        encoder.preload(*load_embeddings(Path(embeddings)))
    segmenter = load_segmenter(Path(seg_weights), Path(seg_config)) if kind == "learned" else None
    return make_heatmap_backend(kind, label_names=list(scene.label_names), text_encoder=encoder,
                                segmenter=segmenter, clipseg_path=clipseg_path)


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

    def add_rollout(self, *, branch_id: int, rep: int, query: str, target_id: int, times, states, history,
                    expert_cmd, mass_factor: float, thrust_factor: float, images) -> list[int]:
        n = len(times)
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
        return ids

    def write(self, path: Path) -> int:
        import pyarrow as pa

        out = dict(self.columns)
        for name in ("mass_factor", "thrust_factor"):
            out[name] = pa.array(out[name], pa.float32())
        for name, parts in self.arrays.items():
            out[name] = np.concatenate(parts).astype(np.float32)
        return write_table(path, out)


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
