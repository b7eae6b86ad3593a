"""Policy rollouts as `ctx.map` jobs, shared by dagger, failures and evaluate.

A job is a plain dict (paths, numbers, a reference) so it pickles to any worker; the worker
loads the scene, renderer, heatmap backend and policy once per process through the caches.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from stages.augment import perturbed_start
from stages.common import load_expert, load_field, load_heatmap_backend, load_renderer, load_scene, rng_for


@functools.lru_cache(maxsize=8)
def load_policy_runtime(weights: str, config: str):
    from singer.policy.io import load_policy
    from singer.policy.runtime import PolicyRuntime

    return PolicyRuntime(load_policy(Path(weights), Path(config)))


def start_state(job: dict) -> tuple[np.ndarray, float, float]:
    """The episode's start state and plant mass/thrust factors, from the job's identity."""
    x0 = np.asarray(job["ref_x"])[0]
    rng = rng_for(*job["identity"])
    if not job.get("perturb", True):
        return np.array(x0, dtype=np.float64), 1.0, 1.0
    start = perturbed_start(x0, rng, job["augment"])
    if job.get("randomize_dynamics", True):
        a = job["augment"]
        return start, 1.0 + rng.uniform(-a["mass_frac"], a["mass_frac"]), 1.0 + rng.uniform(-a["thrust_frac"], a["thrust_frac"])
    return start, 1.0, 1.0


def policy_episode(job: dict) -> dict:
    """One episode on one torch thread, whichever process runs it: float reductions then
    split the same way inline, in a process pool and on Ray, so results match bit for bit."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _policy_episode(job)
    finally:
        torch.set_num_threads(previous)


def _policy_episode(job: dict) -> dict:
    from singer.expert.reference import Reference
    from singer.learn.rollout import fly_policy
    from singer.sim.camera import Camera
    from singer.sim.dynamics import QuadParams
    from singer.sim.episode import Episode

    paths, sim = job["paths"], job["sim"]
    scene = load_scene(paths["ply"], paths["meta"])
    field = load_field(paths["field"])
    width, height = job["image_size"]
    renderer = load_renderer(paths["ply"], paths["meta"], width, height)
    backend = load_heatmap_backend(**job["perception"])
    runtime = load_policy_runtime(job["policy"]["weights"], job["policy"]["config"])
    ref = Reference(t=np.asarray(job["ref_t"]), x=np.asarray(job["ref_x"]), u=np.asarray(job["ref_u"]))
    start, mass_factor, thrust_factor = start_state(job)
    rng = rng_for(*job["identity"], "noise")
    max_steps = int(min(sim["max_time_s"] * 20, max(len(ref) * 1.5, len(ref) + 40)))
    plant = QuadParams(mass_factor=mass_factor, thrust_factor=thrust_factor)
    episode = Episode(scene, scene.targets[job["target_id"]], start, field=field, camera=Camera.scaled(width, height),
                      renderer=renderer, params=plant,
                      max_steps=max_steps, rng=rng, sensor_noise_std=float(sim["sensor_noise_std"]),
                      model_noise_std=float(sim["model_noise_std"]), success_distance=float(sim["success_distance_m"]),
                      collision_radius=float(sim["collision_radius_m"]))
    expert = None
    executes = None
    if job.get("label"):
        expert = load_expert(int(job["mpc"]["horizon"]), str(job["mpc"]["solver"]))
        beta = float(job.get("beta", 0.0))
        if beta > 0:
            from singer.learn.dagger import expert_executes

            seed, rnd, ep = job["beta_identity"]
            executes = lambda step: expert_executes(beta, seed, rnd, ep, step)  # noqa: E731
    log = fly_policy(episode, runtime, backend, job["query"], expert=expert, reference=ref, expert_params=plant,
                     expert_executes=executes, keep_images=bool(job.get("keep_images")),
                     keep_features=bool(job.get("keep_features")))
    out = log.arrays()
    out.update(outcome=log.outcome, final_distance=log.final_distance, mass_factor=mass_factor,
               thrust_factor=thrust_factor)
    return out


def job_base(ctx, paths: dict, perception: dict, image_size, policy: dict) -> dict:
    """The fields every policy job shares."""
    return {"paths": paths, "perception": perception, "image_size": list(image_size), "policy": policy,
            "sim": ctx.cfg.sim.to_dict(), "augment": ctx.cfg.augment.to_dict(), "mpc": ctx.cfg.expert.mpc.to_dict()}
