"""One heatmap code path for training-time precompute and for inference inside rollouts.

`make_heatmap_backend(kind, ...)` returns a `HeatmapBackend`; its
`heatmaps(rgb, label_weights, query)` gives (B, H, W) float32 maps in [0, 1]:

- "similarity": privileged; rendered label weights x label/query text similarity
  (`singer.perception.similarity`). Needs `label_weights`; ignores the RGB.
- "learned": the text-conditioned segmenter on RGB (`singer.perception.segmenter`).
- "clipseg": CLIPSeg from a local directory on RGB (`singer.perception.clipseg`).

Queries are free text: any string is embedded on demand (and cached), so a query that names
no scene object is valid and simply lights up whatever resembles it.
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from singer.perception.errors import PerceptionConfigError
from singer.perception.similarity import DEFAULT_GAMMA, DEFAULT_TAU, similarity_heatmap
from singer.perception.text import TextEncoder, get_text_encoder

BACKENDS = ("similarity", "learned", "clipseg")


def _check_rgb(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise PerceptionConfigError(f"frames must be uint8 (B, H, W, 3), got {rgb.dtype} {rgb.shape}")
    return rgb


def _check_query(query: str) -> str:
    if not isinstance(query, str) or not query.strip():
        raise PerceptionConfigError(f"the text query must be a non-empty string, got {query!r}")
    return query


class HeatmapBackend:
    """Base: `heatmaps(rgb (B,H,W,3) uint8, label_weights (B,H,W,L) | None, query) -> (B,H,W)`."""

    kind: str = ""
    needs_label_weights: bool = False   # whether the renderer must produce label weights
    needs_rgb: bool = True              # whether the frames' pixels are used

    def heatmaps(self, rgb: np.ndarray, label_weights: np.ndarray | None, query: str) -> np.ndarray:
        raise TypeError(f"{type(self).__name__} does not implement heatmaps()")

    def heatmaps_rows(self, rgb: np.ndarray | None, label_weights: np.ndarray | None,
                      queries: Sequence[str]) -> np.ndarray:
        """One query per frame: (B, H, W). Frames sharing a query go through one call, so a
        row's map depends on its frame and on which rows share its query, never on order."""
        queries = list(queries)
        frames = rgb if rgb is not None else label_weights
        if frames is None or len(queries) != len(frames):
            raise PerceptionConfigError(f"heatmaps_rows needs one query per frame, got {len(queries)} queries")
        out = None
        for query in sorted(set(queries)):
            rows = np.array([i for i, q in enumerate(queries) if q == query])
            maps = self.heatmaps(None if rgb is None else rgb[rows],
                                 None if label_weights is None else label_weights[rows], query)
            if out is None:
                out = np.empty((len(queries), *maps.shape[1:]), dtype=maps.dtype)
            out[rows] = maps
        return out


class SimilarityBackend(HeatmapBackend):
    kind = "similarity"
    needs_label_weights = True
    needs_rgb = False

    def __init__(self, label_names: Sequence[str], text_encoder: TextEncoder,
                 tau: float = DEFAULT_TAU, gamma: float = DEFAULT_GAMMA):
        if not label_names:
            raise PerceptionConfigError("the similarity backend needs the scene's label names")
        self.label_names = list(label_names)
        self.text_encoder = text_encoder
        self.tau = float(tau)
        self.gamma = float(gamma)
        self.label_embeds = text_encoder.embed(self.label_names)

    def heatmaps(self, rgb, label_weights, query):
        query = _check_query(query)
        if label_weights is None:
            raise PerceptionConfigError(
                "the similarity backend needs rendered label weights (B, H, W, L); render "
                "with label weights enabled"
            )
        label_weights = np.asarray(label_weights)
        if label_weights.ndim != 4:
            raise PerceptionConfigError(f"label weights must be (B, H, W, L), got {label_weights.shape}")
        if rgb is not None:
            rgb = _check_rgb(rgb)
            if rgb.shape[:3] != label_weights.shape[:3]:
                raise PerceptionConfigError(
                    f"frames {rgb.shape[:3]} and label weights {label_weights.shape[:3]} disagree"
                )
        return similarity_heatmap(
            label_weights, self.label_embeds, self.text_encoder.embed_one(query),
            tau=self.tau, gamma=self.gamma,
        )


class LearnedBackend(HeatmapBackend):
    kind = "learned"

    def __init__(self, model, text_encoder: TextEncoder, batch_size: int = 64):
        if batch_size <= 0:
            raise PerceptionConfigError(f"batch_size must be positive, got {batch_size}")
        self.model = model.eval()
        self.text_encoder = text_encoder
        self.batch_size = int(batch_size)

    def heatmaps(self, rgb, label_weights, query):
        from singer.perception.segmenter import segment

        rgb = _check_rgb(rgb)
        query = _check_query(query)
        return segment(self.model, rgb, self.text_encoder.embed_one(query), batch_size=self.batch_size)

    def heatmaps_rows(self, rgb, label_weights, queries):
        from singer.perception.segmenter import segment

        rgb = _check_rgb(rgb)
        queries = [_check_query(q) for q in queries]
        if len(queries) != rgb.shape[0]:
            raise PerceptionConfigError(f"heatmaps_rows needs one query per frame, got {len(queries)} for {rgb.shape[0]}")
        embeds = {q: self.text_encoder.embed_one(q) for q in set(queries)}
        # One forward for the whole batch, each frame with its own query embedding.
        return segment(self.model, rgb, np.stack([embeds[q] for q in queries]), batch_size=max(self.batch_size, len(queries)))


class ClipSegHeatmapBackend(HeatmapBackend):
    kind = "clipseg"

    def __init__(self, path: str | os.PathLike, device: str = "cpu", batch_size: int = 8):
        from singer.perception.clipseg import ClipSegBackend

        self.clipseg = ClipSegBackend(path, device=device, batch_size=batch_size)

    def heatmaps(self, rgb, label_weights, query):
        return self.clipseg.heatmaps(_check_rgb(rgb), _check_query(query))

    def heatmaps_rows(self, rgb, label_weights, queries):
        # One forward per `batch_size` frames, each frame with its own query's embedding.
        return self.clipseg.heatmaps_rows(_check_rgb(rgb), [_check_query(q) for q in queries])


def _resolve_segmenter(segmenter):
    if segmenter is None:
        raise PerceptionConfigError(
            "the learned backend needs a trained segmenter: a model or (weights.safetensors, "
            "config.json) paths from the perception_train stage"
        )
    if isinstance(segmenter, (tuple, list)):
        if len(segmenter) != 2:
            raise PerceptionConfigError(
                f"segmenter paths must be (weights.safetensors, config.json), got {segmenter!r}"
            )
        from singer.perception.segmenter import load_segmenter

        return load_segmenter(segmenter[0], segmenter[1])
    if isinstance(segmenter, (str, os.PathLike)):
        raise PerceptionConfigError(
            f"segmenter {segmenter!r}: pass both paths as (weights.safetensors, config.json)"
        )
    if not hasattr(segmenter, "config") or not callable(segmenter):
        raise PerceptionConfigError(f"segmenter must be a TextSegmenter or paths, got {type(segmenter).__name__}")
    return segmenter


def make_heatmap_backend(
    kind: str,
    *,
    label_names: Sequence[str] | None = None,
    text_encoder: TextEncoder | None = None,
    segmenter=None,
    clipseg_path: str | os.PathLike | None = None,
    device: str = "cpu",
    batch_size: int | None = None,
    tau: float = DEFAULT_TAU,
    gamma: float = DEFAULT_GAMMA,
) -> HeatmapBackend:
    """Build the backend `kind` ("similarity" | "learned" | "clipseg").

    label_names: the scene's label texts (similarity). text_encoder: defaults to the shared
    `get_text_encoder()`. segmenter: a model or (weights.safetensors, config.json) paths
    (learned). clipseg_path: local CLIPSeg directory (clipseg). batch_size: inference batch
    (learned 64, clipseg 8 by default). tau/gamma: the similarity sharpening.
    """
    if kind not in BACKENDS:
        raise PerceptionConfigError(f"unknown heatmap backend {kind!r}; choose one of {', '.join(BACKENDS)}")
    if batch_size is not None and batch_size <= 0:
        raise PerceptionConfigError(f"batch_size must be positive, got {batch_size}")
    if kind == "clipseg":
        if clipseg_path is None:
            raise PerceptionConfigError(
                "the clipseg backend needs perception.clipseg.path: a local CLIPSeg directory"
            )
        return ClipSegHeatmapBackend(clipseg_path, device=device, batch_size=batch_size or 8)
    encoder = text_encoder if text_encoder is not None else get_text_encoder()
    if kind == "similarity":
        return SimilarityBackend(label_names or [], encoder, tau=tau, gamma=gamma)
    return LearnedBackend(_resolve_segmenter(segmenter), encoder, batch_size=batch_size or 64)
