"""Centroid goal features from a heatmap (the paper's eq. 2) and a presence confidence.

For a heatmap H of size (height, width), with pixel (x, y) at its centre (x + 0.5, y + 0.5):

    P    = the 75th percentile of H (numpy's linear interpolation)
    M    = {(x, y) : H(x, y) > P}; when a plateau at the maximum covers more than a quarter of
           the image, M is empty by that rule, and M = {H >= P} is used instead
    cx   = sum_M (x + 0.5) H / sum_M H,     cy = sum_M (y + 0.5) H / sum_M H
    b    = 2 cx / width - 1,                 e = 2 cy / height - 1      (both in [-1, 1])
    s    = sum_M H / (width * height)        the activated share of the image, weighted by
                                             intensity: a binary blob of area A gives A / (w h)
    confidence = max(H) * contrast,  contrast = clip((mean_M H - mean_notM H) / mean_M H, 0, 1)

`confidence` is in [0, 1]: 1 for a crisp map (one region at 1, the rest 0); it falls when the
map is weak (low maximum, e.g. a sigmoid that never commits) or when the activated region is
barely above the rest (a relative map lighting up everywhere). A flat map (max == min), an
all-zero map or a map with no positive mass in M gives b = e = s = confidence = 0.
b > 0 means the target is right of the image centre, e > 0 below it (image v axis is down).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from singer.perception.errors import PerceptionConfigError

PERCENTILE = 75.0
FEATURE_NAMES = ("bearing", "elevation", "size", "confidence")


@dataclass(frozen=True)
class CentroidFeatures:
    bearing: float      # b, in [-1, 1], + right
    elevation: float    # e, in [-1, 1], + down
    size: float         # s, in [0, 1]
    confidence: float   # in [0, 1]

    def as_array(self) -> np.ndarray:
        return np.array([self.bearing, self.elevation, self.size, self.confidence], np.float32)


def centroid_features_batch(heatmaps: np.ndarray) -> np.ndarray:
    """Features of a batch of heatmaps (B, H, W) -> (B, 4) float32: b, e, s, confidence."""
    maps = np.asarray(heatmaps, dtype=np.float64)
    if maps.ndim != 3 or maps.shape[1] == 0 or maps.shape[2] == 0:
        raise PerceptionConfigError(f"heatmaps must be (B, H, W) with H, W > 0, got {maps.shape}")
    if not np.all(np.isfinite(maps)):
        raise PerceptionConfigError("heatmaps contain non-finite values")
    batch, height, width = maps.shape
    out = np.zeros((batch, 4), dtype=np.float32)
    if batch == 0:
        return out
    flat = maps.reshape(batch, -1)
    threshold = np.percentile(flat, PERCENTILE, axis=1, keepdims=True)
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


def centroid_features(heatmap: np.ndarray) -> CentroidFeatures:
    """Features of one heatmap (H, W)."""
    heatmap = np.asarray(heatmap)
    if heatmap.ndim != 2:
        raise PerceptionConfigError(f"heatmap must be (H, W), got shape {heatmap.shape}")
    b, e, s, c = centroid_features_batch(heatmap[None])[0]
    return CentroidFeatures(float(b), float(e), float(s), float(c))
