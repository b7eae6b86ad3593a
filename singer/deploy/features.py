"""The centroid goal features of a heatmap, as `singer.perception.features` computes them.

A copy, not an import: the vehicle has no `singer.perception` (it pulls in OpenCV and the
torch-backed backends). Every operation is the original's, in the same order and dtypes, so
the features are bit-identical for the same heatmap (tests/deploy/test_features.py checks
it). See that module's docstring for the definition: P = the `percentile`-th percentile
(linear interpolation), M = {H > P} (or {H >= P} on a plateau), the intensity-weighted
centroid of M at pixel centres, b = 2 cx / W - 1, e = 2 cy / H - 1, s = mass / (W H), and a
confidence of max(H) times the in/out contrast.
"""

from __future__ import annotations

import numpy as np

from singer.deploy.errors import PilotError

PERCENTILE = 75.0
FEATURE_NAMES = ("bearing", "elevation", "size", "confidence")


def centroid_features_batch(heatmaps: np.ndarray, percentile: float = PERCENTILE) -> np.ndarray:
    """Features of a batch of heatmaps (B, H, W) -> (B, 4) float32: b, e, s, confidence."""
    maps = np.asarray(heatmaps, dtype=np.float64)
    if maps.ndim != 3 or maps.shape[1] == 0 or maps.shape[2] == 0:
        raise PilotError(f"heatmaps must be (B, H, W) with H, W > 0, got {maps.shape}")
    if not np.all(np.isfinite(maps)):
        raise PilotError("heatmaps contain non-finite values")
    batch, height, width = maps.shape
    out = np.zeros((batch, 4), dtype=np.float32)
    if batch == 0:
        return out
    flat = maps.reshape(batch, -1)
    threshold = np.percentile(flat, float(percentile), axis=1, keepdims=True)
    peak = flat.max(axis=1)
    floor = flat.min(axis=1)

    mask = flat > threshold
    plateau = ~mask.any(axis=1)
    mask[plateau] = flat[plateau] >= threshold[plateau]

    weights = np.where(mask, flat, 0.0)
    mass = weights.sum(axis=1)
    valid = (peak > floor) & (mass > 0.0)

    xs = np.tile(np.arange(width) + 0.5, height)
    ys = np.repeat(np.arange(height) + 0.5, width)
    safe_mass = np.where(valid, mass, 1.0)
    cx = (weights @ xs) / safe_mass
    cy = (weights @ ys) / safe_mass

    count_in = mask.sum(axis=1)
    count_out = flat.shape[1] - count_in
    mean_in = np.where(mask, flat, 0.0).sum(axis=1) / np.maximum(count_in, 1)
    mean_out = np.where(mask, 0.0, flat).sum(axis=1) / np.maximum(count_out, 1)
    contrast = np.clip((mean_in - mean_out) / np.where(mean_in > 0.0, mean_in, 1.0), 0.0, 1.0)
    confidence = np.clip(peak, 0.0, 1.0) * contrast

    out[:, 0] = np.where(valid, 2.0 * cx / width - 1.0, 0.0)
    out[:, 1] = np.where(valid, 2.0 * cy / height - 1.0, 0.0)
    out[:, 2] = np.where(valid, np.clip(mass / (height * width), 0.0, 1.0), 0.0)
    out[:, 3] = np.where(valid, confidence, 0.0)
    return out
