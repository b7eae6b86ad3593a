"""`singer scene check`: what makes a scene's task impossible, found before any training, and
two pictures to see why.

Checked on the scene as the `scene` stage wrote it (the capture's transform, crop and labels
applied) and on its collision field:

- every start region lies inside the bounds, with at most `MAX_BLOCKED` of its sample points
  (a 3 x 3 x 3 grid) within the collision radius of the scene;
- every target's label has Gaussians, and every target is in view (in the camera's field of
  view, its line of sight free) from at least one sample point of every start region, the drone
  facing it;
- the pipeline's regions exist: `seen` and `unseen`.

A target never in view from a start region is a task no policy can be taught from there: the
expert's references start in those regions and the heatmaps need the target in the frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REQUIRED_REGIONS = ("seen", "unseen")
MAX_BLOCKED = 0.25        # the largest share of a start region's samples that may lie in collision
GRID = 3                  # samples per axis of a start region
MAP_PX_PER_M = 40
VIEW_SIZE = (160, 90)


@dataclass
class CheckReport:
    reasons: list[str] = field(default_factory=list)   # each makes the task impossible
    facts: dict = field(default_factory=dict)          # what was measured, for the printout

    @property
    def ok(self) -> bool:
        return not self.reasons


def region_samples(box: np.ndarray, grid: int = GRID) -> np.ndarray:
    """(grid^3, 3) points spread over a box, corners inset by half a cell."""
    lo, hi = np.asarray(box, np.float64)
    ticks = [(np.arange(grid) + 0.5) / grid for _ in range(3)]
    mesh = np.stack(np.meshgrid(*ticks, indexing="ij"), axis=-1).reshape(-1, 3)
    return lo + mesh * (hi - lo)


def facing_state(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    from singer.sim import frames

    offset = np.asarray(target, np.float64) - np.asarray(position, np.float64)
    return frames.hover_state(position, float(np.arctan2(offset[1], offset[0])))


def check_scene(scene, field, camera, collision_radius: float) -> CheckReport:
    """The reasons `scene` (with its `field` and the policy's `camera`) cannot be trained on."""
    from singer.sim.episode import Episode

    report = CheckReport()
    counts = np.bincount(scene.labels, minlength=len(scene.label_names))
    report.facts["gaussians"] = scene.num_gaussians
    report.facts["labels"] = {name: int(c) for name, c in zip(scene.label_names, counts)}
    for name in REQUIRED_REGIONS:
        if name not in scene.start_regions:
            report.reasons.append(f"no start region {name!r}: the pipeline draws its {name} starts from it "
                                  f"(start_regions in the scene YAML)")
    for target in scene.targets:
        if counts[target.label_id] == 0:
            report.reasons.append(f"target {target.query!r}: its label {scene.label_names[target.label_id]!r} has no "
                                  f"Gaussians, so no heatmap can ever show it")
    regions = {}
    for name, box in sorted(scene.start_regions.items()):
        points = region_samples(box)
        inside = field.in_bounds(points)
        clearance = field.clearance(points)
        blocked = float(np.mean(clearance < collision_radius))
        regions[name] = {"box": np.asarray(box).tolist(), "blocked": round(blocked, 3),
                         "outside_bounds": int((~inside).sum())}
        if (~inside).any():
            report.reasons.append(f"start region {name!r}: {int((~inside).sum())} of its {len(points)} sample points "
                                  f"lie outside the bounds")
        if blocked > MAX_BLOCKED:
            report.reasons.append(f"start region {name!r} is in collision: {100 * blocked:.0f} % of its sample points "
                                  f"lie within {collision_radius} m of the scene (at most {100 * MAX_BLOCKED:.0f} %)")
        visible = {}
        for target in scene.targets:
            episode = Episode(scene, target, facing_state(points[0], target.centroid), field=field, camera=camera,
                              max_steps=1)
            seen = [bool(episode.target_in_view(facing_state(p, target.centroid))) for p in points]
            visible[target.query] = int(sum(seen))
            if not any(seen):
                report.reasons.append(f"target {target.query!r} is never in view from start region {name!r} "
                                      f"(none of its {len(points)} sample points, facing it)")
        regions[name]["targets_in_view"] = visible
    report.facts["start_regions"] = regions
    return report


# ---- pictures ------------------------------------------------------------------------------
def _colour(index: int) -> tuple[int, int, int]:
    """A distinct BGR colour per label index (golden-angle hues)."""
    import cv2

    hue = int((index * 137.508) % 180)
    hsv = np.uint8([[[hue, 200, 255]]])
    b, g, r = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0]
    return int(b), int(g), int(r)


def draw_map(scene, field, collision_radius: float, path, report: CheckReport | None = None) -> Path:
    """Top-down PNG: occupancy (clearance under the collision radius at any height of the start
    regions), the bounds, start regions, targets with their r1 circles, and region names."""
    import cv2

    lo, hi = np.asarray(scene.bounds, np.float64)
    zs = [z for box in scene.start_regions.values() for z in np.linspace(box[0][2], box[1][2], 3)] or \
        list(np.linspace(lo[2], hi[2], 5))
    px = MAP_PX_PER_M
    width, height = int(np.ceil((hi[0] - lo[0]) * px)) + 1, int(np.ceil((hi[1] - lo[1]) * px)) + 1
    xs = lo[0] + (np.arange(width) + 0.5) / px
    ys = hi[1] - (np.arange(height) + 0.5) / px  # row 0 at the top: +y up on the page
    gx, gy = np.meshgrid(xs, ys)
    occupied = np.zeros((height, width), bool)
    for z in zs:
        points = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], axis=1)
        occupied |= (field.clearance(points) < collision_radius).reshape(height, width)
    image = np.full((height, width, 3), 245, np.uint8)
    image[occupied] = (60, 60, 60)

    def pixel(p):
        return int(round((p[0] - lo[0]) * px)), int(round((hi[1] - p[1]) * px))

    cv2.rectangle(image, (0, 0), (width - 1, height - 1), (0, 0, 0), 2)
    for k, (name, box) in enumerate(sorted(scene.start_regions.items())):
        colour = (200, 120, 0) if name == "seen" else (0, 140, 220)
        cv2.rectangle(image, pixel(box[0]), pixel(box[1]), colour, 2)
        cv2.putText(image, name, pixel((box[0][0], box[1][1])), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1)
    for target in scene.targets:
        colour = _colour(target.label_id)
        centre = pixel(target.centroid)
        cv2.circle(image, centre, max(2, int(round(target.r1 * px))), colour, 1)
        cv2.circle(image, centre, 4, colour, -1)
        (text_w, text_h), _ = cv2.getTextSize(target.query, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
        at = (min(max(centre[0] + 6, 2), width - text_w - 2), min(max(centre[1] - 6, text_h + 2), height - 4))
        cv2.putText(image, target.query, at, cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1)
    if report is not None and report.reasons:
        cv2.putText(image, f"{len(report.reasons)} problem(s): see the check's output", (6, height - 8),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 200), 1)
    path = Path(path)
    cv2.imwrite(str(path), image)
    return path


def view_sheet(scene, renderer, path) -> Path:
    """PNG grid: a row per start region, a column per target: the view from the region's centre
    facing the target, with the label overlay (each label tinted, the target's outlined)."""
    import cv2

    tiles = []
    for name, box in sorted(scene.start_regions.items()):
        row = []
        centre = np.asarray(box, np.float64).mean(axis=0)
        for target in scene.targets:
            frame = renderer.render_state(facing_state(centre, target.centroid))
            rgb = frame.rgb_uint8()[:, :, ::-1].astype(np.float64)
            weights = frame.label_weights
            tint = np.zeros_like(rgb)
            for label in range(weights.shape[-1]):
                tint += weights[..., label:label + 1] * np.asarray(_colour(label), np.float64)
            tile = np.clip(0.6 * rgb + 0.4 * tint, 0, 255).astype(np.uint8)
            mask = (weights[..., target.label_id] > 0.3).astype(np.uint8)
            contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(tile, contours, -1, (0, 0, 255), 1)
            tile = cv2.resize(tile, (VIEW_SIZE[0] * 2, VIEW_SIZE[1] * 2), interpolation=cv2.INTER_NEAREST)
            cv2.putText(tile, f"{name} -> {target.query}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
            row.append(tile)
        tiles.append(np.concatenate(row, axis=1))
    sheet = np.concatenate(tiles, axis=0) if tiles else np.zeros((VIEW_SIZE[1], VIEW_SIZE[0], 3), np.uint8)
    path = Path(path)
    cv2.imwrite(str(path), sheet)
    return path
