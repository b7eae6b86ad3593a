"""evaluate: the paper's protocol for every policy variant, plus the oracle-heatmap check.

Regimes: `seen` (rollouts from training branches, `seen_per_object` per object), `unseen`
(the expert stage's new launches), `hard` (the failure stage's hard branches, same starts),
`hard_heldout` (fresh start perturbations of the hard branches, `hard_heldout_per_branch` each,
identities the selection never flew: Table 3 without the selection bias).
The best Table-1 policy is flown again with the privileged `similarity` heatmaps: the gap
to its learned-heatmap score is the share of failure that perception causes.
"""

from __future__ import annotations

import json

import numpy as np

from dataclasses import replace

from singer.learn.jobs import job_for, references_by_branch
from stages.common import load_scene, world_paths, write_table
from stages.flights import fly, job_base

TABLE1 = ["bc@plain", "dagger@plain", "bc@centroid", "dagger@centroid"]
IQL = ["iql@full", "iql@head"]


def episode_jobs(base: dict, refs: dict, seen_per_object: int, launches: dict, hard: list, seed: int,
                 regimes=("seen", "unseen", "hard"), queries=None, heldout_per_branch: int = 0) -> list:
    jobs = []
    if "seen" in regimes:
        by_target: dict[int, list[int]] = {}
        for b, (tid, _, _) in sorted(refs["train"].items()):
            by_target.setdefault(tid, []).append(b)
        for tid, branches in sorted(by_target.items()):
            for k in range(seen_per_object):
                b = branches[k % len(branches)]
                jobs.append(_job(base, refs["train"][b], b, "seen", [seed, "eval-seen", b, k]))
    if "unseen" in regimes:
        for b in sorted(launches):
            jobs.append(_job(base, refs["unseen"][b], b, "unseen", [seed, "eval-unseen", b], perturb=False))
    if "hard" in regimes:
        for h in hard:
            b = int(h["branch_id"])
            jobs.append(_job(base, refs["train"][b], b, "hard", list(h["identity"])))
    if "hard_heldout" in regimes:
        # Fresh perturbations of the hard branches: same branches, identities no selection flew.
        for b in sorted({int(h["branch_id"]) for h in hard}):
            for k in range(int(heldout_per_branch)):
                jobs.append(_job(base, refs["train"][b], b, "hard_heldout", [seed, "eval-hard-heldout", b, k]))
    return [j for j in jobs if queries is None or j.query in queries]


def _job(base, ref_entry, branch_id, regime, identity, **fields):
    return job_for(base, ref_entry, branch_id, identity, regime=regime, randomize_dynamics=False, **fields)


def run(ctx):
    from singer.io.foxglove import FlightLog

    cfg = ctx.cfg.evaluate
    paths = world_paths(ctx)
    refs = {"train": references_by_branch(ctx.input("expert.trajectories"), "train"),
            "unseen": references_by_branch(ctx.input("expert.trajectories"), "unseen")}
    import pyarrow.parquet as pq

    launches = {int(b) for b in pq.read_table(ctx.input("expert.launches")).column("launch_id").to_pylist()}
    launches &= set(refs["unseen"])
    per_target: dict[int, list[int]] = {}
    for b in sorted(launches):
        per_target.setdefault(refs["unseen"][b][0], []).append(b)
    launches = {b for bs in per_target.values() for b in bs[: int(cfg.unseen_per_object)]}
    hard = json.loads(ctx.input("failures.hard").read_text())
    queries = None
    if cfg.get("queries"):
        # Only these objects; an unknown query is bad input (exit 2), not an empty table.
        scene = load_scene(paths["ply"], paths["meta"])
        queries = {scene.target(str(q)).query for q in cfg.queries}
    learned = str(ctx.cfg.perception.eval_backend)

    hard_regimes = ("hard", "hard_heldout")
    plan = [(name, learned, ("seen", "unseen", *hard_regimes) if name == "dagger@centroid" else ("seen", "unseen"))
            for name in TABLE1]
    plan += [(name, learned, ("unseen", *hard_regimes)) for name in IQL]
    rows = {k: [] for k in ("policy", "regime", "perception", "query", "episode", "branch_id", "outcome", "success",
                            "collision", "final_distance_m", "steps", "traj_pos_m")}
    logged = []

    def fly_policy(name, backend, regimes):
        base = job_base(ctx, backend, ctx.input(f"{name}.weights"), ctx.input(f"{name}.config"))
        jobs = episode_jobs(base, refs, int(cfg.seen_per_object), launches, hard, ctx.seed, regimes, queries,
                            int(cfg.hard_heldout_per_branch))
        jobs = [replace(job, keep_images=len(logged) + i < int(cfg.mcap_episodes) and name == "dagger@centroid")
                for i, job in enumerate(jobs)]
        results = fly(ctx, jobs, f"evaluate {name} ({backend})", int(ctx.cfg.rollout.eval_batch_size))
        for i, (job, res) in enumerate(zip(jobs, results)):
            rows["policy"].append(name)
            rows["regime"].append(job.regime)
            rows["perception"].append(backend)
            rows["query"].append(job.query)
            rows["episode"].append(i)
            rows["branch_id"].append(int(job.branch_id))
            rows["outcome"].append(res["outcome"])
            rows["success"].append(res["outcome"] == "success")
            rows["collision"].append(res["outcome"] == "collision")
            rows["final_distance_m"].append(float(res["final_distance"]))
            rows["steps"].append(len(res["times"]))
            rows["traj_pos_m"].append(np.asarray(res["true_states"])[:, :3].astype(np.float32).reshape(-1).tolist())
            if job.keep_images:
                logged.append((name, backend, job, res))
        return results

    for name, backend, regimes in plan:
        fly_policy(name, backend, regimes)
    # The best Table-1 policy on seen flights, again with the oracle heatmaps.
    success = {}
    for name in TABLE1:
        mask = [p == name and r == "seen" for p, r in zip(rows["policy"], rows["regime"])]
        success[name] = float(np.mean([s for s, m in zip(rows["success"], mask) if m])) if any(mask) else 0.0
    best = max(TABLE1, key=lambda n: (success[n], TABLE1.index(n)))
    oracle = str(cfg.oracle_backend)
    if oracle != learned:
        fly_policy(best, oracle, ("seen", "unseen"))

    import pyarrow as pa

    out = dict(rows)
    out["final_distance_m"] = pa.array(out["final_distance_m"], pa.float32())
    out["traj_pos_m"] = pa.array(out["traj_pos_m"], pa.list_(pa.float32()))
    write_table(ctx.output("episodes"), out)
    with FlightLog(ctx.output("mcap")) as log:
        for k, (name, backend, job, res) in enumerate(logged):
            topic = f"/eval/{name}/{job.regime}/{k}"
            for j, t in enumerate(res["times"]):
                st = res["true_states"][j]
                log.pose(topic + "/pose", t, st[:3], st[6:10])
                log.image(topic + "/camera", t, res["rgb"][j])
                log.image(topic + "/heatmap", t, res["heatmap_turbo"][j])
                log.step_info(topic + "/info", t, res["executed_cmds"][j], bearing=res["centroid"][j][0],
                              elevation=res["centroid"][j][1], size=res["centroid"][j][2],
                              confidence=res["centroid"][j][3])
    ctx.summary.update(episodes=len(rows["policy"]), best_policy=best, seen_success=success)
