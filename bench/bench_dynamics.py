"""Quadrotor dynamics: control steps per second (one step = 5 RK4 sub-steps at 100 Hz).

`step` is the public call (validation, saturation, numba core); `core` the numba kernel
alone; `episode_step` one `Episode.step` including its collision and line-of-sight checks
in a small distance field (no rendering). Best of a few repeats, since the machine is shared.
"""

from __future__ import annotations

import time

import numpy as np

from singer.sim import dynamics, frames


def _rate(fn, calls: int, repeats: int = 5) -> tuple[float, float]:
    best = float("inf")
    cpu_best = float("inf")
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn(calls)
        best = min(best, time.perf_counter() - t0)
        cpu_best = min(cpu_best, time.process_time() - c0)
    return calls / best, calls / cpu_best


def _episode_rate(calls: int) -> tuple[float, float]:
    from singer.sim.camera import Camera
    from singer.sim.collision import DistanceField
    from singer.sim.episode import Episode
    from singer.sim.scene import Scene, Target

    bounds = np.array([[0.0, 0.0, 0.0], [8.0, 6.0, 3.0]])
    rng = np.random.default_rng(0)
    pts = rng.uniform(bounds[0], bounds[1], size=(2000, 3))
    pts = pts[np.linalg.norm(pts[:, :2] - [4.0, 3.0], axis=1) > 1.5]  # a free column in the middle
    centroid = np.array([4.0, 3.0, 1.5])
    n = pts.shape[0]
    scene = Scene(means=pts.astype(np.float32), log_scales=np.zeros((n, 3), np.float32),
                  quats=np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)),
                  opacity_logits=np.full(n, 4.0, np.float32), sh=np.zeros((n, 1, 3), np.float32),
                  labels=np.zeros(n, np.int32), label_names=["thing"], bounds=bounds,
                  targets=[Target("thing", 0, centroid, 1.5, 0.3)])
    field = DistanceField.from_points(pts, bounds, voxel=0.05)
    camera = Camera.scaled(160, 90)
    start = frames.hover_state([4.0, 3.0 - 1.2, 1.5], yaw=np.pi / 2)
    u = np.array([frames.HOVER_THRUST, 0.0, 0.0, 0.0])

    def run(k):
        ep = Episode(scene, scene.targets[0], start, field=field, camera=camera,
                     max_steps=k + 1, settle_steps=None)
        for _ in range(k):
            ep.step(u)

    return _rate(run, calls, repeats=3)


def main() -> dict:
    x = frames.hover_state([0.0, 0.0, 1.5])
    u = np.array([0.45, 0.3, -0.2, 0.5])
    dynamics.step(x, u)  # compile (or load the numba cache) outside the timing

    def public(k):
        s = x
        for _ in range(k):
            s = dynamics.step(s, u)

    k_a = dynamics.QuadParams().accel_per_thrust
    noise = np.zeros((5, 3))

    def core(k):
        s = x
        for _ in range(k):
            s = dynamics._rk4_hold(s, u, 0.01, 5, k_a, noise, True)

    rng = np.random.default_rng(0)

    def noisy(k):
        s = x
        for _ in range(k):
            s = dynamics.step(s, u, model_noise_std=0.1, rng=rng)

    step_wall, step_cpu = _rate(public, 50_000)
    core_wall, core_cpu = _rate(core, 50_000)
    noisy_wall, noisy_cpu = _rate(noisy, 20_000)
    ep_wall, ep_cpu = _episode_rate(2_000)
    return {
        "step_per_s": round(step_wall),
        "step_per_s_cpu": round(step_cpu),
        "core_per_s": round(core_wall),
        "core_per_s_cpu": round(core_cpu),
        "step_model_noise_per_s": round(noisy_wall),
        "episode_step_per_s": round(ep_wall),
        "episode_step_per_s_cpu": round(ep_cpu),
        "sim_substeps_per_control_step": frames.STEPS_PER_COMMAND,
        "note": "measured on a shared 2-core machine under load from other processes",
    }


if __name__ == "__main__":
    import json
    print(json.dumps(main(), indent=2))
