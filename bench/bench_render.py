"""Render ms/frame at 160x90 and 640x360 with 1 and 2 numba threads.

Scene: the embedded room (`singer.sim.room.build_room(0)`) when that module is present,
else a stand-in of ~40k surface Gaussians (an 8 x 6 x 3 m textured box with clutter); the
result names which one was used. Poses: a loop of level and tilted views inside the room.
threads=1 runs the serial kernel builds, threads=2 the OpenMP ones. Each configuration:
warm-up, then the median over the poses; repeated and the minimum of
the medians kept, because the machine is shared and load only ever adds time.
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

RESOLUTIONS = ((160, 90), (640, 360))
THREADS = (1, 2)
POSES = 30
REPEATS = 3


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
    )


def load_scene() -> tuple[Scene, str]:
    try:
        from singer.sim.room import build_room
    except ImportError:
        return surface_scene(), "surface stand-in (singer.sim.room not available)"
    return build_room(0), "room build_room(0)"


def bench_poses(scene: Scene, count: int = POSES) -> list[np.ndarray]:
    """Drone states on an ellipse inside the bounds, yawing around, some pitched/rolled."""
    lo, hi = scene.bounds
    centre, half = 0.5 * (lo + hi), 0.35 * (hi - lo)
    states = []
    for i in range(count):
        phase = 2 * math.pi * i / count
        pos = centre + half * np.array([math.cos(phase), math.sin(phase), 0.3 * math.sin(3 * phase)])
        state = frames.hover_state(pos, yaw=phase + math.pi * (0.5 + 0.3 * math.sin(2 * phase)))
        tilt = 0.15 * math.sin(5 * phase)
        state[frames.QUAT] = frames.quat_mul(state[frames.QUAT], [math.cos(tilt / 2), math.sin(tilt / 2) * 0.6,
                                                                   math.sin(tilt / 2) * 0.8, 0.0])
        states.append(state)
    return states


def time_renderer(renderer: SplatRenderer, states: list[np.ndarray]) -> float:
    out = renderer.new_frame()
    renderer.render_state(states[0], out=out)  # JIT compile / load from cache, warm caches
    times = []
    for state in states:
        t0 = time.perf_counter()
        renderer.render_state(state, out=out)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def main() -> dict:
    scene, scene_desc = load_scene()
    states = bench_poses(scene)
    results = {}
    for width, height in RESOLUTIONS:
        camera = Camera.scaled(width, height)
        for threads in THREADS:
            renderer = SplatRenderer(scene, camera, threads=threads)
            medians = [time_renderer(renderer, states) for _ in range(REPEATS)]
            fresh = SplatRenderer(scene, camera, threads=threads)
            fresh.render_state(states[0])
            t0 = time.perf_counter()
            for state in states[:10]:
                fresh.render_state(state)  # a new Frame per call, as most callers use it
            results[f"{width}x{height}_threads{threads}"] = {
                "ms_per_frame": round(min(medians), 3),
                "ms_per_frame_medians": [round(m, 3) for m in medians],
                "ms_per_frame_new_frame": round((time.perf_counter() - t0) / 10 * 1e3, 3),
                "fps": round(1e3 / min(medians), 1),
                "visible_gaussians_last": renderer.last_visible,
                "tile_entries_last": renderer.last_tile_entries,
            }
    return {
        "scene": scene_desc,
        "num_gaussians": scene.num_gaussians,
        "num_labels": len(scene.label_names),
        "poses": len(states),
        "repeats": REPEATS,
        "cpu_count": os.cpu_count(),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "goals_ms": {"160x90": 5.0, "640x360": 40.0},
        "results": results,
        "note": "measured on a shared 2-core machine under load: min over repeats of the median",
    }


if __name__ == "__main__":
    import json

    print(json.dumps(main(), indent=2))
