"""RRT* branch planning on the embedded room (`build_room(0)`): time per target at the
default iteration budget, the child-process overhead, branches/s, unseen launches, time
parameterization, and a budget sweep that shows what the default buys."""

from __future__ import annotations

import time

import numpy as np


def _mean_turn_deg(branches):
    turns = []
    for b in branches:
        d = np.diff(b, axis=0)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        if len(d) > 1:
            turns.append(np.degrees(np.arccos(np.clip(np.sum(d[1:] * d[:-1], axis=1), -1, 1))).mean())
    return float(np.mean(turns))


def main() -> dict:
    from singer.expert.plan import TREE_ITERATIONS, goal_pose, plan_branches, plan_paths, unseen_launches
    from singer.expert.trajectory import reference_clearance, time_parameterize
    from singer.sim.collision import DistanceField
    from singer.sim.room import build_room

    nbranches = 110
    started = time.perf_counter()
    scene = build_room(0)
    field = DistanceField.from_scene(scene)
    result = {"scene": "build_room(0)", "field_s": time.perf_counter() - started,
              "iterations": TREE_ITERATIONS, "nbranches": nbranches, "targets": {}}
    unseen = scene.start_regions["unseen"]
    for target in scene.targets:
        row = {}
        t0 = time.perf_counter()
        goal, _ = goal_pose(target, field, rng=0, target_points=scene.means[scene.labels == target.label_id])
        row["goal_pose_s"] = time.perf_counter() - t0
        stats = {}
        branches = plan_branches(field, goal, nbranches=nbranches, seed=0, avoid_region=unseen, stats=stats)
        row.update(tree_vertices=stats["vertices"], tree_leaves=stats["leaves"],
                   rrt_plan_s=stats["plan_s"], call_s=stats["wall_s"],
                   child_overhead_s=stats["child_s"] - stats["plan_s"],
                   branches_per_s=nbranches / stats["wall_s"], mean_turn_deg=_mean_turn_deg(branches))
        t0 = time.perf_counter()
        refs = [time_parameterize(b, target.centroid) for b in branches]
        row["time_parameterize_ms_per_branch"] = (time.perf_counter() - t0) / nbranches * 1e3
        clear = np.array([reference_clearance(r, field) for r in refs])
        row.update(reference_clearance_min=float(clear.min()), references_below_0_3=int((clear < 0.3).sum()),
                   reference_steps=int(sum(len(r) for r in refs)))
        t0 = time.perf_counter()
        launches = unseen_launches(field, unseen, branches, 11, rng=0, goal_position=goal, seed=0)
        row["unseen_launches_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        paths = plan_paths(field, np.array(launches), goal, seed=0)
        row["plan_paths_11_s"] = time.perf_counter() - t0
        row["unseen_paths_found"] = int(sum(p is not None for p in paths))
        result["targets"][target.query] = row

    target = scene.targets[0]
    goal, _ = goal_pose(target, field, rng=0, target_points=scene.means[scene.labels == target.label_id])
    sweep = {}
    for iterations in (2000, 8000, 16000):
        stats = {}
        branches = plan_branches(field, goal, nbranches=nbranches, seed=0, max_iterations=iterations, stats=stats)
        sweep[str(iterations)] = dict(rrt_plan_s=stats["plan_s"], call_s=stats["wall_s"], vertices=stats["vertices"],
                                      candidates=stats["candidates"], mean_turn_deg=_mean_turn_deg(branches))
    result["budget_sweep_" + target.query.replace(" ", "_")] = sweep
    rows = result["targets"].values()
    result["mean_call_s_per_target"] = float(np.mean([r["call_s"] for r in rows]))
    result["mean_child_overhead_s"] = float(np.mean([r["child_overhead_s"] for r in rows]))
    result["note"] = "measured on a shared, loaded 2-core machine; timings are noisy"
    return result


if __name__ == "__main__":
    import json

    print(json.dumps(main(), indent=2))
