"""The scene: a set of 3D Gaussians with a label per Gaussian, a label table and metadata.

Conventions (see `singer.sim.frames`): world z-up, metres. Gaussian fields follow the
standard 3DGS layout so a PLY trained elsewhere maps onto them one to one:
`log_scales` are natural logs of the per-axis standard deviations, `quats` are wxyz
(not necessarily normalized on disk; normalized on load), `opacity_logits` pass through a
sigmoid, and `sh` holds spherical-harmonic colour coefficients as (N, K, 3) with K = 1
(DC only) or (degree + 1) ** 2; colour = 0.5 + SH_C0 * dc + higher bands, clipped at 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SH_C0 = 0.28209479177387814


class UnknownQueryError(ValueError):
    """A text query that names none of the scene's targets (bad input: exit code 2)."""

    exit_code = 2


def absent_query_clashes(queries, label_names, targets) -> list[str]:
    """The `queries` that do name a label or a target (an absent query must name neither)."""
    present = {n.lower() for n in label_names} | {t.query.lower() for t in targets}
    return [q for q in queries if q.lower() in present]


@dataclass
class Target:
    """A target object the drone can be asked to fly to."""

    query: str               # the text query, e.g. "green clock"
    label_id: int            # id in Scene.label_names of the Gaussians that form the object
    centroid: np.ndarray     # (3,) m, world frame
    r1: float                # goal-circle radius around the centroid, m
    r2: float                # clearance required at the goal pose, m


@dataclass
class Scene:
    means: np.ndarray            # (N, 3) float32
    log_scales: np.ndarray       # (N, 3) float32
    quats: np.ndarray            # (N, 4) float32, wxyz
    opacity_logits: np.ndarray   # (N,) float32
    sh: np.ndarray               # (N, K, 3) float32
    labels: np.ndarray           # (N,) int32, index into label_names
    label_names: list[str]       # label id -> text ("green clock", "wall", ...)
    bounds: np.ndarray           # (2, 3) float64: low corner, high corner (flyable volume)
    targets: list[Target]
    start_regions: dict[str, np.ndarray] = field(default_factory=dict)  # "seen"/"unseen" -> (2, 3) box
    name: str = "scene"
    # Queries naming nothing in the scene ("red chair"): the `absent` regime asks for them.
    absent_queries: list[str] = field(default_factory=list)
    # target query -> labels of objects that resemble it ("green clock" -> ["red clock"]).
    distractors: dict[str, list[str]] = field(default_factory=dict)
    # Gaussians larger than this (largest standard deviation, m) stay out of the collision field:
    # a capture's far background and floater splats (None: every size counts).
    collision_max_scale_m: float | None = None

    @property
    def num_gaussians(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return int(round(np.sqrt(self.sh.shape[1]))) - 1

    def opacities(self) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-self.opacity_logits.astype(np.float64)))

    def target(self, query: str) -> Target:
        for t in self.targets:
            if t.query == query:
                return t
        known = ", ".join(repr(t.query) for t in self.targets)
        raise UnknownQueryError(f"unknown query {query!r}; this scene's targets are {known}")
