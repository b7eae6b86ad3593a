"""Render ms/frame with and without frustum culling, and batched rendering ms/frame.

Scene: the embedded room (`singer.sim.room.build_room(0)`) when that module is present,
else a stand-in of ~40k surface Gaussians (an 8 x 6 x 3 m textured box with clutter); the
result names which one was used. Poses: drone hovers inside the room's start regions
("seen" and "unseen" alternately) at 1.0-1.4 m, yaws all around, a little pitch and roll:
the views a closed-loop episode starts from.

One-frame rendering (`results`): 64x36, 160x90 and 640x360, numba threads 1 (serial kernel
builds) and 2 (OpenMP ones); per pose the unculled and the culled render run back to back
(and must give the same image), so load on the shared machine hits both alike. Each
configuration: warm-up, then the median over the poses; repeated and the minimum of the
medians kept, because load only ever adds time.

Batched rendering (`batch`): `render_states` of B drones in one call at 64x36 with 2
threads (parallel over frames), ms per frame for B = 1, 8, 32, 64; minimum over repeats.
Also the mean fraction of the scene's Gaussians a culled frame projects.

Where the time goes (`phases`): the four kernel steps of one frame (cull, project, bin,
composite) timed one by one on one thread at 64x36, from the views a closed-loop flight
actually sees: hovering in the seen start region, facing a target across the room. Those
views see about five times as many Gaussians as the all-round poses above (a wall close up
hides most of the room), so they are the ones a rollout's render cost follows.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

from singer.sim import frames
from singer.sim.camera import Camera
from singer.sim.render import SplatRenderer
from singer.sim.scene import SH_C0, Scene

RESOLUTIONS = ((64, 36), (160, 90), (640, 360))
# Judged in docs/measurements.md (bench/measurements.py reads this literal).
GOALS = {
    "results.160x90_threads1.ms_per_frame": ("<=", 5.0, "render 160x90, 1 thread (ms per frame)"),
    "results.160x90_threads2.ms_per_frame": ("<=", 5.0, "render 160x90, 2 threads (ms per frame)"),
    "results.640x360_threads1.fps": (">=", 25.0, "render 640x360, 1 thread (frames/s)"),
    "results.640x360_threads2.fps": (">=", 25.0, "render 640x360, 2 threads (frames/s)"),
    "cull_identical": ("==", True, "frustum culling leaves every image bit-identical"),
    "batch.batch_equals_threads1": ("==", True, "batched 2-thread render equals the 1-thread one"),
}
THREADS = (1, 2)
POSES = 32
REPEATS = 3
BATCH_SIZES = (1, 8, 32, 64)
BATCH_RESOLUTION = (64, 36)
BATCH_THREADS = 2
BATCH_REPEATS = 5
OUTPUTS = ("rgb", "depth", "label_weights", "alpha")


def surface_scene(num_gaussians: int = 40_000, seed: int = 0) -> Scene:
    """Flat, overlapping Gaussians on the walls, floor and ceiling of a room, plus boxes."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([8.0, 6.0, 3.0])
    # (normal axis, plane coordinate) for floor, ceiling and four walls; then 6 box faces x 4.
    planes = [(2, lo[2]), (2, hi[2]), (0, lo[0]), (0, hi[0]), (1, lo[1]), (1, hi[1])]
    per_plane = num_gaussians * 3 // (4 * len(planes))
    means, normals_axis = [], []
    for axis, coord in planes:
        p = rng.uniform(lo, hi, (per_plane, 3))
        p[:, axis] = coord
        means.append(p)
        normals_axis.append(np.full(per_plane, axis))
    boxes = num_gaussians - per_plane * len(planes)
    centres = rng.uniform([1.5, 1.0, 0.0], [6.5, 5.0, 0.0], (4, 3))
    for b in range(4):
        size = rng.uniform(0.4, 1.2, 3)
        k = boxes // 4 if b < 3 else boxes - 3 * (boxes // 4)
        p = rng.uniform(-0.5, 0.5, (k, 3)) * size
        axis = rng.integers(0, 3, k)
        p[np.arange(k), axis] = np.sign(rng.normal(size=k)) * 0.5 * size[axis]
        means.append(p + centres[b] + [0.0, 0.0, 0.5 * size[2]])
        normals_axis.append(axis)
    means = np.concatenate(means)
    axis = np.concatenate(normals_axis)
    n = means.shape[0]
    # Flat discs: two in-plane scales of a few cm, a thin one along the normal.
    scales = rng.uniform(0.03, 0.08, (n, 3))
    scales[np.arange(n), axis] = 0.004
    # Checker texture + noise so the images have structure.
    checker = (np.floor(means[:, 0] * 2) + np.floor(means[:, 1] * 2) + np.floor(means[:, 2] * 2)) % 2
    colour = 0.25 + 0.5 * checker[:, None] * rng.uniform(0.5, 1.0, (1, 3)) + rng.normal(0, 0.05, (n, 3))
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    return Scene(
        means=means.astype(np.float32), log_scales=np.log(scales).astype(np.float32),
        quats=quats.astype(np.float32), opacity_logits=np.full(n, 3.0, np.float32),
        sh=((colour - 0.5) / SH_C0)[:, None, :].astype(np.float32),
        labels=(axis + 1).astype(np.int32), label_names=["wall", "x", "y", "z"],
        bounds=np.stack([lo + 0.3, hi - 0.3]), targets=[], name="surface-standin",
        start_regions={"seen": np.array([[3.0, 2.2, 0.8], [4.5, 3.2, 1.6]])},
    )


def load_scene() -> tuple[Scene, str]:
    try:
        from singer.sim.room import build_room
    except ImportError:
        return surface_scene(), "surface stand-in (singer.sim.room not available)"
    return build_room(0), "room build_room(0)"


def bench_poses(scene: Scene, count: int = POSES, seed: int = 0) -> np.ndarray:
    """(count, 10) hover states in the start regions at 1.0-1.4 m, yaws evenly around the
    circle (shuffled), pitch and roll of a few degrees."""
    rng = np.random.default_rng(seed)
    regions = [np.asarray(r, dtype=np.float64) for r in scene.start_regions.values()] or [scene.bounds]
    yaws = rng.permutation(np.linspace(-math.pi, math.pi, count, endpoint=False))
    states = []
    for i in range(count):
        lo, hi = regions[i % len(regions)]
        pos = rng.uniform(lo, hi)
        pos[2] = rng.uniform(1.0, 1.4)
        state = frames.hover_state(pos, yaw=yaws[i])
        pitch, roll = rng.normal(0.0, 0.05, 2)
        q = frames.quat_mul(state[frames.QUAT], [math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0])
        state[frames.QUAT] = frames.quat_mul(q, [math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0])
        states.append(state)
    return np.stack(states)


def time_cull_pairs(renderer: SplatRenderer, states: np.ndarray) -> dict:
    """Median ms/frame over the poses, unculled and culled back to back per pose; checks the
    two images are identical; fraction of the Gaussians projected by the culled frames."""
    plain, culled = renderer.new_frame(), renderer.new_frame()
    renderer.render_state(states[0], out=plain, cull=False)  # JIT compile / load, warm caches
    renderer.render_state(states[0], out=culled, cull=True)
    t_plain, t_cull, projected = [], [], []
    identical = True
    for state in states:
        t0 = time.perf_counter()
        renderer.render_state(state, out=plain, cull=False)
        t1 = time.perf_counter()
        renderer.render_state(state, out=culled, cull=True)
        t2 = time.perf_counter()
        t_plain.append(t1 - t0)
        t_cull.append(t2 - t1)
        projected.append(renderer.last_projected)
        identical &= all(np.array_equal(getattr(plain, k), getattr(culled, k)) for k in OUTPUTS)
    return {"nocull": float(np.median(t_plain) * 1e3), "cull": float(np.median(t_cull) * 1e3),
            "projected": float(np.mean(projected)), "identical": bool(identical),
            "visible_last": renderer.last_visible, "tile_entries_last": renderer.last_tile_entries}


def bench_one_frame(scene: Scene, states: np.ndarray) -> dict:
    results = {}
    for width, height in RESOLUTIONS:
        camera = Camera.scaled(width, height)
        for threads in THREADS:
            renderer = SplatRenderer(scene, camera, threads=threads)
            runs = [time_cull_pairs(renderer, states) for _ in range(REPEATS)]
            cull = [r["cull"] for r in runs]
            nocull = [r["nocull"] for r in runs]
            fresh = SplatRenderer(scene, camera, threads=threads)
            fresh.render_state(states[0])
            t0 = time.perf_counter()
            for state in states[:10]:
                fresh.render_state(state)  # a new Frame per call, as most callers use it
            results[f"{width}x{height}_threads{threads}"] = {
                "ms_per_frame": round(min(cull), 3),  # the default renderer (cull=True)
                "ms_per_frame_nocull": round(min(nocull), 3),
                "cull_speedup": round(min(nocull) / min(cull), 2),
                "ms_per_frame_medians": [round(m, 3) for m in cull],
                "ms_per_frame_nocull_medians": [round(m, 3) for m in nocull],
                "ms_per_frame_new_frame": round((time.perf_counter() - t0) / 10 * 1e3, 3),
                "fps": round(1e3 / min(cull), 1),
                "cull_projected_fraction": round(runs[-1]["projected"] / scene.num_gaussians, 4),
                "cull_identical": all(r["identical"] for r in runs),
                "visible_gaussians_last": runs[-1]["visible_last"],
                "tile_entries_last": runs[-1]["tile_entries_last"],
            }
    return results


def bench_batches(scene: Scene, states: np.ndarray) -> dict:
    camera = Camera.scaled(*BATCH_RESOLUTION)
    renderer = SplatRenderer(scene, camera, threads=BATCH_THREADS)
    serial = SplatRenderer(scene, camera, threads=1)
    rows = {}
    for size in BATCH_SIZES:
        batch_states = states[np.arange(size) % len(states)]
        out = renderer.new_batch(size)
        renderer.render_states(batch_states, out=out)  # warm-up
        best = math.inf
        for _ in range(BATCH_REPEATS):
            t0 = time.perf_counter()
            renderer.render_states(batch_states, out=out)
            best = min(best, time.perf_counter() - t0)
        rows[str(size)] = {"ms_per_frame": round(best / size * 1e3, 3), "frames_per_s": round(size / best, 1),
                           "ms_per_batch": round(best * 1e3, 3)}
    # Reference points: the same 64 frames one render_state call at a time (serial kernels),
    # and one batch on one thread.
    batch_states = states[np.arange(BATCH_SIZES[-1]) % len(states)]
    frame = serial.new_frame()
    serial.render_state(batch_states[0], out=frame)
    best_loop = best_serial = math.inf
    out = serial.new_batch(len(batch_states))
    serial.render_states(batch_states, out=out)
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        for state in batch_states:
            serial.render_state(state, out=frame)
        t1 = time.perf_counter()
        serial.render_states(batch_states, out=out)
        t2 = time.perf_counter()
        best_loop, best_serial = min(best_loop, t1 - t0), min(best_serial, t2 - t1)
    same = all(np.array_equal(getattr(out[i], k), getattr(renderer.render_states(batch_states)[i], k))
               for i in range(len(batch_states)) for k in OUTPUTS)
    return {
        "resolution": list(BATCH_RESOLUTION), "threads": BATCH_THREADS, "batches": rows,
        f"single_frame_loop_threads1_B{len(batch_states)}_ms_per_frame": round(best_loop / len(batch_states) * 1e3, 3),
        f"batch_threads1_B{len(batch_states)}_ms_per_frame": round(best_serial / len(batch_states) * 1e3, 3),
        "batch_equals_threads1": bool(same),
    }


def flight_poses(scene: Scene, count: int = POSES, seed: int = 0) -> np.ndarray:
    """(count, 10) hovers in the seen start region, each facing a target (cycling over them)."""
    rng = np.random.default_rng(seed)
    region = np.asarray(scene.start_regions.get("seen", scene.bounds), dtype=np.float64)
    states = []
    for k in range(count):
        position = rng.uniform(region[0], region[1])
        target = np.asarray(scene.targets[k % len(scene.targets)].centroid) if scene.targets else position + [1, 0, 0]
        offset = target - position
        states.append(frames.hover_state(position, float(math.atan2(offset[1], offset[0]))))
    return np.stack(states)


def bench_phases(scene: Scene, states: np.ndarray) -> dict:
    """Mean ms per frame of each kernel step (serial builds, one thread) over `states`, at the
    policy's 64x36, without label weights as in a learned-heatmap rollout; min over repeats."""
    from singer.sim import _render_kernels as k

    camera = Camera.scaled(*BATCH_RESOLUTION)
    r = SplatRenderer(scene, camera, threads=1)
    ci = r.cull_index
    frame = r.new_frame()
    no_labels = np.empty((camera.height, camera.width, 0), np.float32)
    best = {name: math.inf for name in ("cull", "project", "bin", "composite")}
    counts = {"candidates": 0, "visible": 0, "tile_entries": 0}
    for _ in range(REPEATS + 1):  # the first pass is the warm-up (JIT cache loads)
        spent = dict.fromkeys(best, 0.0)
        counts = dict.fromkeys(counts, 0)
        for state in states:
            cam_pos, r_wc = frames.camera_pose(state)
            r_cw = np.ascontiguousarray(r_wc.T)
            sl = r._slots
            t0 = time.perf_counter()
            n = k.cull_frame(r_cw, cam_pos, r._intrinsics, camera.width, camera.height, r.near, camera.far,
                             r._tiles_x, r._tiles_y, ci.start, ci.members, ci.centre, ci.half, ci.scale,
                             sl["bitmap"][0], sl["cands"][0])
            t1 = time.perf_counter()
            records, depth, rects, tile_counts = (sl[x][0] for x in ("records", "depth", "rects", "tile_counts"))
            entries = k.project_gaussians_serial(
                sl["cands"][0], n, 1, r.means, r.cov3d, r.opacity, r.power_min, r.colors, r.sh, r.sh_degree,
                r.labels, r_cw, cam_pos, r._intrinsics, camera.width, camera.height, r.near, camera.far,
                r._tiles_x, r._tiles_y, records, depth, rects, tile_counts)
            t2 = time.perf_counter()
            if entries > sl["tile_ids"].shape[1]:
                r._ensure_slots(1, entries)
                sl = r._slots
            visible = k.bin_gaussians(tile_counts, rects, sl["depth_bits"][0], n, r._tiles_x, sl["visible"][0],
                                      sl["sort_scratch"][0], sl["histogram"][0], sl["tile_offsets"][0],
                                      sl["tile_cursor"][0], sl["tile_ids"][0])
            t3 = time.perf_counter()
            k.composite_tiles_serial(records, sl["tile_offsets"][0], sl["tile_ids"][0], r._tile_order, r._tiles_x,
                                     r.background, frame.rgb, frame.depth, frame.alpha, no_labels,
                                     r._tile_scratch, r._row_alive, r._labels_used)
            t4 = time.perf_counter()
            for name, seconds in zip(spent, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                spent[name] += seconds
            for name, value in zip(counts, (n, visible, entries)):
                counts[name] += value
        best = {name: min(best[name], spent[name]) for name in best}
    frames_n = len(states)
    ms = {name: round(value / frames_n * 1e3, 3) for name, value in best.items()}
    return {"resolution": list(BATCH_RESOLUTION), "threads": 1, "poses": "seen region, facing a target",
            "ms_per_frame": ms, "total_ms_per_frame": round(sum(ms.values()), 3),
            **{f"mean_{name}": round(value / frames_n, 1) for name, value in counts.items()}}


def main() -> dict:
    scene, scene_desc = load_scene()
    states = bench_poses(scene)
    results = bench_one_frame(scene, states)
    batch = bench_batches(scene, states)
    key = f"{BATCH_RESOLUTION[0]}x{BATCH_RESOLUTION[1]}_threads1"
    return {
        "scene": scene_desc,
        "num_gaussians": scene.num_gaussians,
        "num_labels": len(scene.label_names),
        "poses": len(states),
        "repeats": REPEATS,
        "cpu_count": os.cpu_count(),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "cull_projected_fraction_mean": results[key]["cull_projected_fraction"],
        "cull_identical": all(r["cull_identical"] for r in results.values()),
        "results": results,
        "batch": batch,
        "phases": bench_phases(scene, flight_poses(scene)),
        "note": "measured on a shared 2-core machine under load: min over repeats of the median "
                "(one-frame) or of the batch time",
    }


if __name__ == "__main__":
    import json

    print(json.dumps(main(), indent=2))
