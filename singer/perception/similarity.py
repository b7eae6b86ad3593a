"""SINGER's training-time heatmap: rendered label weights x language similarity to the query.

Per pixel, the renderer gives how much of each label the pixel shows (alpha-composited label
weights, summing to at most 1). Each label gets a relevance to the query from the cosine
similarity of their text embeddings, sharpened so that the map is contrasty:

    relevance(l) = clip((cos(l, q) - tau) / (1 - tau), 0, 1) ** gamma
    heat(x, y)   = clip(sum_l weight(x, y, l) * relevance(l), 0, 1)

The query's own label (cos = 1) maps to 1. With MiniLM, unrelated labels ("wall", "floor")
sit at cos 0.15-0.4 for object queries and fall to 0 at the default tau = 0.4, while close
distractors light up partially, as a real detector confuses them: for "green clock",
"red clock" (cos 0.69) -> 0.33 and "green spray bottle" (cos 0.46) -> 0.03 at gamma = 1.5.
Pixels no label covers (weights summing to 0) are 0.
"""

from __future__ import annotations

import numpy as np

from singer.perception.errors import PerceptionConfigError

DEFAULT_TAU = 0.4
DEFAULT_GAMMA = 1.5


def label_relevance(
    label_embeds: np.ndarray,
    query_embed: np.ndarray,
    *,
    tau: float = DEFAULT_TAU,
    gamma: float = DEFAULT_GAMMA,
) -> np.ndarray:
    """Sharpened relevance in [0, 1] of each label to the query, shape (L,) float32."""
    if not 0.0 <= tau < 1.0:
        raise PerceptionConfigError(f"similarity tau must lie in [0, 1), got {tau}")
    if gamma <= 0.0:
        raise PerceptionConfigError(f"similarity gamma must be positive, got {gamma}")
    label_embeds = np.asarray(label_embeds, dtype=np.float64)
    query_embed = np.asarray(query_embed, dtype=np.float64)
    if label_embeds.ndim != 2 or query_embed.shape != (label_embeds.shape[1],):
        raise PerceptionConfigError(
            f"label embeddings must be (L, D) and the query (D,), got {label_embeds.shape} "
            f"and {query_embed.shape}"
        )
    label_norms = np.linalg.norm(label_embeds, axis=1)
    query_norm = np.linalg.norm(query_embed)
    if query_norm == 0.0 or np.any(label_norms == 0.0):
        raise PerceptionConfigError("label or query embedding has zero norm")
    cos = (label_embeds @ query_embed) / (label_norms * query_norm)
    relevance = np.clip((cos - tau) / (1.0 - tau), 0.0, 1.0) ** gamma
    return relevance.astype(np.float32)


def similarity_heatmap(
    label_weights: np.ndarray,
    label_embeds: np.ndarray,
    query_embed: np.ndarray,
    *,
    tau: float = DEFAULT_TAU,
    gamma: float = DEFAULT_GAMMA,
) -> np.ndarray:
    """Heatmap (H, W) or (B, H, W) float32 in [0, 1] from label weights (..., H, W, L)."""
    label_weights = np.asarray(label_weights)
    if label_weights.ndim not in (3, 4):
        raise PerceptionConfigError(
            f"label weights must be (H, W, L) or (B, H, W, L), got shape {label_weights.shape}"
        )
    relevance = label_relevance(label_embeds, query_embed, tau=tau, gamma=gamma)
    if label_weights.shape[-1] != relevance.shape[0]:
        raise PerceptionConfigError(
            f"label weights have {label_weights.shape[-1]} labels but {relevance.shape[0]} "
            "label embeddings were given"
        )
    flat = label_weights.reshape(-1, relevance.shape[0]).astype(np.float32, copy=False)
    heat = flat @ relevance
    np.clip(heat, 0.0, 1.0, out=heat)
    # Non-finite weights would poison every downstream feature; they are a renderer bug.
    if not np.all(np.isfinite(heat)):
        raise PerceptionConfigError("label weights contain non-finite values")
    return heat.reshape(label_weights.shape[:-1]).astype(np.float32, copy=False)
