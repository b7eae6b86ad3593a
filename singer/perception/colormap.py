"""The turbo colormap that turns a heatmap into the image the policy sees (as SINGER does)."""

from __future__ import annotations

import cv2
import numpy as np

from singer.perception.errors import PerceptionConfigError


def to_uint8(map01: np.ndarray) -> np.ndarray:
    """A [0, 1] map (any shape) scaled to 0..255 uint8, rounded, values outside clipped."""
    values = np.asarray(map01, dtype=np.float32)
    if not np.all(np.isfinite(values)):
        raise PerceptionConfigError("map contains non-finite values")
    return np.rint(np.clip(values, 0.0, 1.0) * 255.0).astype(np.uint8)


def turbo(map01: np.ndarray) -> np.ndarray:
    """Turbo-coloured RGB uint8 (..., H, W, 3) of a [0, 1] map (..., H, W) or its uint8 form.

    A uint8 input is taken as already quantized (0..255), so the stored `heatmap` column and
    the `heatmap_turbo` image derived from it agree exactly.
    """
    values = np.asarray(map01)
    if values.ndim < 2:
        raise PerceptionConfigError(f"turbo() needs a map (..., H, W), got shape {values.shape}")
    levels = values if values.dtype == np.uint8 else to_uint8(values)
    height, width = levels.shape[-2:]
    plane = np.ascontiguousarray(levels.reshape(-1, width))
    if plane.shape[0] == 0 or width == 0:
        return np.zeros(levels.shape + (3,), dtype=np.uint8)
    bgr = cv2.applyColorMap(plane, cv2.COLORMAP_TURBO)
    # OpenCV colours in BGR order; the policy and the logs take RGB.
    rgb = bgr[..., ::-1]
    return np.ascontiguousarray(rgb.reshape(levels.shape + (3,)))
