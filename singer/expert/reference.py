"""A time-indexed reference trajectory for the MPC expert to track."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Reference:
    t: np.ndarray   # (T,) seconds from the start, uniform at the control rate
    x: np.ndarray   # (T, 10) reference states (p, v, q wxyz), roll and pitch zero
    u: np.ndarray   # (T, 4) reference inputs (hover thrust, reference body rates)

    def __post_init__(self):
        if self.x.shape[0] != self.t.shape[0] or self.u.shape[0] != self.t.shape[0]:
            raise ValueError("reference arrays disagree in length")

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def duration(self) -> float:
        return float(self.t[-1])
