"""Closed-loop rollout speed: render + heatmap + centroid features + policy + dynamics per step.

Flies the embedded room with an untrained SV-Net (speed does not depend on the weights) and
the learned segmenter backend at the small profile's resolution, through
`fly_policy_batch`, the code path DAgger, failure collection and evaluation use: B drones in
lockstep from B different starts in the seen region. One torch thread, as in a rollout
worker; the renderer gets `threads` numba threads (2 = both cores of this machine when the
batch runs in one process). Reports episode-steps/s at each B, with seconds per part.

Goal (issue 12): >= 870 steps/s at the best B, 10x the 87 steps/s of the one-episode loop.
"""

from __future__ import annotations

import time

import numpy as np

GOAL_STEPS_PER_S = 870.0
BEFORE_STEPS_PER_S = 87.0  # the one-episode loop (fly_policy) before batching, same machine


def main(width: int = 64, height: int = 36, batch_sizes=(1, 8, 32, 64), steps_per_run: int = 1500,
         max_steps: int = 60, threads: int = 2) -> dict:
    import torch

    from singer.learn.rollout import fly_policy_batch
    from singer.perception.backend import make_heatmap_backend
    from singer.perception.segmenter import build_segmenter
    from singer.policy.svnet import SVNet, SVNetConfig
    from singer.sim import frames
    from singer.sim.camera import Camera
    from singer.sim.collision import DistanceField
    from singer.sim.episode import Episode
    from singer.sim.render import SplatRenderer
    from singer.sim.room import build_room

    torch.set_num_threads(1)
    torch.manual_seed(0)
    scene = build_room(0)
    field = DistanceField.from_scene(scene)
    camera = Camera.scaled(width, height)
    renderer = SplatRenderer(scene, camera, threads=threads)
    backend = make_heatmap_backend("learned", label_names=list(scene.label_names), segmenter=build_segmenter())
    model = SVNet(SVNetConfig(image_size=(width, height))).eval()
    region = np.asarray(scene.start_regions["seen"], dtype=np.float64)
    rng = np.random.default_rng(0)

    def fleet(size: int):
        episodes, queries = [], []
        for k in range(size):
            target = scene.targets[k % len(scene.targets)]
            position = rng.uniform(region[0], region[1])
            offset = np.asarray(target.centroid) - position
            yaw = float(np.arctan2(offset[1], offset[0]))
            episodes.append(Episode(scene, target, frames.hover_state(position, yaw), field=field, camera=camera,
                                    max_steps=max_steps, rng=np.random.default_rng(k)))
            queries.append(target.query)
        return episodes, queries

    episodes, queries = fleet(4)
    fly_policy_batch(episodes, model, backend, queries, renderer=renderer)  # warm-up: JIT, first calls
    rows = {}
    for size in batch_sizes:
        steps, seconds = 0, 0.0
        parts: dict = {}
        while steps < steps_per_run:
            episodes, queries = fleet(size)
            t0 = time.perf_counter()
            logs = fly_policy_batch(episodes, model, backend, queries, renderer=renderer, timings=parts)
            seconds += time.perf_counter() - t0
            steps += sum(len(log.times) for log in logs)
        rows[str(size)] = {
            "steps": steps, "steps_per_s": round(steps / seconds, 1), "ms_per_step": round(seconds / steps * 1e3, 3),
            **{f"{part}_ms_per_step": round(value / steps * 1e3, 3) for part, value in parts.items()},
        }
    best = max(rows, key=lambda b: rows[b]["steps_per_s"])
    return {"resolution": [width, height], "render_threads": threads, "torch_threads": 1, "batches": rows,
            "best_batch": int(best), "best_steps_per_s": rows[best]["steps_per_s"],
            "b1_steps_per_s": rows.get("1", {}).get("steps_per_s"), "before_steps_per_s": BEFORE_STEPS_PER_S,
            "goal_steps_per_s": GOAL_STEPS_PER_S, "meets_goal": rows[best]["steps_per_s"] >= GOAL_STEPS_PER_S}


if __name__ == "__main__":
    import json

    print(json.dumps(main(), indent=1))
