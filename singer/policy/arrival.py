"""Declared arrival: the label the arrival output learns, and the rule that ends an episode.

The paper judges success from outside (within the success distance with the target in
view). A policy with an arrival output says it is there itself: its logit is trained on
the expert's samples with the label below, and an episode ends when the predicted
probability stays above `threshold` for `consecutive` control steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from singer.sim import frames


def arrival_labels(states, centroid, in_view, success_distance: float, settle_speed: float) -> np.ndarray:
    """1.0 where the drone is inside the success distance of `centroid`, the target in view,
    and its speed below `settle_speed` (the episode's own settle test), else 0.0.
    states (T, 10), in_view (T,) -> (T,) float32."""
    states = np.asarray(states, dtype=np.float64).reshape(-1, frames.STATE_DIM)
    in_view = np.asarray(in_view, dtype=bool).reshape(-1)
    if in_view.shape[0] != states.shape[0]:
        raise ValueError(f"in_view has {in_view.shape[0]} entries for {states.shape[0]} states")
    distance = np.linalg.norm(states[:, frames.POS] - np.asarray(centroid, dtype=np.float64).reshape(1, 3), axis=1)
    speed = np.linalg.norm(states[:, frames.VEL], axis=1)
    return ((distance <= success_distance) & in_view & (speed < settle_speed)).astype(np.float32)


@dataclass(frozen=True)
class ArrivalRule:
    threshold: float = 0.5     # arrival probability that counts as "I am there"
    consecutive: int = 5       # steps in a row above it before the episode ends (0.25 s at 20 Hz)

    def __post_init__(self):
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"arrival threshold must be in (0, 1), got {self.threshold!r}")
        if int(self.consecutive) < 1:
            raise ValueError(f"arrival consecutive steps must be >= 1, got {self.consecutive!r}")


class ArrivalDeclaration:
    """Per-row streak counters; `update(probabilities)` returns the rows that declare now."""

    def __init__(self, rule: ArrivalRule, rows: int):
        self.rule = rule
        self._streak = np.zeros(int(rows), np.int64)

    def reset(self, row: int) -> None:
        self._streak[row] = 0

    def update(self, probabilities, rows) -> np.ndarray:
        """Book `probabilities` (len(rows),) for `rows`; the subset of `rows` that declares."""
        rows = np.asarray(rows, dtype=np.int64)
        p = np.asarray(probabilities, dtype=np.float64).reshape(-1)
        if p.shape[0] != rows.shape[0]:
            raise ValueError(f"{p.shape[0]} probabilities for {rows.shape[0]} rows")
        above = p > self.rule.threshold
        self._streak[rows] = np.where(above, self._streak[rows] + 1, 0)
        return rows[self._streak[rows] >= int(self.rule.consecutive)]


def declaration_steps(probabilities, rule: ArrivalRule) -> int | None:
    """The step (index into `probabilities`) at which a lone episode would declare, or None."""
    streak = 0
    for k, p in enumerate(np.asarray(probabilities, dtype=np.float64).reshape(-1)):
        streak = streak + 1 if p > rule.threshold else 0
        if streak >= int(rule.consecutive):
            return k
    return None
