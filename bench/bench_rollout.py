"""Closed-loop rollout speed: render + heatmap + centroid features + policy + dynamics per step.

Flies the embedded room with an untrained SV-Net (speed does not depend on the weights) and
the learned segmenter backend at the small profile's resolution, through
`fly_policy_batch`, the code path DAgger, failure collection and evaluation use: B drones in
lockstep from B different starts in the seen region. In one process the renderer and torch
both get `threads` threads (2 = both cores of this machine). Reports episode-steps/s at each
B, with ms per step for each part, and `two_workers`: two single-threaded worker processes
flying at once, the way the stages' pool runs them on 2 cores.

torch's thread count is set again after every render call. numba's OpenMP layer and torch
share the process's OpenMP thread count, and a parallel render can leave it at the
renderer's: before this was pinned, a row's torch ran on 2 threads or on 1 depending on what
the process had flown before. (The stages render on one thread, with numba's serial builds,
so their torch thread count is the one they set.)

Goal (issue 12, `GOALS`): >= 870 steps/s at the best B (`top_steps_per_s`: one process or two
workers), 10x the 87 steps/s of the one-episode loop.

`ceiling`: what the measured parts allow on this machine's cores. The rollout's own frames
are recorded at the best B and split into the renderer's phases (cull, project, bin,
composite; 1 thread, `bench_render.bench_phases`); the per-step time of everything else
comes from that same flight, flown with torch on one thread (so wall = core time). `steps_per_s_without_compositing` is the core count over the per-step core time
with compositing taken as free, `steps_per_s_without_rendering` with the whole renderer
free: upper bounds of what faster compositing alone, or any renderer, could reach.

`coarser_scenes`: the best-B row again (same thread counts) on the room built at half and a
quarter of its Gaussian density (`scene.density`): what a coarser level of detail for the 64x36 view would
buy. Its images differ from the default room's, so it is a what-if, not the goal's row.

`runtimes`: one flight worker (everything on one thread, as the stages' pool runs it) with each
`rollout.runtime` (torch eager, or both networks on ONNX Runtime), at every B, and ONNX
Runtime's speed-up per B.

Every row first flies one untimed batch of its size: the first batch of a new size grows the
renderer's scratch and makes oneDNN build primitives for the new shape.
"""

from __future__ import annotations

import time

import numpy as np

# Judged in docs/measurements.md (bench/measurements.py reads this literal).
GOALS = {
    "top_steps_per_s": (">=", 870.0, "closed-loop episode-steps/s, 64x36, best B of one process or two workers"),
}
BEFORE_STEPS_PER_S = 87.0  # the one-episode loop (fly_policy) before batching, same machine


def _world(width: int, height: int, threads: int, max_steps: int, seed: int = 0, density: float = 1.0,
           runtime: str = "torch"):
    """(fly(size, timings) -> steps): the room (built at `density`), an untrained SV-Net and
    the learned segmenter; torch gets as many threads as the renderer (`threads`) unless
    `fly` is told otherwise. `runtime` "onnx": both networks exported and run by ONNX Runtime
    on one thread (`rollout.runtime: onnx`, as a flight worker runs them)."""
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
    scene = build_room(0, density=density)
    field = DistanceField.from_scene(scene)
    camera = Camera.scaled(width, height)
    renderer = SplatRenderer(scene, camera, threads=threads)
    backend = make_heatmap_backend("learned", label_names=list(scene.label_names), segmenter=build_segmenter())
    model = SVNet(SVNetConfig(image_size=(width, height))).eval()
    if runtime == "onnx":
        from singer.policy.onnx_loop import OnnxPolicyNet, onnx_heatmap_backend

        model, backend = OnnxPolicyNet(model), onnx_heatmap_backend(backend, width, height)
    region = np.asarray(scene.start_regions["seen"], dtype=np.float64)
    rng = np.random.default_rng(seed)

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

    def fly(size: int, timings: dict | None = None, record: list | None = None, torch_threads: int | None = None) -> int:
        """Fly `size` drones; `record` (a list) receives the (B, 10) states of every render call.
        torch runs on `torch_threads` (default: the renderer's thread count), set again after
        every render call: numba's OpenMP layer and torch share the process's OpenMP thread
        count, and a parallel render can leave it at the renderer's."""
        episodes, queries = fleet(size)
        view = _PinnedTorchThreads(renderer, threads if torch_threads is None else torch_threads, record)
        logs = fly_policy_batch(episodes, model, backend, queries, renderer=view, timings=timings)
        return sum(len(log.times) for log in logs)

    fly.scene = scene
    return fly


class _PinnedTorchThreads:
    """The renderer, with torch's thread count set to `torch_threads` after every render call;
    `record` (a list, or None) keeps the states it was asked to render (the rollout's own frames)."""

    def __init__(self, renderer, torch_threads: int, record: list | None = None):
        import torch

        self._renderer = renderer
        self._torch = torch
        self._threads = int(torch_threads)
        self._record = record
        torch.set_num_threads(self._threads)

    def render_states(self, states, *args, **kwargs):
        if self._record is not None:
            self._record.append(np.array(states, dtype=np.float64))
        try:
            return self._renderer.render_states(states, *args, **kwargs)
        finally:
            self._torch.set_num_threads(self._threads)

    def __getattr__(self, name):
        return getattr(self._renderer, name)


def _ceiling(fly, size: int, max_frames: int = 400) -> dict:
    """Upper bounds on steps/s from the measured parts (see the module docstring)."""
    import os

    from bench.bench_render import bench_phases

    record: list = []
    parts: dict = {}
    steps = fly(size, parts, record, torch_threads=1)  # one thread each: wall time = core time
    other_ms = sum(v for k, v in parts.items() if k != "render") / steps * 1e3
    states = np.concatenate(record)
    states = states[:: max(1, len(states) // max_frames)][:max_frames]
    phases = bench_phases(fly.scene, states)
    ms = phases["ms_per_frame"]
    without_compositing = other_ms + ms["cull"] + ms["project"] + ms["bin"]
    cores = os.cpu_count() or 1
    return {"batch": size, "frames": len(states), "render_phases_ms_per_frame": ms,
            "render_counts": {k: v for k, v in phases.items() if k.startswith("mean_")},
            "other_core_ms_per_step": round(other_ms, 3),
            "other_core_ms_per_step_by_part": {k: round(v / steps * 1e3, 3) for k, v in parts.items() if k != "render"},
            "cores": cores,
            "core_ms_per_step_without_compositing": round(without_compositing, 3),
            "steps_per_s_without_compositing": round(cores * 1e3 / without_compositing, 1),
            "steps_per_s_without_rendering": round(cores * 1e3 / other_ms, 1)}


def _time_batches(fly, size: int, steps_per_run: int) -> dict:
    """Episode-steps/s of batches of `size` until `steps_per_run` steps, with ms per step per part,
    after one untimed batch of that size (scratch buffers grow and oneDNN builds its primitives
    for a new shape on the first one: at B = 64 one batch is about all of `steps_per_run`)."""
    fly(size)
    steps, seconds = 0, 0.0
    parts: dict = {}
    while steps < steps_per_run:
        t0 = time.perf_counter()
        steps += fly(size, parts)
        seconds += time.perf_counter() - t0
    return {"steps": steps, "steps_per_s": round(steps / seconds, 1), "ms_per_step": round(seconds / steps * 1e3, 3),
            **{f"{part}_ms_per_step": round(value / steps * 1e3, 3) for part, value in parts.items()}}


def _coarser_scenes(size: int, width: int, height: int, threads: int, max_steps: int, steps_per_run: int,
                    densities=(0.5, 0.25)) -> dict:
    """The best-B row again with the room built at lower Gaussian densities (fewer, larger
    splats; `scene.density`): what a coarser scene level for the policy's view would buy.
    Those images differ from the default room's, so this is a what-if, never the goal's row."""
    out = {}
    for density in densities:
        fly = _world(width, height, threads, max_steps, density=density)
        out[str(density)] = {"gaussians": int(fly.scene.means.shape[0]), **_time_batches(fly, size, steps_per_run)}
    return out


def _worker(size, width, height, max_steps, steps_per_run, seed, barrier, results):
    """One rollout worker as the stages run them: one thread for torch and the renderer."""
    fly = _world(width, height, 1, max_steps, seed)
    fly(4)  # warm-up: JIT cache loads, first calls
    barrier.wait()
    t0 = time.perf_counter()
    steps = 0
    while steps < steps_per_run:
        steps += fly(size)
    results.put((steps, time.perf_counter() - t0))


def _two_workers(size: int, width: int, height: int, max_steps: int, steps_per_run: int) -> dict:
    """Two worker processes flying batches of `size` at the same time (the stages' pool on 2
    cores): total episode-steps over the wall time until both are done."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # torch's and numba's thread pools do not survive a fork
    barrier, results = ctx.Barrier(3), ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(size, width, height, max_steps, steps_per_run, 1 + w, barrier, results))
             for w in range(2)]
    for p in procs:
        p.start()
    barrier.wait()
    t0 = time.perf_counter()
    done = [results.get() for _ in procs]
    wall = time.perf_counter() - t0
    for p in procs:
        p.join()
    steps = sum(s for s, _ in done)
    return {"steps": steps, "wall_s": round(wall, 2), "steps_per_s": round(steps / wall, 1)}


def _runtimes(width: int, height: int, max_steps: int, steps_per_run: int, batch_sizes) -> dict:
    """Steps/s of one flight worker (renderer, torch and ONNX Runtime on one thread each) with
    each `rollout.runtime`, at each B, and ONNX Runtime's speed-up over torch per B."""
    rows = {}
    for runtime in ("torch", "onnx"):
        fly = _world(width, height, 1, max_steps, runtime=runtime)
        fly(4)
        rows[runtime] = {str(size): _time_batches(fly, size, steps_per_run) for size in batch_sizes}
    speedup = {b: round(rows["onnx"][b]["steps_per_s"] / rows["torch"][b]["steps_per_s"], 2) for b in rows["torch"]}
    return {"threads": 1, **rows, "onnx_speedup": speedup}


def main(width: int = 64, height: int = 36, batch_sizes=(1, 8, 32, 64), steps_per_run: int = 3000,
         max_steps: int = 60, threads: int = 2, worker_batches=(8, 32)) -> dict:
    runtimes = _runtimes(width, height, max_steps, steps_per_run // 2, batch_sizes)
    fly = _world(width, height, threads, max_steps)
    fly(4)  # warm-up: JIT, first calls
    rows = {str(size): _time_batches(fly, size, steps_per_run) for size in batch_sizes}
    workers = {str(size): _two_workers(size, width, height, max_steps, steps_per_run // 2) for size in worker_batches}
    best = max(rows, key=lambda b: rows[b]["steps_per_s"])
    ceiling = _ceiling(fly, int(best))
    coarser = _coarser_scenes(int(best), width, height, threads, max_steps, steps_per_run)
    best_workers = max(workers, key=lambda b: workers[b]["steps_per_s"]) if workers else None
    top = max([rows[best]["steps_per_s"]] + [w["steps_per_s"] for w in workers.values()])
    return {"resolution": [width, height], "render_threads": threads, "torch_threads": threads, "batches": rows,
            "two_workers": workers, "best_batch": int(best), "best_steps_per_s": rows[best]["steps_per_s"],
            "best_two_workers_batch": int(best_workers) if best_workers else None,
            "best_two_workers_steps_per_s": workers[best_workers]["steps_per_s"] if best_workers else None,
            "b1_steps_per_s": rows.get("1", {}).get("steps_per_s"), "before_steps_per_s": BEFORE_STEPS_PER_S,
            "top_steps_per_s": top, "ceiling": ceiling,
            "gaussians": int(fly.scene.means.shape[0]), "coarser_scenes": coarser, "runtimes": runtimes}


if __name__ == "__main__":
    import json

    print(json.dumps(main(), indent=1))
