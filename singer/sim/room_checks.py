"""What makes a room flyable for the task, as checks that name what fails.

The embedded room's tests assert these of the fixed layout, and every room of a generated
family (`singer.sim.family`) must pass them before it is kept:

- the start regions are free: corners and centre with at least `START_CLEARANCE` to any surface;
- every target has goal poses: points of its r1 circle at the flight altitudes that are free
  (clearance r2), see the target within the camera's vertical field of view from a level
  hover, and have a line of sight to it (no other object's Gaussian near the sight line);
- corridors of at least `CORRIDOR_M`: at z = 1.2 m, on the grid of points with half a corridor
  of clearance, every start region's centre is connected to some goal pose of every target;
- from the seen start region every target is in sight (a policy that sees the target only
  through its heatmap cannot search for it).
"""

from __future__ import annotations

import numpy as np

FLIGHT_ALTITUDES = (1.0, 1.2, 1.3)
MAX_ELEVATION_DEG = 20.0     # the camera's vertical half field of view is ~21 deg, less a margin
START_CLEARANCE = 0.45       # m, at the start regions' corners and centre
CORRIDOR_M = 1.2             # m, the narrowest passage a flight may need
CORRIDOR_CLEARANCE = 0.45    # m: half a corridor less a voxel of conservatism
MIN_GOAL_POSES = 9           # of 72 points x 3 altitudes per target
MIN_SEEN_SHARE = 0.9         # of the eyes sampled in the seen start region
OPAQUE = 0.3                 # opacity above which a Gaussian occludes the line of sight
SIGHT_RADIUS = 0.05          # m: no other object's Gaussian this close to a sight line


def goal_points(target, z: float, n: int = 72) -> np.ndarray:
    """n points of the target's r1 circle at altitude z."""
    theta = np.arange(n) * 2 * np.pi / n
    c = target.centroid
    return np.stack([c[0] + target.r1 * np.cos(theta), c[1] + target.r1 * np.sin(theta), np.full(n, z)], axis=1)


def start_region_failures(scene, field) -> list[str]:
    out = []
    for name, box in scene.start_regions.items():
        box = np.asarray(box, dtype=np.float64)
        if box.shape != (2, 3) or not np.all(box[1] > box[0]):
            out.append(f"start region '{name}' is not a box with positive size: {box.tolist()}")
            continue
        corners = np.array([[box[i, 0], box[j, 1], box[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
        clearance = field.clearance(np.vstack([corners, box.mean(axis=0)]))
        if np.min(clearance) < START_CLEARANCE:
            out.append(f"start region '{name}' has {np.min(clearance):.2f} m of clearance (< {START_CLEARANCE} m)")
    return out


def usable_goal_poses(scene, field, target) -> int:
    """Goal poses of `target`: free, in the vertical field of view, with a line of sight."""
    from scipy.spatial import cKDTree

    opaque = scene.opacities() > OPAQUE
    occluders = cKDTree(scene.means[opaque])
    labels = scene.labels[opaque]
    usable = 0
    for z in FLIGHT_ALTITUDES:
        for goal in goal_points(target, z):
            if not field.in_bounds(goal) or field.clearance_at(*goal) < target.r2:
                continue
            offset = target.centroid - goal
            if np.degrees(abs(np.arctan2(offset[2], np.hypot(offset[0], offset[1])))) > MAX_ELEVATION_DEG:
                continue
            sight = goal + np.linspace(0.0, 0.92, 40)[:, None] * offset
            near = occluders.query_ball_point(sight, r=SIGHT_RADIUS)
            if all(all(labels[i] == target.label_id for i in hits) for hits in near):
                usable += 1
    return usable


def goal_pose_failures(scene, field) -> list[str]:
    out = []
    for target in scene.targets:
        n = usable_goal_poses(scene, field, target)
        if n < MIN_GOAL_POSES:
            out.append(f"target '{target.query}' has {n} usable goal poses (< {MIN_GOAL_POSES}): its r1 circle is "
                       "blocked, out of bounds or out of sight")
    return out


def corridor_failures(scene, field, z: float = 1.2, step: float = 0.05) -> list[str]:
    from scipy import ndimage

    lo, hi = np.asarray(scene.bounds[0]), np.asarray(scene.bounds[1])
    xs, ys = np.arange(lo[0], hi[0], step), np.arange(lo[1], hi[1], step)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    points = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], axis=1)
    free = (field.clearance(points) >= CORRIDOR_CLEARANCE).reshape(gx.shape)
    components, _ = ndimage.label(free)

    def component_of(p):
        i = int(np.clip(round((p[0] - xs[0]) / step), 0, len(xs) - 1))
        j = int(np.clip(round((p[1] - ys[0]) / step), 0, len(ys) - 1))
        return components[i, j]

    out = []
    for target in scene.targets:
        goals = [g for g in goal_points(target, z) if field.in_bounds(g) and field.clearance_at(*g) >= target.r2]
        reachable = {component_of(g) for g in goals} - {0}
        for name, box in scene.start_regions.items():
            if component_of(np.asarray(box, dtype=np.float64).mean(axis=0)) not in reachable:
                out.append(f"target '{target.query}' cannot be reached from start region '{name}' through "
                           f"passages of at least {CORRIDOR_M} m at z = {z} m")
    return out


def seen_share(scene, target, eyes: np.ndarray) -> float:
    """The share of `eyes` from which no other object's Gaussian is near the sight line to the target."""
    from scipy.spatial import cKDTree

    opaque = scene.opacities() > OPAQUE
    others = cKDTree(scene.means[opaque & (scene.labels != target.label_id)])
    visible = [np.all(others.query(eye + np.linspace(0.0, 1.0, 50)[:, None] * (target.centroid - eye))[0] > SIGHT_RADIUS)
               for eye in eyes]
    return float(np.mean(visible))


def sight_failures(scene, eyes: int = 60, seed: int = 0) -> list[str]:
    if "seen" not in scene.start_regions:
        return ["the scene has no 'seen' start region"]
    box = np.asarray(scene.start_regions["seen"], dtype=np.float64)
    points = np.random.default_rng(seed).uniform(box[0], box[1], size=(eyes, 3))
    out = []
    for target in scene.targets:
        share = seen_share(scene, target, points)
        if share < MIN_SEEN_SHARE:
            out.append(f"target '{target.query}' is in sight from {share:.0%} of the seen start region "
                       f"(< {MIN_SEEN_SHARE:.0%})")
    return out


CHECKS = {
    "start regions free": start_region_failures,
    "goal poses": goal_pose_failures,
    "corridors": corridor_failures,
    "targets in sight": lambda scene, field: sight_failures(scene),
}


def room_failures(scene, field) -> dict[str, list[str]]:
    """{check name: reasons} for every check that fails; {} for a flyable room."""
    out = {}
    for name, check in CHECKS.items():
        reasons = check(scene, field)
        if reasons:
            out[name] = reasons
    return out
