"""The image the policy sees: the heatmap quantized to 0..255, then coloured through the turbo
lookup table that the export wrote (`colormap.npy`, OpenCV's COLORMAP_TURBO in RGB order).

`singer.perception.colormap` does the same with OpenCV, whose colour map on a uint8 plane is
a per-level table lookup; the vehicle needs only the table (tests/deploy/test_colormap.py
checks that both give the same bytes).
"""

from __future__ import annotations

import numpy as np

from singer.deploy.errors import PilotError


def quantize(map01: np.ndarray) -> np.ndarray:
    """A [0, 1] map scaled to 0..255 uint8, rounded half to even, values outside clipped; in
    float32 arithmetic, as training's `to_uint8`."""
    values = np.asarray(map01, dtype=np.float32)
    if not np.all(np.isfinite(values)):
        raise PilotError("map contains non-finite values")
    return np.rint(np.clip(values, 0.0, 1.0) * 255.0).astype(np.uint8)


def colorize(map01: np.ndarray, lut: np.ndarray) -> np.ndarray:
    """RGB uint8 (..., H, W, 3) of a [0, 1] map (..., H, W), or of its uint8 levels."""
    values = np.asarray(map01)
    levels = values if values.dtype == np.uint8 else quantize(values)
    lut = np.asarray(lut)
    if lut.shape != (256, 3) or lut.dtype != np.uint8:
        raise PilotError(f"the colour table must be uint8 (256, 3), got {lut.dtype} {lut.shape}")
    return lut[levels]
