"""Closed-loop rollout speed: render + heatmap + centroid features + policy + dynamics per step.

Flies the embedded room with an untrained SV-Net (speed does not depend on the weights) and
the learned segmenter backend at the small profile's resolution, through the same
`fly_policy` code path DAgger and evaluation use, with one torch and one numba thread as in
a rollout worker. Reports steps/s and the share of each part.
"""

from __future__ import annotations

import time

import numpy as np


def main(width: int = 64, height: int = 36, episodes: int = 3, max_steps: int = 120) -> dict:
    import torch

    from singer.learn.rollout import fly_policy
    from singer.perception.backend import make_heatmap_backend
    from singer.perception.segmenter import build_segmenter
    from singer.policy.runtime import PolicyRuntime
    from singer.policy.svnet import SVNet, SVNetConfig
    from singer.sim import frames
    from singer.sim.camera import Camera
    from singer.sim.collision import DistanceField
    from singer.sim.dynamics import QuadParams
    from singer.sim.episode import Episode
    from singer.sim.render import SplatRenderer
    from singer.sim.room import build_room

    torch.set_num_threads(1)
    torch.manual_seed(0)
    scene = build_room(0)
    field = DistanceField.from_scene(scene)
    camera = Camera.scaled(width, height)
    renderer = SplatRenderer(scene, camera, threads=1)
    backend = make_heatmap_backend("learned", label_names=list(scene.label_names), segmenter=build_segmenter())
    runtime = PolicyRuntime(SVNet(SVNetConfig(image_size=(width, height))))
    target = scene.targets[0]
    start = frames.hover_state(np.mean(scene.start_regions["seen"], axis=0), 0.8)

    def episode():
        return Episode(scene, target, start, field=field, camera=camera, renderer=renderer, params=QuadParams(),
                       max_steps=max_steps, rng=np.random.default_rng(0))

    fly_policy(episode(), runtime, backend, target.query)  # warm-up: JIT, model first calls
    steps, seconds = 0, 0.0
    for _ in range(episodes):
        ep = episode()
        t0 = time.perf_counter()
        log = fly_policy(ep, runtime, backend, target.query)
        seconds += time.perf_counter() - t0
        steps += len(log.times)

    state = start.copy()
    rgb = np.zeros((height, width, 3), np.uint8)
    parts = {}
    n = 50
    t0 = time.perf_counter()
    for _ in range(n):
        frame = renderer.render_state(state)
    parts["render_ms"] = (time.perf_counter() - t0) / n * 1e3
    rgb = frame.rgb_uint8()
    t0 = time.perf_counter()
    for _ in range(n):
        heat = backend.heatmaps(rgb[None], None, target.query)
    parts["heatmap_ms"] = (time.perf_counter() - t0) / n * 1e3
    runtime.reset(state, 0.0)
    t0 = time.perf_counter()
    for k in range(n):
        runtime.act(rgb, state, np.zeros(3), 0.05 * k)
    parts["policy_ms"] = (time.perf_counter() - t0) / n * 1e3
    return {"resolution": [width, height], "steps": steps, "steps_per_s": steps / seconds,
            "ms_per_step": seconds / steps * 1e3, **parts, "heatmap_shape": list(heat.shape)}
