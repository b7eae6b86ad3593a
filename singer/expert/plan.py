"""Expert planning: goal poses, OMPL RRT* branch trees, unseen launches and single paths.

Validity everywhere is "clearance >= `clearance + edge_resolution / 2`, inside the flight
volume": states are checked every `edge_resolution` along an edge and the distance field is
(close to) 1-Lipschitz, so the extra half step guarantees `clearance` along the whole edge,
not only at the checked samples.

OMPL runs in a fresh child interpreter for every call. Its global RNG can be seeded only
before its first use in a process, so a fresh process is the only way to make a result
depend on the seed alone and not on whatever planned before in the parent. The child is a
plain subprocess (not `multiprocessing`), which also works inside daemonic pool workers,
where multiprocessing refuses to start children.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from singer.sim.collision import DistanceField

DEFAULT_CLEARANCE = 0.45
EDGE_RESOLUTION = 0.1
MERGE_DISTANCE = 0.25
ALTITUDE_BAND = (0.8, 1.6)
# Tree budget: ~5000 vertices and ~3000 leaves in an 8 x 6 m room band, branches within 0.2 %
# of straight where straight is free (bench/bench_plan.py); iterations, not seconds, so the
# tree is the same on any machine.
TREE_ITERATIONS = 8000
TREE_RANGE = 1.0
PATH_ITERATIONS = 6000
PATH_MIN_ITERATIONS = 500
PATH_NODE_SPACING = 0.5
MIN_BRANCH_LENGTH = 1.0
LINE_OF_SIGHT_CLEARANCE = 0.05
LINE_OF_SIGHT_IGNORE = 0.4
TARGET_SURFACE_IGNORE = 0.15
CHILD_TIMEOUT_S = 900.0

_REPO_ROOT = Path(__file__).resolve().parents[2]
_STREAM_TREE, _STREAM_PATHS, _STREAM_FPS, _STREAM_LAUNCH = 1, 2, 3, 4


class PlanningError(ValueError):
    """No goal, tree, branch or path satisfies the request."""

    exit_code = 2


# ---------------------------------------------------------------------------- goal pose
def goal_pose(target, field: DistanceField, *, altitude: float | None = None,
              altitude_band: tuple[float, float] = ALTITUDE_BAND, clearance: float | None = None,
              rng, target_points=None, n_angles: int = 72,
              line_of_sight_ignore: float = LINE_OF_SIGHT_IGNORE,
              tie_tolerance: float = 0.05) -> tuple[np.ndarray, float]:
    """Goal position (3,) on the r1 circle around `target.centroid` at flight altitude, and
    the yaw facing the centroid. Among candidates in bounds, with clearance >= `clearance`
    (default `target.r2`) and a free line of sight to the target, the one of largest
    clearance wins; candidates within `tie_tolerance` of it are tied and `rng` picks one.

    Line of sight: the segment toward the centroid must keep clearance >= 0.05 m until it
    reaches the object. With `target_points` (M, 3) (the object's own points, e.g. the means
    of its Gaussians) the segment counts until it comes within 0.15 m of them; without, the
    last `line_of_sight_ignore` metres before the centroid are ignored, which is too little
    for objects larger than that."""
    rng = np.random.default_rng(rng)
    if not target.r1 > 0:
        raise ValueError(f"target {target.query!r} has goal radius r1={target.r1}; it must be positive")
    centroid = np.asarray(target.centroid, dtype=np.float64).reshape(3)
    required = float(target.r2 if clearance is None else clearance)
    if altitude is None:
        low, high = _check_band(altitude_band)
        z = float(np.clip(centroid[2], low, high))
    else:
        z = float(altitude)
    angles = 2.0 * np.pi * np.arange(n_angles) / n_angles
    candidates = np.stack([centroid[0] + target.r1 * np.cos(angles),
                           centroid[1] + target.r1 * np.sin(angles),
                           np.full(n_angles, z)], axis=1)
    clear = np.asarray(field.clearance(candidates))
    ok = field.in_bounds(candidates) & (clear >= required)
    target_tree = None
    if target_points is not None:
        target_points = np.asarray(target_points, dtype=np.float64).reshape(-1, 3)
        if target_points.shape[0] == 0:
            raise ValueError(f"target_points of {target.query!r} is empty")
        target_tree = cKDTree(target_points)
    # Objects on walls lie outside the flyable bounds, where `field` reports 0 clearance; the
    # sight line is judged on the whole padded grid instead.
    grid_high = field.origin + (np.array(field.grid.shape) - 1) * field.voxel
    sight_field = DistanceField(field.grid, field.origin, field.voxel, np.stack([field.origin, grid_high]),
                                field.max_clearance)
    for i in np.flatnonzero(ok):
        ok[i] = _line_of_sight(sight_field, candidates[i], centroid, line_of_sight_ignore, target_tree)
    if not ok.any():
        raise PlanningError(
            f"no goal pose for target {target.query!r}: none of {n_angles} points on the "
            f"r1={target.r1} m circle at z={z:.2f} m is in bounds with clearance >= {required} m "
            f"and a free line of sight to the centroid {centroid.round(3).tolist()}")
    best = clear[ok].max()
    tied = np.flatnonzero(ok & (clear >= best - tie_tolerance))
    position = candidates[tied[rng.integers(tied.size)]]
    yaw = math.atan2(centroid[1] - position[1], centroid[0] - position[0])
    return position.copy(), float(yaw)


def _line_of_sight(field, eye, centroid, ignore, target_tree):
    # The object's own points block the last stretch; only what lies before them matters.
    d = float(np.linalg.norm(centroid - eye))
    n = max(int(math.ceil(d / field.voxel)), 1) + 1
    samples = eye + np.linspace(0.0, 1.0, n)[:, None] * (centroid - eye)
    if target_tree is None:
        keep = np.linalg.norm(samples - centroid, axis=1) > ignore
    else:
        near_object = target_tree.query(samples)[0] < TARGET_SURFACE_IGNORE
        keep = np.arange(n) < (np.argmax(near_object) if near_object.any() else n)
    return bool(np.all(np.asarray(field.clearance(samples[keep])) >= LINE_OF_SIGHT_CLEARANCE))


# ---------------------------------------------------------------------------- branches
def plan_branches(field: DistanceField, goal_position, *, nbranches: int, seed: int,
                  altitude_band: tuple[float, float] = ALTITUDE_BAND,
                  fixed_altitude: float | None = None, clearance: float = DEFAULT_CLEARANCE,
                  edge_resolution: float = EDGE_RESOLUTION, merge_distance: float = MERGE_DISTANCE,
                  max_iterations: int = TREE_ITERATIONS, planning_time: float | None = None,
                  range_: float = TREE_RANGE, start_region=None, avoid_region=None,
                  avoid_margin: float = 0.5, min_length: float = MIN_BRANCH_LENGTH,
                  stats: dict | None = None) -> list[np.ndarray]:
    """`nbranches` root-to-leaf paths of an RRT* tree rooted at the goal, each reversed to
    fly leaf -> goal (K, 3) and ending exactly at `goal_position`.

    The tree grows for `max_iterations` iterations toward a goal it can never reach, so it
    fills the flight volume. Leaves whose branch is shorter than `min_length`, lies outside
    `start_region` (a (2, 3) box, when given) or passes within `avoid_margin` of
    `avoid_region` (a box, e.g. the unseen start region, so that unseen launches there stay
    off every training branch) are not candidates; the chosen far ends are a
    farthest-point spread of the candidates started from a seed-chosen one. Nodes closer
    than `merge_distance` to the previous kept node are dropped where the shortcut edge is
    still valid. `planning_time` (s) additionally caps the wall time, at the price of
    reproducibility. `stats`, when given, receives tree size and timings."""
    if nbranches < 1:
        raise ValueError(f"nbranches must be >= 1, got {nbranches}")
    goal = np.asarray(goal_position, dtype=np.float64).reshape(3)
    volume = _flight_volume(field, altitude_band, fixed_altitude)
    threshold = clearance + edge_resolution / 2
    _check_state(field, goal, volume, threshold, fixed_altitude, "goal")
    job = dict(kind="tree", seed=int(seed), volume=volume.tolist(), fixed_altitude=fixed_altitude,
               threshold=threshold, edge_resolution=edge_resolution, range=range_,
               max_iterations=int(max_iterations), planning_time=planning_time,
               root=goal.tolist())
    started = time.perf_counter()
    out = _run_child(field, job)
    wall = time.perf_counter() - started
    vertices, parents, root = out["vertices"], out["parents"], int(out["root"])
    vertices[root] = goal  # exact, whatever OMPL's state copy did
    paths = _root_to_leaf_paths(parents, root)
    leaves = len(paths)
    if start_region is not None:
        region = _check_box(start_region, "start_region")
        paths = [p for p in paths if np.all((vertices[p[-1]] >= region[0]) & (vertices[p[-1]] <= region[1]))]
    paths = [p for p in paths if _polyline_length(vertices[p]) >= min_length]
    avoid = None
    if avoid_region is not None:
        avoid = _check_box(avoid_region, "avoid_region")
        near = _near_box(vertices, avoid, avoid_margin, edge_resolution, parents)
        paths = [p for p in paths if not near[p].any()]
    if len(paths) < nbranches:
        raise PlanningError(
            f"the RRT* tree from goal {goal.round(3).tolist()} has only {len(paths)} candidate branches "
            f"(length >= {min_length} m{', far end in start_region' if start_region is not None else ''}"
            f"{', away from avoid_region' if avoid_region is not None else ''}) "
            f"after {int(out['iterations'])} iterations; {nbranches} requested: raise max_iterations")
    ends = vertices[[p[-1] for p in paths]]
    chosen = farthest_point_order(ends, nbranches, np.random.default_rng([_seed_word(seed), _STREAM_FPS]))

    def edge_ok(a, b):
        if not field.segment_clear(a, b, threshold, edge_resolution):
            return False
        return avoid is None or _segment_box_distance(a, b, avoid, edge_resolution) >= avoid_margin

    branches = []
    for i in chosen:
        merged = _merge_close_nodes(vertices[paths[i]], edge_ok, merge_distance)
        branch = merged[::-1].copy()
        branch[-1] = goal
        branches.append(branch)
    if stats is not None:
        stats.update(vertices=int(vertices.shape[0]), leaves=leaves,
                     candidates=len(paths), iterations=int(out["iterations"]),
                     plan_s=float(out["plan_s"]), child_s=float(out["child_s"]), wall_s=wall)
    return branches


def farthest_point_order(points: np.ndarray, k: int, rng) -> list[int]:
    """Indices of `k` points by greedy farthest-point sampling from an `rng`-chosen first."""
    points = np.asarray(points, dtype=np.float64)
    if k > points.shape[0]:
        raise ValueError(f"cannot pick {k} of {points.shape[0]} points")
    first = int(np.random.default_rng(rng).integers(points.shape[0]))
    chosen = [first]
    nearest = np.linalg.norm(points - points[first], axis=1)
    for _ in range(k - 1):
        nxt = int(np.argmax(nearest))
        chosen.append(nxt)
        nearest = np.minimum(nearest, np.linalg.norm(points - points[nxt], axis=1))
    return chosen


def _near_box(vertices, box, margin, resolution, parents):
    # Per vertex: whether the edge from its parent comes within `margin` of the box, so a
    # branch is near the box iff one of its vertices is.
    near = np.zeros(vertices.shape[0], dtype=bool)
    for v in np.flatnonzero(parents >= 0):
        near[v] = _segment_box_distance(vertices[parents[v]], vertices[v], box, resolution) < margin
    return near


def _segment_box_distance(a, b, box, resolution):
    # Sampled every `resolution`: exact at the samples, within resolution / 2 in between.
    n = max(int(math.ceil(np.linalg.norm(b - a) / resolution)), 1) + 1
    samples = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    gap = np.maximum(np.maximum(box[0] - samples, samples - box[1]), 0.0)
    return float(np.min(np.linalg.norm(gap, axis=1)))


def _root_to_leaf_paths(parents: np.ndarray, root: int) -> list[list[int]]:
    has_child = np.zeros(parents.shape[0], dtype=bool)
    has_child[parents[parents >= 0]] = True
    paths = []
    for leaf in np.flatnonzero(~has_child):
        if leaf == root or parents[leaf] < 0:
            continue
        path = [int(leaf)]
        while path[-1] != root:
            path.append(int(parents[path[-1]]))
        paths.append(path[::-1])
    return paths


def _merge_close_nodes(path, edge_ok, merge_distance):
    # Drop a node close to the last kept one only where skipping it leaves a valid edge;
    # both ends always stay.
    kept = [path[0]]
    for i in range(1, len(path) - 1):
        if np.linalg.norm(path[i] - kept[-1]) < merge_distance and edge_ok(kept[-1], path[i + 1]):
            continue
        kept.append(path[i])
    while (len(kept) > 1 and np.linalg.norm(path[-1] - kept[-1]) < merge_distance
           and edge_ok(kept[-2], path[-1])):
        kept.pop()
    kept.append(path[-1])
    return np.array(kept)


# ---------------------------------------------------------------------------- single paths
def plan_paths(field: DistanceField, starts, goal_position, *, seed: int,
               altitude_band: tuple[float, float] = ALTITUDE_BAND,
               fixed_altitude: float | None = None, clearance: float = DEFAULT_CLEARANCE,
               edge_resolution: float = EDGE_RESOLUTION, max_iterations: int = PATH_ITERATIONS,
               min_iterations: int = PATH_MIN_ITERATIONS, range_: float = TREE_RANGE,
               node_spacing: float = PATH_NODE_SPACING) -> list[np.ndarray | None]:
    """One RRT* query per start (one child process for all), each path (K, 3) from its start
    to exactly `goal_position`, or None where no path was found within `max_iterations`.
    A query stops at `min_iterations` once it has a solution. Paths are shortcut greedily
    (farthest valid node first) and resampled so nodes are at most `node_spacing` apart,
    which keeps a spline through them close to the checked straight edges."""
    goal = np.asarray(goal_position, dtype=np.float64).reshape(3)
    starts = np.asarray(starts, dtype=np.float64).reshape(-1, 3)
    volume = _flight_volume(field, altitude_band, fixed_altitude)
    threshold = clearance + edge_resolution / 2
    _check_state(field, goal, volume, threshold, fixed_altitude, "goal")
    for s in starts:
        _check_state(field, s, volume, threshold, fixed_altitude, "start")
    if starts.shape[0] == 0:
        return []
    job = dict(kind="paths", seed=int(seed), volume=volume.tolist(), fixed_altitude=fixed_altitude,
               threshold=threshold, edge_resolution=edge_resolution, range=range_,
               max_iterations=int(max_iterations), min_iterations=int(min_iterations),
               goal=goal.tolist(), starts=starts.tolist())
    out = _run_child(field, job)
    paths = []
    for i in range(starts.shape[0]):
        raw = out[f"path_{i}"]
        if raw.shape[0] < 2:
            paths.append(None)
            continue
        raw[0], raw[-1] = starts[i], goal
        short = _shortcut(raw, field, threshold, edge_resolution)
        paths.append(_resample(short, node_spacing))
    return paths


def plan_path(field: DistanceField, start, goal_position, *, seed: int, **kwargs) -> np.ndarray:
    """`plan_paths` for one start; raises PlanningError when no path is found."""
    path = plan_paths(field, np.asarray(start, dtype=np.float64).reshape(1, 3), goal_position,
                      seed=seed, **kwargs)[0]
    if path is None:
        raise PlanningError(f"RRT* found no path from {np.round(start, 3).tolist()} to "
                            f"{np.round(goal_position, 3).tolist()}")
    return path


def _shortcut(path, field, threshold, resolution):
    kept, i = [path[0]], 0
    while i < len(path) - 1:
        j = len(path) - 1
        while j > i + 1 and not field.segment_clear(path[i], path[j], threshold, resolution):
            j -= 1
        kept.append(path[j])
        i = j
    return np.array(kept)


def _resample(path, spacing):
    out = [path[0]]
    for a, b in zip(path[:-1], path[1:]):
        n = max(int(math.ceil(np.linalg.norm(b - a) / spacing)), 1)
        out.extend(a + (b - a) * (k / n) for k in range(1, n + 1))
    out = np.array(out)
    out[-1] = path[-1]
    return out


# ---------------------------------------------------------------------------- unseen launches
def unseen_launches(field: DistanceField, region, branches, n: int, *, rng,
                    clearance: float = DEFAULT_CLEARANCE, min_branch_distance: float = 0.5,
                    min_spacing: float = 0.2, goal_position=None, seed: int = 0,
                    altitude_band: tuple[float, float] = ALTITUDE_BAND,
                    fixed_altitude: float | None = None, edge_resolution: float = EDGE_RESOLUTION,
                    max_draws: int = 20000, max_rounds: int = 5) -> list[np.ndarray]:
    """`n` start positions (3,) drawn uniformly in `region` (2, 3): valid for the planner,
    at least `min_branch_distance` from every training branch polyline and `min_spacing`
    from each other, and, when `goal_position` is given, with an RRT* path to it (checked
    with `plan_paths` under `seed`; plan the launches' reference paths with `plan_paths`
    afterwards). Draws stop after `max_draws` candidates or `max_rounds` path-checking
    rounds (one child process each); too few launches raise PlanningError."""
    rng = np.random.default_rng(rng)
    region = _check_box(region, "region")
    volume = _flight_volume(field, altitude_band, fixed_altitude)
    threshold = clearance + edge_resolution / 2
    segments_a, segments_b = _segments(branches)
    accepted: list[np.ndarray] = []
    draws, rounds = 0, 0
    while len(accepted) < n:
        wanted = n - len(accepted)
        batch = []
        # A few spares per round, so one unreachable candidate rarely costs another child.
        while len(batch) < wanted + max(2, wanted // 2) and draws < max_draws:
            draws += 1
            p = rng.uniform(region[0], region[1])
            if fixed_altitude is not None:
                p[2] = fixed_altitude
            if not (np.all(p >= volume[0]) and np.all(p <= volume[1])):
                continue
            if field.clearance_at(*p) < threshold:
                continue
            if segments_a.shape[0] and _distance_to_segments(p, segments_a, segments_b) < min_branch_distance:
                continue
            if any(np.linalg.norm(p - q) < min_spacing for q in accepted + batch):
                continue
            batch.append(p)
        if not batch or rounds >= max_rounds:
            raise PlanningError(
                f"only {len(accepted)} of {n} unseen launches found in region {region.tolist()} "
                f"after {draws} draws and {rounds} path rounds (clearance >= {threshold:.3f} m, "
                f">= {min_branch_distance} m from {len(branches)} branches)")
        if goal_position is not None:
            paths = plan_paths(field, np.array(batch), goal_position, seed=seed + 7919 * rounds,
                               altitude_band=altitude_band, fixed_altitude=fixed_altitude,
                               clearance=clearance, edge_resolution=edge_resolution)
            batch = [p for p, path in zip(batch, paths) if path is not None]
        accepted.extend(batch[:wanted])
        rounds += 1
    return accepted


def branch_distance(points, branches) -> np.ndarray:
    """Distance (M,) from each point (M, 3) to the nearest segment of any branch polyline."""
    a, b = _segments(branches)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if a.shape[0] == 0:
        return np.full(points.shape[0], np.inf)
    return np.array([_distance_to_segments(p, a, b) for p in points])


def _segments(branches):
    pairs = [(br[:-1], br[1:]) for br in (np.asarray(b, dtype=np.float64) for b in branches) if len(br) > 1]
    if not pairs:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate([a for a, _ in pairs]), np.concatenate([b for _, b in pairs])


def _distance_to_segments(p, a, b):
    ab = b - a
    denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / denom, 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1)))


# ---------------------------------------------------------------------------- checks
def _check_band(band):
    low, high = (float(v) for v in band)
    if not high > low:
        raise ValueError(f"altitude_band must be (low, high) with high > low, got {band}")
    return low, high


def _check_box(box, name):
    box = np.asarray(box, dtype=np.float64)
    if box.shape != (2, 3) or not np.all(box[1] >= box[0]):
        raise ValueError(f"{name} must be a (2, 3) box with high >= low, got {box.tolist()}")
    return box


def _flight_volume(field, altitude_band, fixed_altitude):
    volume = np.array(field.bounds, dtype=np.float64)
    if fixed_altitude is not None:
        z = float(fixed_altitude)
        if not volume[0, 2] <= z <= volume[1, 2]:
            raise ValueError(f"fixed_altitude {z} is outside the field's z bounds {volume[:, 2].tolist()}")
        volume[:, 2] = z
        return volume
    low, high = _check_band(altitude_band)
    volume[0, 2], volume[1, 2] = max(volume[0, 2], low), min(volume[1, 2], high)
    if not volume[1, 2] > volume[0, 2]:
        raise ValueError(f"altitude_band {altitude_band} does not overlap the field's z bounds "
                         f"{np.asarray(field.bounds)[:, 2].tolist()}")
    return volume


def _check_state(field, p, volume, threshold, fixed_altitude, what):
    if fixed_altitude is not None and abs(p[2] - fixed_altitude) > 1e-9:
        raise PlanningError(f"{what} {p.round(3).tolist()} is not at the fixed altitude {fixed_altitude}")
    if not (np.all(p >= volume[0] - 1e-9) and np.all(p <= volume[1] + 1e-9)):
        raise PlanningError(f"{what} {p.round(3).tolist()} is outside the flight volume {volume.round(3).tolist()}")
    c = field.clearance_at(*p)
    if c < threshold:
        raise PlanningError(f"{what} {p.round(3).tolist()} has clearance {c:.3f} m < {threshold:.3f} m "
                            f"(clearance + edge_resolution / 2) required by the planner")


def _polyline_length(points):
    return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))


# ---------------------------------------------------------------------------- child process
def _run_child(field: DistanceField, job: dict) -> dict:
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="singer-ompl-") as tmp:
        tmp = Path(tmp)
        # Uncompressed: the child must start fast, and the file lives for one call.
        np.savez(tmp / "field.npz", grid=field.grid, origin=field.origin, voxel=np.float64(field.voxel),
                 bounds=field.bounds, max_clearance=np.float64(field.max_clearance))
        (tmp / "job.json").write_text(json.dumps(job))
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(_REPO_ROOT)] + [p for p in [env.get("PYTHONPATH")] if p])
        cmd = [sys.executable, "-c", "import sys; from singer.expert.plan import _child_main; _child_main(sys.argv[1])",
               str(tmp)]
        try:
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=CHILD_TIMEOUT_S)
        except subprocess.TimeoutExpired as exc:
            raise PlanningError(f"OMPL child process ran over {CHILD_TIMEOUT_S} s ({job['kind']})") from exc
        if proc.returncode != 0:
            raise PlanningError(f"OMPL child process failed ({job['kind']}, exit {proc.returncode}): "
                                f"{proc.stderr.strip()[-2000:]}")
        with np.load(tmp / "result.npz", allow_pickle=False) as data:
            out = {k: data[k] for k in data.files}
    out["child_s"] = np.float64(time.perf_counter() - started)
    return out


def _seed_word(seed: int) -> int:
    # SeedSequence takes non-negative integers only; negative seeds wrap to 64 bits.
    return int(seed) & 0xFFFFFFFFFFFFFFFF


def _ompl_seed(seed: int, stream: int) -> int:
    # OMPL ignores a seed of 0; map any integer seed to [1, 2**31 - 1).
    return int(np.random.SeedSequence([_seed_word(seed), stream]).generate_state(1)[0]) % (2**31 - 2) + 1


def _child_main(job_dir: str) -> None:
    from ompl import util as ou

    job_dir = Path(job_dir)
    job = json.loads((job_dir / "job.json").read_text())
    ou.setLogLevel(ou.LOG_WARN)
    stream = _STREAM_TREE if job["kind"] == "tree" else _STREAM_PATHS
    ou.RNG.setSeed(_ompl_seed(job["seed"], stream))
    with np.load(job_dir / "field.npz", allow_pickle=False) as data:
        field = DistanceField(data["grid"], data["origin"], float(data["voxel"]), data["bounds"],
                              float(data["max_clearance"]))
    if job["kind"] == "tree":
        result = _grow_tree(field, job)
    elif job["kind"] == "paths":
        result = _solve_paths(field, job)
    else:
        raise ValueError(f"unknown planning job kind {job['kind']!r}")
    np.savez(job_dir / "result.npz", **result)


def _space_information(field, job):
    from ompl import base as ob

    volume = np.array(job["volume"])
    fixed = job["fixed_altitude"]
    dims = 2 if fixed is not None else 3
    space = ob.RealVectorStateSpace(dims)
    bounds = ob.RealVectorBounds(dims)
    for i in range(dims):
        bounds.setLow(i, float(volume[0, i]))
        bounds.setHigh(i, float(volume[1, i]))
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    clearance_at, threshold = field.clearance_at, float(job["threshold"])
    if fixed is not None:
        z = float(fixed)

        def valid(s):
            return clearance_at(s[0], s[1], z) >= threshold
    else:
        def valid(s):
            return clearance_at(s[0], s[1], s[2]) >= threshold
    si.setStateValidityChecker(valid)
    # OMPL takes the edge-check step as a fraction of the space's extent.
    si.setStateValidityCheckingResolution(float(job["edge_resolution"]) / space.getMaximumExtent())
    si.setup()
    return space, si, dims


def _state(space, p, dims):
    s = space.allocState()
    for i in range(dims):
        s[i] = float(p[i])
    return s


def _to_xyz(s, dims, fixed):
    return [s[0], s[1], s[2]] if dims == 3 else [s[0], s[1], float(fixed)]


def _grow_tree(field, job):
    from ompl import base as ob, geometric as og

    space, si, dims = _space_information(field, job)
    pdef = ob.ProblemDefinition(si)
    volume = np.array(job["volume"])
    # A goal far outside the volume is never reached, so every iteration grows the tree.
    unreachable = volume[1] + 1e3
    pdef.setStartAndGoalStates(_state(space, job["root"], dims), _state(space, unreachable, dims), 0.0)
    planner = og.RRTstar(si)
    planner.setRange(float(job["range"]))
    planner.setGoalBias(0.0)
    planner.setProblemDefinition(pdef)
    planner.setup()
    max_iterations = int(job["max_iterations"])
    ptc = ob.PlannerTerminationCondition(lambda: planner.numIterations() >= max_iterations)
    if job.get("planning_time"):
        ptc = ob.plannerOrTerminationCondition(ptc, ob.timedPlannerTerminationCondition(float(job["planning_time"])))
    started = time.perf_counter()
    planner.solve(ptc)
    plan_s = time.perf_counter() - started
    data = ob.PlannerData(si)
    planner.getPlannerData(data)
    nv = data.numVertices()
    vertices = np.array([_to_xyz(data.getVertex(i).getState(), dims, job["fixed_altitude"]) for i in range(nv)])
    parents = np.full(nv, -1, dtype=np.int64)
    for i in range(nv):
        for child in data.getEdges(i):
            parents[child] = i
    return dict(vertices=vertices, parents=parents, root=np.int64(data.getStartIndex(0)),
                iterations=np.int64(planner.numIterations()), plan_s=np.float64(plan_s))


def _solve_paths(field, job):
    from ompl import base as ob, geometric as og

    space, si, dims = _space_information(field, job)
    max_iterations, min_iterations = int(job["max_iterations"]), int(job["min_iterations"])
    result = {}
    started = time.perf_counter()
    for i, start in enumerate(job["starts"]):
        pdef = ob.ProblemDefinition(si)
        pdef.setStartAndGoalStates(_state(space, start, dims), _state(space, job["goal"], dims), 1e-9)
        planner = og.RRTstar(si)
        planner.setRange(float(job["range"]))
        planner.setProblemDefinition(pdef)
        planner.setup()

        # RRT* hands its solution to the problem definition only when solve returns; its
        # best cost turns finite as soon as the tree reaches the goal.
        def done(planner=planner):
            n = planner.numIterations()
            return n >= max_iterations or (n >= min_iterations and math.isfinite(planner.bestCost().value()))

        planner.solve(ob.PlannerTerminationCondition(done))
        if pdef.hasExactSolution():
            states = pdef.getSolutionPath().getStates()
            result[f"path_{i}"] = np.array([_to_xyz(s, dims, job["fixed_altitude"]) for s in states])
        else:
            result[f"path_{i}"] = np.zeros((0, 3))
    result["plan_s"] = np.float64(time.perf_counter() - started)
    return result
