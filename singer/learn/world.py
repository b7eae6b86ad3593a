"""Process-wide caches of what a simulating worker loads once: scene, distance field,
renderer, heatmap backend, MPC expert and policy. Keyed by file paths and sizes, so a job
record that names the same files reuses them in whatever process runs it."""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

import numpy as np


def derive_seed(*parts) -> int:
    """A 63-bit seed from the run seed and an item's identity, independent of worker order."""
    blob = json.dumps([str(p) for p in parts], separators=(",", ":")).encode()
    return int.from_bytes(hashlib.sha256(blob).digest()[:8], "little") >> 1


def rng_for(*parts) -> np.random.Generator:
    return np.random.default_rng(derive_seed(*parts))


@functools.lru_cache(maxsize=4)
def load_scene(ply: str, meta: str):
    from singer.sim.ply import read_scene

    return read_scene(Path(ply), Path(meta))


@functools.lru_cache(maxsize=4)
def load_field(field_npz: str):
    from singer.sim.collision import DistanceField

    return DistanceField.load(Path(field_npz))


@functools.lru_cache(maxsize=8)
def load_renderer(ply: str, meta: str, width: int, height: int, threads: int = 1):
    from singer.sim.camera import Camera
    from singer.sim.render import SplatRenderer

    return SplatRenderer(load_scene(ply, meta), Camera.scaled(width, height), threads=threads)


def load_expert(horizon: int, solver: str):
    """The process's MPC expert for these settings, built once and reset for a new rollout."""
    from singer.expert.mpc import get_expert

    return get_expert(horizon=horizon, solver=solver)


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


@functools.lru_cache(maxsize=8)
def load_policy_model(weights: str, config: str):
    from singer.policy.io import load_policy

    return load_policy(Path(weights), Path(config)).eval()
