"""Perception: language heatmaps and the centroid goal features.

- `text`: MiniLM query/label embeddings (offline, cached).
- `similarity`: the privileged training-time heatmap from rendered label weights.
- `segmenter`: a small text-conditioned CNN trained on similarity maps (the default backend).
- `clipseg`: CLIPSeg from a local directory.
- `backend`: `make_heatmap_backend`, the single code path used by the heatmaps stage and by
  rollouts.
- `features`: bearing / elevation / size / confidence from a heatmap (the paper's eq. 2).
- `colormap`: the turbo image the policy sees.

torch, transformers and sentence-transformers are imported only when a model is used.
"""

from singer.perception.backend import BACKENDS, HeatmapBackend, make_heatmap_backend
from singer.perception.colormap import to_uint8, turbo
from singer.perception.errors import PerceptionConfigError
from singer.perception.features import (
    FEATURE_NAMES,
    CentroidFeatures,
    centroid_features,
    centroid_features_batch,
)
from singer.perception.similarity import label_relevance, similarity_heatmap
from singer.perception.text import EMBED_DIM, TextEncoder, get_text_encoder

__all__ = [
    "BACKENDS",
    "EMBED_DIM",
    "FEATURE_NAMES",
    "CentroidFeatures",
    "HeatmapBackend",
    "PerceptionConfigError",
    "TextEncoder",
    "centroid_features",
    "centroid_features_batch",
    "get_text_encoder",
    "label_relevance",
    "make_heatmap_backend",
    "similarity_heatmap",
    "to_uint8",
    "turbo",
]
