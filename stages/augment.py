"""augment: `reps` perturbed rollouts per training branch, the MPC relabeling every state.

Each rollout starts from a perturbed branch start with randomized mass and thrust, the MPC
(nominal model) tracks the branch, and every visited state is rendered at the policy's
resolution and labeled with the expert's command. A rollout's randomness comes from
(seed, branch, rep) only, so the samples do not depend on the number of workers.
"""

from __future__ import annotations

import json

import numpy as np

from singer.learn.branches import perturbed_start, references_by_branch
from stages.common import SampleRows, chunks, load_expert, load_field, load_renderer, load_scene, rng_for, world_paths


def augment_rollout(job: dict) -> dict:
    from singer.expert.reference import Reference
    from singer.policy.arrival import arrival_labels
    from singer.policy.history import history_features
    from singer.sim.camera import Camera
    from singer.sim.dynamics import QuadParams
    from singer.sim.episode import Episode

    paths, cfg = job["paths"], job["cfg"]
    scene = load_scene(paths["ply"], paths["meta"])
    field = load_field(paths["field"])
    renderer = load_renderer(paths["ply"], paths["meta"], job["width"], job["height"])
    ref = Reference(t=np.asarray(job["ref_t"]), x=np.asarray(job["ref_x"]), u=np.asarray(job["ref_u"]))
    rng = rng_for(job["seed"], "augment", job["branch_id"], job["rep"])
    start = perturbed_start(ref.x[0], rng, cfg)
    mass_factor = 1.0 + rng.uniform(-cfg["mass_frac"], cfg["mass_frac"])
    thrust_factor = 1.0 + rng.uniform(-cfg["thrust_frac"], cfg["thrust_frac"])
    expert = load_expert(job["horizon"], job["solver"])
    expert.reset()
    # The expert knows the randomized mass and thrust (privileged), as the history net must learn them.
    plant = QuadParams(mass_factor=mass_factor, thrust_factor=thrust_factor)
    episode = Episode(scene, scene.targets[job["target_id"]], start, field=field, camera=Camera.scaled(job["width"], job["height"]),
                      renderer=renderer, params=plant,
                      max_steps=len(ref), rng=rng, success_distance=job["success_distance"],
                      collision_radius=job["collision_radius"])
    times, states, commands, images = [], [], [], []
    while True:
        obs = episode.observe()
        u = expert.command(obs.state, ref, obs.t, params=plant)
        times.append(obs.t)
        states.append(obs.state)
        commands.append(u)
        images.append(obs.frame.rgb_uint8())
        info = episode.step(u)
        if info.done:
            break
    times = np.asarray(times)
    states = np.asarray(states)
    commands = np.asarray(commands)
    log = episode.log()
    # Declared-arrival labels of the visited states (the dagger@verify policy learns them).
    arrival = arrival_labels(log.states[:len(times)], episode.centroid, log.in_view[:len(times)],
                             episode.success_distance, episode.settle_speed)
    # Previous command at step k is commands[k-1]: history_features reads it that way.
    history = np.stack([history_features(times, states, commands, k) for k in range(len(times))])
    return {"states": states.astype(np.float32), "commands": commands.astype(np.float32),
            "times": times, "history": history.astype(np.float32), "images": np.stack(images), "arrival": arrival,
            "mass_factor": mass_factor, "thrust_factor": thrust_factor, "outcome": episode.outcome,
            "collided": episode.outcome == "collision", "failures": int(expert.failures)}


def _augment_batch(ctx, out_dir, batch):
    results = ctx.map(augment_rollout, batch, desc="augment rollouts")
    payload, meta = {}, []
    for i, res in enumerate(results):
        for key in ("states", "commands", "times", "history", "images", "arrival"):
            payload[f"{i}_{key}"] = res[key]
        meta.append({k: res[k] for k in ("mass_factor", "thrust_factor", "outcome", "collided", "failures")})
    np.savez(out_dir / "arrays.npz", **payload)
    (out_dir / "meta.json").write_text(json.dumps(meta, sort_keys=True))


def run(ctx):
    cfg = ctx.cfg.augment.to_dict()
    mpc = ctx.cfg.expert.mpc
    sim = ctx.cfg.sim
    width, height = int(ctx.cfg.camera.width), int(ctx.cfg.camera.height)
    paths = world_paths(ctx)
    refs = references_by_branch(ctx.input("expert.trajectories"))
    jobs = [{"paths": paths, "cfg": cfg, "seed": ctx.seed, "branch_id": b, "rep": r, "target_id": tid,
             "query": q, "ref_t": ref.t, "ref_x": ref.x, "ref_u": ref.u, "width": width, "height": height,
             "horizon": int(mpc.horizon), "solver": str(mpc.solver),
             "success_distance": float(sim.success_distance_m), "collision_radius": float(sim.collision_radius_m)}
            for b, (tid, q, ref) in sorted(refs.items()) for r in range(int(cfg["reps"]))]

    rows = SampleRows()
    outcomes: dict[str, int] = {}
    failures = 0
    for bi, batch in enumerate(chunks(jobs, int(cfg["batch"]))):
        ident = {"batch": bi, "items": [[j["branch_id"], j["rep"]] for j in batch]}
        step_dir = ctx.substep("rollouts", ident, lambda out, batch=batch: _augment_batch(ctx, out, batch))
        meta = json.loads((step_dir / "meta.json").read_text())
        with np.load(step_dir / "arrays.npz", allow_pickle=False) as z:
            for i, (job, m) in enumerate(zip(batch, meta)):
                outcomes[m["outcome"]] = outcomes.get(m["outcome"], 0) + 1
                failures += m["failures"]
                rows.add_rollout(branch_id=job["branch_id"], rep=job["rep"], query=job["query"],
                                 target_id=job["target_id"], times=z[f"{i}_times"], states=z[f"{i}_states"],
                                 history=z[f"{i}_history"], expert_cmd=z[f"{i}_commands"],
                                 mass_factor=m["mass_factor"], thrust_factor=m["thrust_factor"],
                                 images=z[f"{i}_images"], arrival=z[f"{i}_arrival"])
    n = rows.write(ctx.output("samples"))
    ctx.summary.update(rollouts=len(jobs), samples=n, outcomes=outcomes, mpc_solve_failures=failures,
                       image_size=[width, height])
    ctx.log.info("augment: %d rollouts (%s), %d samples at %dx%d", len(jobs), outcomes, n, width, height)
