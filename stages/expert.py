"""expert: RRT* branches per target, their references, and the MPC expert flying each one.

Writes every step of every kept flight (training branches and unseen launches) to
trajectories.parquet, the unseen launches to launches.parquet, and poses plus camera frames
to expert.mcap for Foxglove. A branch the expert fails is dropped and counted.
"""

from __future__ import annotations

import json

import numpy as np

from stages.common import (chunks, derive_seed, load_expert, load_field, load_renderer, load_scene, rng_for,
                           world_paths, write_table)


def _plan_target(out_dir, paths, target_index, cfg, seed):
    from singer.expert.plan import goal_pose, plan_branches, plan_paths, unseen_launches

    scene = load_scene(paths["ply"], paths["meta"])
    field = load_field(paths["field"])
    target = scene.targets[target_index]
    band = tuple(float(v) for v in cfg["altitude_band_m"])
    # The planner's root must itself pass its validity check (clearance plus half an edge step).
    goal_clearance = max(float(target.r2), float(cfg["clearance_m"]) + float(cfg["edge_resolution_m"]) / 2)
    goal, yaw = goal_pose(target, field, altitude_band=band, clearance=goal_clearance,
                          rng=rng_for(seed, "goal", target.query),
                          target_points=scene.means[scene.labels == target.label_id])
    branches = plan_branches(
        field, goal, nbranches=int(cfg["nbranches"]), seed=derive_seed(seed, "rrt", target.query) % (2**31),
        altitude_band=band, clearance=float(cfg["clearance_m"]), edge_resolution=float(cfg["edge_resolution_m"]),
        merge_distance=float(cfg["merge_distance_m"]), max_iterations=int(cfg["rrt_iterations"]),
        start_region=scene.start_regions.get("seen"), avoid_region=scene.start_regions.get("unseen"))
    launches, launch_paths = [], []
    region = scene.start_regions.get("unseen")
    if region is not None:
        # Launch altitudes stay inside the planner's altitude band.
        region = np.array(region, dtype=np.float64)
        region[:, 2] = np.clip(region[:, 2], band[0], band[1])
    if region is not None and int(cfg["unseen_per_object"]) > 0:
        starts = unseen_launches(field, region, branches, int(cfg["unseen_per_object"]),
                                 rng=rng_for(seed, "unseen", target.query), clearance=float(cfg["clearance_m"]),
                                 goal_position=goal, seed=derive_seed(seed, "unseen-check", target.query) % (2**31),
                                 altitude_band=band)
        paths_found = plan_paths(field, starts, goal, seed=derive_seed(seed, "launch", target.query) % (2**31),
                                 clearance=float(cfg["clearance_m"]), altitude_band=band) if starts else []
        # A launch whose reference path cannot be found again is dropped (and so not flown).
        for start, path in zip(starts, paths_found):
            if path is not None:
                launches.append(np.asarray(start).tolist())
                launch_paths.append(np.asarray(path).tolist())
    (out_dir / "plan.json").write_text(json.dumps({
        "goal": np.asarray(goal).tolist(), "yaw": float(yaw),
        "branches": [np.asarray(b).tolist() for b in branches],
        "launches": launches, "launch_paths": launch_paths,
    }, sort_keys=True))


def fly_reference(job: dict) -> dict:
    """Fly one reference with the MPC at nominal mass/thrust; frames for the flight log."""
    from singer.expert.mpc import track
    from singer.expert.reference import Reference
    from singer.sim import frames
    from singer.sim.camera import Camera
    from singer.sim.dynamics import QuadParams

    paths = job["paths"]
    field = load_field(paths["field"])
    ref = Reference(t=np.asarray(job["ref_t"]), x=np.asarray(job["ref_x"]), u=np.asarray(job["ref_u"]))
    expert = load_expert(int(job["horizon"]), job["solver"])
    expert.reset()
    roll = track(ref, ref.x[0].copy(), QuadParams(), expert=expert, field=field, max_steps=len(ref))
    final = roll.states[-1]
    centroid = np.asarray(job["centroid"])
    cam = Camera.scaled(int(job["mcap_width"]), int(job["mcap_height"]))
    cam_pos, r_wc = frames.camera_pose(final)
    distance = float(np.linalg.norm(final[frames.POS] - centroid))
    success = (not roll.collided) and distance <= job["success_distance"] and cam.in_view(centroid, cam_pos, r_wc)
    images = []
    if job["log_frames"]:
        renderer = load_renderer(paths["ply"], paths["meta"], int(job["mcap_width"]), int(job["mcap_height"]))
        for k in range(0, len(roll.states), int(job["mcap_every"])):
            images.append((k, renderer.render_state(roll.states[k]).rgb_uint8()))
    return {"states": roll.states, "commands": roll.commands, "times": roll.times, "collided": bool(roll.collided),
            "failures": int(roll.solve_failures), "distance": distance, "success": bool(success), "images": images}


def run(ctx):
    from singer.expert.trajectory import reference_clearance, time_parameterize
    from singer.io.foxglove import FlightLog

    cfg = ctx.cfg.expert.to_dict()
    sim = ctx.cfg.sim
    cam = ctx.cfg.camera
    paths = world_paths(ctx)
    scene = load_scene(paths["ply"], paths["meta"])
    field = load_field(paths["field"])

    jobs = []
    launch_rows = {"launch_id": [], "target_id": [], "query": [], "start_m": [], "goal_m": [], "path_m": []}
    dropped_clearance = 0
    for ti, target in enumerate(scene.targets):
        plan_dir = ctx.substep("plan", {"target": target.query},
                               lambda out, ti=ti: _plan_target(out, paths, ti, cfg, ctx.seed))
        plan = json.loads((plan_dir / "plan.json").read_text())
        flights = [("train", k, b) for k, b in enumerate(plan["branches"])]
        flights += [("unseen", k, p) for k, p in enumerate(plan["launch_paths"])]
        for split, k, path in flights:
            ref = time_parameterize(np.asarray(path), target.centroid, speed=float(cfg["speed_mps"]),
                                    hover_s=float(cfg["hover_s"]))
            if reference_clearance(ref, field) < float(cfg["min_reference_clearance_m"]):
                dropped_clearance += 1
                continue
            flight_id = ti * 10_000 + (0 if split == "train" else 5_000) + k
            jobs.append({
                "paths": paths, "branch_id": flight_id, "target_id": ti, "query": target.query, "split": split,
                "ref_t": ref.t, "ref_x": ref.x, "ref_u": ref.u, "centroid": np.asarray(target.centroid),
                "horizon": int(cfg["mpc"]["horizon"]), "solver": cfg["mpc"]["solver"],
                "success_distance": float(sim.success_distance_m), "mcap_every": int(cfg["mcap_every"]),
                "mcap_width": int(cam.mcap_width), "mcap_height": int(cam.mcap_height),
                "log_frames": split == "train" and k < 2,
            })
            if split == "unseen":
                launch_rows["launch_id"].append(flight_id)
                launch_rows["target_id"].append(ti)
                launch_rows["query"].append(target.query)
                launch_rows["start_m"].append(list(map(float, path[0])))
                launch_rows["goal_m"].append(list(map(float, plan["goal"])))
                launch_rows["path_m"].append([float(v) for p in path for v in p])

    results = []
    for bi, batch in enumerate(chunks(jobs, int(cfg["batch"]))):
        ids = [j["branch_id"] for j in batch]
        step_dir = ctx.substep("fly", {"batch": bi, "ids": ids},
                               lambda out, batch=batch: _fly_batch(ctx, out, batch))
        results.extend(_load_batch(step_dir))

    rows = {k: [] for k in ("branch_id", "target_id", "query", "split", "step", "t_s")}
    arrays = {k: [] for k in ("state", "command", "ref_state", "ref_input")}
    kept = {"train": 0, "unseen": 0}
    failed = {"train": 0, "unseen": 0}
    mpc_failures = 0
    with FlightLog(ctx.output("mcap")) as log:
        for job, res in zip(jobs, results):
            mpc_failures += res["failures"]
            if not res["success"]:
                failed[job["split"]] += 1
                continue
            kept[job["split"]] += 1
            n = len(res["commands"])  # the final state has no command: rows are (state, command) pairs
            rows["branch_id"] += [job["branch_id"]] * n
            rows["target_id"] += [job["target_id"]] * n
            rows["query"] += [job["query"]] * n
            rows["split"] += [job["split"]] * n
            rows["step"] += list(range(n))
            rows["t_s"] += [float(t) for t in res["times"][:n]]
            arrays["state"].append(res["states"][:n])
            arrays["command"].append(res["commands"][:n])
            arrays["ref_state"].append(job["ref_x"][:n])
            arrays["ref_input"].append(job["ref_u"][:n])
            topic = f"/expert/{job['split']}/{job['branch_id']}"
            for k in range(n):
                log.pose(topic + "/pose", res["times"][k], res["states"][k][:3], res["states"][k][6:10])
            for k, rgb in res["images"]:
                log.image(topic + "/camera", res["times"][k], rgb)
    if kept["train"] == 0:
        raise RuntimeError("the expert succeeded on no training branch; check the scene and planner settings")
    columns = dict(rows)
    for name, parts in arrays.items():
        columns[name] = np.concatenate(parts).astype(np.float32)
    write_table(ctx.output("trajectories"), columns)
    launch_ok = {job["branch_id"] for job, res in zip(jobs, results) if job["split"] == "unseen" and res["success"]}
    keep = [i for i, lid in enumerate(launch_rows["launch_id"]) if lid in launch_ok]
    write_table(ctx.output("launches"), {k: [v[i] for i in keep] for k, v in launch_rows.items()})
    total = {s: kept[s] + failed[s] for s in kept}
    ctx.summary.update(
        branches_kept=kept["train"], branches_failed=failed["train"], launches_kept=kept["unseen"],
        launches_failed=failed["unseen"], dropped_for_reference_clearance=dropped_clearance,
        expert_success_rate=kept["train"] / max(1, total["train"]),
        expert_collisions=sum(1 for j, r in zip(jobs, results) if r["collided"]),
        mpc_solve_failures=mpc_failures, steps=len(rows["step"]))
    ctx.log.info("expert: %d/%d training branches and %d/%d launches flown successfully, %d steps",
                 kept["train"], total["train"], kept["unseen"], total["unseen"], len(rows["step"]))


def _fly_batch(ctx, out_dir, batch):
    results = ctx.map(fly_reference, batch, desc="expert flights")
    payload = {}
    for i, res in enumerate(results):
        for key in ("states", "commands", "times"):
            payload[f"{i}_{key}"] = np.asarray(res[key])
        for k, rgb in res["images"]:
            payload[f"{i}_img_{k}"] = rgb
    np.savez(out_dir / "arrays.npz", **payload)
    meta = [{k: res[k] for k in ("collided", "failures", "distance", "success")} | {"image_steps": [k for k, _ in res["images"]]}
            for res in results]
    (out_dir / "meta.json").write_text(json.dumps(meta, sort_keys=True))


def _load_batch(step_dir):
    meta = json.loads((step_dir / "meta.json").read_text())
    with np.load(step_dir / "arrays.npz", allow_pickle=False) as z:
        out = []
        for i, m in enumerate(meta):
            res = dict(m)
            for key in ("states", "commands", "times"):
                res[key] = z[f"{i}_{key}"]
            res["images"] = [(k, z[f"{i}_img_{k}"]) for k in m["image_steps"]]
            out.append(res)
    return out
