"""search: demonstrations of the search convention (beyond the paper; dagger@verify learns them).

Per object, `verify.demos_per_object` starts in the seen start region with the target out of
view (`singer.learn.regimes.search_starts`). The expert flies each under the search
convention (`singer.expert.search`): hold and turn until the target is confirmed, then RRT*
from there to the object's goal, tracked by the MPC. Every commanded state is rendered at
the policy's resolution and labelled with the expert's command and the arrival label; its
heatmap comes from the training backend, as the heatmaps stage computes augment's. A demo
that collides or never arrives is dropped and counted.

With `verify.absent_demos_per_query` > 0 it also flies, per query of the scene's
`absent_queries`, that many obstacle-free starts under the same convention with nothing to
find (`singer.expert.absent`): `verify.absent_demo_turns` full turns in place, arrival label 0.
They join the samples and heatmaps (branch ids target * 10000 + 9000 + k), not searches.parquet.

Outputs: samples and heatmaps (the augment / heatmaps schemas, so BC streams them beside
augment's), and searches.parquet: each kept demo's start and goal reference, which
dagger@verify's search rollouts start from and relabel against.
"""

from __future__ import annotations

import json

import numpy as np

from singer.learn.branches import references_by_branch
from stages.common import (HeatmapRows, SampleRows, chunks, derive_seed, heatmap_rows, load_expert, load_field,
                           load_heatmap_backend, load_renderer, load_scene, perception_paths, rng_for, world_paths,
                           write_table)

SEARCH_ID_OFFSET = 8_000  # branch ids: target * 10000 + 8000 + k (training 0.., unseen 5000..)
ABSENT_ID_OFFSET = 9_000  # absent-query demos: target * 10000 + 9000 + k (the target they are filed under)
FIRST_SAMPLE_ID = 500_000_000  # sample ids stay unique beside augment's (0..) and DAgger rounds' (r * 1e9..)


def search_demo(job: dict) -> dict:
    if job.get("kind") == "absent":
        return absent_demo(job)
    from singer.expert.search import SearchingExpert, SearchRule, fly_searching_expert, rrt_planner
    from singer.policy.arrival import arrival_labels
    from singer.policy.history import history_features
    from singer.sim.episode import Episode

    paths = job["paths"]
    scene = load_scene(paths["ply"], paths["meta"])
    field = load_field(paths["field"])
    renderer = load_renderer(paths["ply"], paths["meta"], job["width"], job["height"])
    target = scene.targets[job["target_id"]]
    band = tuple(job["altitude_band"])
    plan = rrt_planner(field, np.asarray(job["goal"]), target.centroid, seed=job["plan_seed"], altitude_band=band,
                       clearance=job["clearance"], speed=job["speed"], hover_s=job["hover_s"])
    expert = SearchingExpert(load_expert(job["horizon"], job["solver"]), SearchRule(**job["rule"]), plan=plan)
    episode = Episode(scene, target, np.asarray(job["start"]), field=field, camera=renderer.camera, renderer=renderer,
                      max_steps=job["max_steps"], success_distance=job["success_distance"],
                      collision_radius=job["collision_radius"])
    from singer.expert.plan import PlanningError

    try:
        flight = fly_searching_expert(episode, expert)
    except PlanningError as err:
        return {"outcome": "no_path", "error": str(err)}
    n = len(flight.commands)
    states = flight.states[:n]
    history = np.stack([history_features(flight.times[:n], states, flight.commands, k) for k in range(n)]) if n else \
        np.zeros((0, 75))
    ref = expert.goal_reference
    return {"outcome": flight.outcome, "states": states.astype(np.float32), "commands": flight.commands.astype(np.float32),
            "times": flight.times[:n], "history": history.astype(np.float32), "images": np.stack(flight.images[:n]),
            "arrival": arrival_labels(states, episode.centroid, flight.in_view[:n], episode.success_distance,
                                      episode.settle_speed),
            "searching": flight.searching, "confirmed_at": flight.confirmed_at,
            "ref_t": ref.t, "ref_x": ref.x, "ref_u": ref.u, "failures": int(expert.mpc.failures)}


def absent_demo(job: dict) -> dict:
    """Hold and turn for the whole flight: the query names nothing, so nothing is confirmed."""
    from singer.expert.absent import absent_search_steps, fly_absent_search
    from singer.expert.search import SearchRule
    from singer.policy.history import history_features
    from singer.sim.episode import Episode

    paths = job["paths"]
    scene = load_scene(paths["ply"], paths["meta"])
    field = load_field(paths["field"])
    renderer = load_renderer(paths["ply"], paths["meta"], job["width"], job["height"])
    rule = SearchRule(**job["rule"])
    # The episode measures against a real object it never looks for; no settle or sight ending.
    episode = Episode(scene, scene.targets[job["target_id"]], np.asarray(job["start"]), field=field,
                      camera=renderer.camera, renderer=renderer, max_steps=absent_search_steps(rule, job["turns"]),
                      success_distance=job["success_distance"], collision_radius=job["collision_radius"],
                      settle_steps=None)
    mpc = load_expert(job["horizon"], job["solver"])
    flight = fly_absent_search(episode, mpc, rule)
    n = len(flight.commands)
    states = flight.states[:n]
    history = np.stack([history_features(flight.times[:n], states, flight.commands, k) for k in range(n)])
    return {"outcome": "collision" if flight.outcome == "collision" else "searched", "states": states.astype(np.float32),
            "commands": flight.commands.astype(np.float32), "times": flight.times[:n],
            "history": history.astype(np.float32), "images": np.stack(flight.images[:n]),
            "arrival": np.zeros(n, dtype=bool), "searching": flight.searching, "confirmed_at": None,
            "failures": int(mpc.failures)}


def _demo_batch(ctx, out_dir, batch):
    results = ctx.map(search_demo, batch, desc="search demonstrations")
    payload, meta = {}, []
    for i, res in enumerate(results):
        absent = batch[i].get("kind") == "absent"
        kept = res["outcome"] == ("searched" if absent else "success")
        if kept:
            keys = ("states", "commands", "times", "history", "images", "arrival", "searching")
            for key in keys + (() if absent else ("ref_t", "ref_x", "ref_u")):
                payload[f"{i}_{key}"] = np.asarray(res[key])
        meta.append({"outcome": res["outcome"], "kept": kept, "confirmed_at": res.get("confirmed_at"),
                     "failures": res.get("failures", 0)})
    np.savez(out_dir / "arrays.npz", **payload)
    (out_dir / "meta.json").write_text(json.dumps(meta, sort_keys=True))


def run(ctx):
    import torch

    from singer.learn.regimes import absent_queries, free_starts, search_starts

    torch.set_num_threads(1)  # the heatmaps' float reductions split as in the heatmaps stage
    cfg = ctx.cfg.verify
    expert = ctx.cfg.expert
    sim = ctx.cfg.sim
    width, height = int(ctx.cfg.camera.width), int(ctx.cfg.camera.height)
    paths = world_paths(ctx)
    scene = load_scene(paths["ply"], paths["meta"])
    field = load_field(paths["field"])
    renderer = load_renderer(paths["ply"], paths["meta"], width, height)
    band = [float(v) for v in expert.altitude_band_m]
    goals = {}
    for _, (tid, _, ref) in sorted(references_by_branch(ctx.input("expert.trajectories")).items()):
        goals.setdefault(tid, ref.x[-1, :3].tolist())  # every branch of a target ends at its goal
    rule = {"yaw_rate": float(cfg.search.yaw_rate_rps), "direction": int(cfg.search.direction),
            "confirm_frames": int(cfg.search.confirm_frames)}
    jobs = []
    for ti, target in enumerate(scene.targets):
        if ti not in goals:
            continue
        starts = search_starts(scene, field, renderer.camera, target, int(cfg.demos_per_object),
                               rng_for(ctx.seed, "search-starts", target.query), altitude_band=band,
                               clearance=float(expert.clearance_m))
        for k, start in enumerate(starts):
            jobs.append({"paths": paths, "target_id": ti, "query": target.query, "branch_id": ti * 10_000 + SEARCH_ID_OFFSET + k,
                         "start": start.tolist(), "goal": goals[ti], "rule": rule, "altitude_band": band,
                         "plan_seed": derive_seed(ctx.seed, "search-plan", target.query, k) % (2**31),
                         "clearance": float(expert.clearance_m), "speed": float(expert.speed_mps),
                         "hover_s": float(expert.hover_s), "horizon": int(expert.mpc.horizon),
                         "solver": str(expert.mpc.solver), "width": width, "height": height,
                         "max_steps": int(float(sim.max_time_s) * 20), "success_distance": float(sim.success_distance_m),
                         "collision_radius": float(sim.collision_radius_m)})

    # Absent-query demos (none by default): filed under the targets in turn, as evaluate's absent flights are.
    absent_per_query = int(cfg.absent_demos_per_query)
    filed = sorted(goals)
    for qi, query in enumerate(absent_queries(scene) if absent_per_query > 0 else []):
        for k, start in enumerate(free_starts(scene, field, absent_per_query, rng_for(ctx.seed, "search-absent", query),
                                              altitude_band=band, clearance=float(expert.clearance_m))):
            ti = filed[(qi + k) % len(filed)]
            jobs.append({"kind": "absent", "paths": paths, "target_id": ti, "query": query,
                         "branch_id": ti * 10_000 + ABSENT_ID_OFFSET + qi * absent_per_query + k,
                         "start": start.tolist(), "rule": rule, "turns": float(cfg.absent_demo_turns),
                         "horizon": int(expert.mpc.horizon), "solver": str(expert.mpc.solver), "width": width,
                         "height": height, "success_distance": float(sim.success_distance_m),
                         "collision_radius": float(sim.collision_radius_m)})

    samples = SampleRows(FIRST_SAMPLE_ID)
    searches = {k: [] for k in ("branch_id", "target_id", "query", "start_state", "confirmed_at_s", "ref_t_s",
                                "ref_state", "ref_input")}
    outcomes: dict[str, int] = {}
    queries, search_steps, absent_kept = [], 0, 0
    for bi, batch in enumerate(chunks(jobs, int(expert.batch))):
        step_dir = ctx.substep("demos", {"batch": bi, "ids": [j["branch_id"] for j in batch]},
                               lambda out, batch=batch: _demo_batch(ctx, out, batch))
        meta = json.loads((step_dir / "meta.json").read_text())
        with np.load(step_dir / "arrays.npz", allow_pickle=False) as z:
            for i, (job, m) in enumerate(zip(batch, meta)):
                outcomes[m["outcome"]] = outcomes.get(m["outcome"], 0) + 1
                if not m["kept"]:
                    continue
                times = z[f"{i}_times"]
                samples.add_rollout(branch_id=job["branch_id"], rep=0, query=job["query"], target_id=job["target_id"],
                                    times=times, states=z[f"{i}_states"], history=z[f"{i}_history"],
                                    expert_cmd=z[f"{i}_commands"], mass_factor=1.0, thrust_factor=1.0,
                                    images=z[f"{i}_images"], arrival=z[f"{i}_arrival"])
                queries += [job["query"]] * len(times)
                search_steps += int(z[f"{i}_searching"].sum())
                if job.get("kind") == "absent":
                    absent_kept += 1
                    continue
                searches["branch_id"].append(job["branch_id"])
                searches["target_id"].append(job["target_id"])
                searches["query"].append(job["query"])
                searches["start_state"].append(job["start"])
                searches["confirmed_at_s"].append(float(m["confirmed_at"]))
                searches["ref_t_s"].append(z[f"{i}_ref_t"].tolist())
                searches["ref_state"].append(z[f"{i}_ref_x"].reshape(-1).tolist())
                searches["ref_input"].append(z[f"{i}_ref_u"].reshape(-1).tolist())
    if not searches["branch_id"]:
        raise RuntimeError(f"the search expert succeeded on none of {len(jobs)} starts ({outcomes}); "
                           "check verify.search and the scene's seen start region")
    n = samples.write(ctx.output("samples"))
    write_table(ctx.output("searches"), searches)

    # Heatmaps with the training backend, as the heatmaps stage computes augment's.
    pp = perception_paths(ctx, str(ctx.cfg.perception.backend))
    backend = load_heatmap_backend(**pp)
    rgb = np.stack([np.frombuffer(b, np.uint8) for b in samples.columns["rgb"]]).reshape(-1, height, width, 3)
    states = np.concatenate(samples.arrays["state"]).astype(np.float64)
    heat = HeatmapRows()
    for lo in range(0, n, 256):
        raw, colored, feats = heatmap_rows(backend, renderer, rgb[lo:lo + 256], states[lo:lo + 256], queries[lo:lo + 256])
        heat.add(samples.columns["sample_id"][lo:lo + 256], raw, colored, feats)
    heat.write(ctx.output("heatmaps"))
    arrival = np.concatenate(samples.arrival)
    ctx.summary.update(demos=len(jobs), kept=len(searches["branch_id"]), absent_kept=absent_kept, outcomes=outcomes, samples=n,
                       search_steps=search_steps, arrival_share=float(arrival.mean()) if n else 0.0,
                       mean_confirmation_s=float(np.mean(searches["confirmed_at_s"])))
    ctx.log.info("search: %d of %d demonstrations kept (%d of them absent-query searches; %s), %d samples, "
                 "%d of them searching", len(searches["branch_id"]) + absent_kept, len(jobs), absent_kept, outcomes, n,
                 search_steps)
