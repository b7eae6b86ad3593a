"""Helpers of the deploy tests: models with random weights, an embeddings file."""

from __future__ import annotations

import numpy as np

# The embedded room's camera in singer.sim.gym (64x36), so the env flies the same pilot.
WIDTH, HEIGHT = 64, 36
QUERIES = ("green clock", "leafblower", "boxes")
TEXTS = (*QUERIES, "red clock", "wall", "floor")


def random_models(seed: int = 0, centroid: bool = True, **config):
    """(SVNet, TextSegmenter) with torch's initialization under `seed`, in eval mode."""
    import torch

    from singer.perception.segmenter import build_segmenter
    from singer.policy.svnet import SVNet, SVNetConfig

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        segmenter = build_segmenter().eval()
        # FiLM starts as the identity (the query has no effect): perturbed, the query matters.
        torch.nn.init.normal_(segmenter.film[-1].weight, std=0.05)
        policy = SVNet(SVNetConfig(image_size=(WIDTH, HEIGHT), centroid=centroid, **config)).eval()
    return policy, segmenter


def write_embeddings(path, seed: int = 0):
    """Unit vectors for TEXTS (any 384-d vectors do for a segmenter with random weights)."""
    from singer.perception.text import save_embeddings

    vectors = np.random.default_rng(seed).normal(size=(len(TEXTS), 384))
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    save_embeddings(path, list(TEXTS), vectors.astype(np.float32))
    return path


def singer(project, store, *args, timeout: float = 900):
    """`python -m singer --project PROJECT ARGS...` on `store`; the CompletedProcess."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "SINGER_STORE": str(store)}
    return subprocess.run([sys.executable, "-m", "singer", "--project", str(project), *args], cwd=project, env=env,
                          capture_output=True, text=True, timeout=timeout)
