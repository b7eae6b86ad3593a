"""Benchmark: room build, distance-field build and clearance query throughput."""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np

from singer.sim.collision import DistanceField
from singer.sim.ply import read_scene, write_scene
from singer.sim.room import build_room


def _best_of(fn, repeats=3):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return min(times), result


def main() -> dict:
    room_s, room = _best_of(lambda: build_room(0))
    field_s, field = _best_of(lambda: DistanceField.from_scene(room))

    rng = np.random.default_rng(0)
    queries = rng.uniform(room.bounds[0], room.bounds[1], size=(200_000, 3))
    vector_s, _ = _best_of(lambda: field.clearance(queries))

    scalar_points = queries[:200_000].tolist()
    clearance_at = field.clearance_at
    clearance_at(*scalar_points[0])  # builds the scalar lookup table once

    def scalar_loop():
        for x, y, z in scalar_points:
            clearance_at(x, y, z)
    scalar_s, _ = _best_of(scalar_loop)

    segments = rng.uniform(room.bounds[0], room.bounds[1], size=(2000, 2, 3))
    segment_s, _ = _best_of(lambda: [field.segment_clear(a, b, 0.15) for a, b in segments])

    with tempfile.TemporaryDirectory() as tmp:
        ply = Path(tmp) / "room.ply"
        write_s, _ = _best_of(lambda: write_scene(room, ply))
        read_s, _ = _best_of(lambda: read_scene(ply))
        npz = Path(tmp) / "field.npz"
        save_s, _ = _best_of(lambda: field.save(npz))
        load_s, _ = _best_of(lambda: DistanceField.load(npz))
        npz_bytes = npz.stat().st_size

    return {
        "room_build_s": round(room_s, 4),
        "room_gaussians": room.num_gaussians,
        "distance_field_build_s": round(field_s, 4),
        "distance_field_shape": list(field.grid.shape),
        "distance_field_voxel_m": field.voxel,
        "clearance_vector_queries_per_s": round(len(queries) / vector_s),
        "clearance_at_calls_per_s": round(len(scalar_points) / scalar_s),
        "clearance_at_us_per_call": round(scalar_s / len(scalar_points) * 1e6, 3),
        "segment_clear_per_s": round(len(segments) / segment_s),
        "ply_write_s": round(write_s, 4),
        "ply_read_s": round(read_s, 4),
        "field_save_s": round(save_s, 4),
        "field_load_s": round(load_s, 4),
        "field_npz_bytes": npz_bytes,
    }


if __name__ == "__main__":
    print(json.dumps(main(), indent=2))
