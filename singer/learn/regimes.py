"""Start states of the verification regimes (beyond the paper).

- `search`: a start inside a start region whose yaw puts the target out of view (outside the
  image or behind an occluder), at a position from which some heading does see it.
- `distractor`: a start facing an object that resembles the target (the scene metadata's
  `distractors`), with that object in view and the target not.
- `absent`: queries that name nothing in the scene (the metadata's `absent_queries`).

Visibility is the simulator's own test (`Episode.target_in_view`: inside the image, in front
of the camera, free line of sight), so a regime's definition is what the episode judges.
Draws come from the caller's generator, so the starts are a function of seed and identity.
"""

from __future__ import annotations

import numpy as np

from singer.sim import frames
from singer.sim.episode import Episode
from singer.sim.scene import Scene, Target, absent_query_clashes

HEADINGS = 72  # yaw samples when checking that a full turn sees the target


class RegimeError(ValueError):
    """A regime cannot be built on this scene (no such region, no distractor, too few starts)."""

    exit_code = 2


def object_target(scene: Scene, label: str) -> Target:
    """A scene label (a distractor, say) as a Target: its Gaussians' centroid, no goal radius."""
    if label not in scene.label_names:
        raise RegimeError(f"label {label!r} is not in the scene's labels {scene.label_names}")
    label_id = scene.label_names.index(label)
    mask = np.asarray(scene.labels) == label_id
    if not mask.any():
        raise RegimeError(f"label {label!r} has no Gaussians in the scene")
    return Target(label, label_id, np.asarray(scene.means, np.float64)[mask].mean(axis=0), 0.0, 0.0)


class _Viewer:
    """In-view tests of one object from arbitrary states (an episode used as a probe)."""

    def __init__(self, scene, field, camera, target):
        self.centroid = np.asarray(target.centroid, dtype=np.float64)
        probe = frames.hover_state(np.asarray(scene.bounds, np.float64).mean(axis=0))
        self._episode = Episode(scene, target, probe, field=field, camera=camera, max_steps=1)

    def sees(self, position, yaw) -> bool:
        return self._episode.target_in_view(frames.hover_state(position, float(yaw)))

    def seen_from(self, position) -> bool:
        """Whether some heading at `position` sees the object (a full turn finds it)."""
        return any(self.sees(position, y) for y in 2 * np.pi * np.arange(HEADINGS) / HEADINGS)


def _region(scene: Scene, name: str, altitude_band) -> np.ndarray:
    if name not in scene.start_regions:
        known = ", ".join(sorted(scene.start_regions)) or "none"
        raise RegimeError(f"the scene has no start region {name!r} (it has: {known})")
    box = np.array(scene.start_regions[name], dtype=np.float64)
    if altitude_band is not None:
        box[:, 2] = np.clip(box[:, 2], altitude_band[0], altitude_band[1])
    return box


def _draw_starts(box, n: int, rng, max_draws: int, pose, accept) -> list[np.ndarray]:
    """Up to `n` hover states: positions uniform in `box`, yaw from `pose(p)`, kept when
    `accept(p, yaw)`; stops after `max_draws` candidates."""
    starts: list[np.ndarray] = []
    for _ in range(int(max_draws)):
        if len(starts) == n:
            break
        p = rng.uniform(box[0], box[1])
        yaw = pose(p)
        if accept(p, yaw):
            starts.append(frames.hover_state(p, yaw))
    return starts


def search_starts(scene: Scene, field, camera, target: Target, n: int, rng: np.random.Generator, *,
                  region: str = "seen", clearance: float = 0.45, altitude_band=None,
                  max_draws: int = 4000) -> list[np.ndarray]:
    """`n` hover states (10,) in `region`: clear of obstacles by `clearance`, the target out of
    view at their yaw, and in view from some other heading at the same position."""
    box = _region(scene, region, altitude_band)
    viewer = _Viewer(scene, field, camera, target)
    starts = _draw_starts(box, n, rng, max_draws, lambda p: rng.uniform(-np.pi, np.pi), lambda p, yaw: (
        float(field.clearance(p[None])[0]) >= clearance and not viewer.sees(p, yaw) and viewer.seen_from(p)))
    if len(starts) < n:
        raise RegimeError(f"search regime: only {len(starts)} of {n} starts for {target.query!r} in region "
                          f"{region!r} after {max_draws} draws (target out of view, found by a turn)")
    return starts


def distractor_starts(scene: Scene, field, camera, target: Target, distractor: str, n: int,
                      rng: np.random.Generator, *, region: str = "seen", clearance: float = 0.45,
                      altitude_band=None, yaw_jitter: float = 0.2, max_draws: int = 4000) -> list[np.ndarray]:
    """`n` hover states in `region` facing `distractor` (yaw toward it, +-`yaw_jitter` rad):
    the distractor in view, the target not."""
    box = _region(scene, region, altitude_band)
    seen_target = _Viewer(scene, field, camera, target)
    seen_distractor = _Viewer(scene, field, camera, object_target(scene, distractor))

    def facing(p):
        to = seen_distractor.centroid - p
        return float(np.arctan2(to[1], to[0])) + rng.uniform(-yaw_jitter, yaw_jitter)

    starts = _draw_starts(box, n, rng, max_draws, facing, lambda p, yaw: (
        float(field.clearance(p[None])[0]) >= clearance and seen_distractor.sees(p, yaw)
        and not seen_target.sees(p, yaw)))
    if len(starts) < n:
        raise RegimeError(f"distractor regime: only {len(starts)} of {n} starts facing {distractor!r} without "
                          f"{target.query!r} in view, in region {region!r} after {max_draws} draws")
    return starts


def absent_queries(scene: Scene) -> list[str]:
    """The metadata's queries for objects the scene does not contain, checked against its labels."""
    queries = list(scene.absent_queries)
    clashing = absent_query_clashes(queries, scene.label_names, scene.targets)
    if clashing:
        raise RegimeError(f"absent_queries {clashing} name labels or targets of the scene")
    return queries


def free_starts(scene: Scene, field, n: int, rng: np.random.Generator, *, region: str = "seen",
                clearance: float = 0.45, altitude_band=None, max_draws: int = 4000) -> list[np.ndarray]:
    """`n` hover states in `region` clear of obstacles, at a uniformly drawn yaw (the `absent`
    regime: there is nothing to see from anywhere)."""
    box = _region(scene, region, altitude_band)
    starts = _draw_starts(box, n, rng, max_draws, lambda p: rng.uniform(-np.pi, np.pi),
                          lambda p, yaw: float(field.clearance(p[None])[0]) >= clearance)
    if len(starts) < n:
        raise RegimeError(f"only {len(starts)} of {n} obstacle-free starts in region {region!r} after {max_draws} draws")
    return starts
