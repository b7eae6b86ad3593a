"""Why does centroid BC not brake? The demonstrations against BC's own flights near the goal.

Run from a project whose store holds a finished `make run` (any seed):

    .venv/bin/python docs/analysis/bc_braking.py [PROJECT_DIR] [OVERRIDE ...]

It reads the current run's artifacts (resolved like `singer show`): the augmented
demonstrations and their heatmaps, and flies bc@centroid from two fresh perturbations of every
validation branch with the MPC expert labelling every visited state (no expert control).
Printed: how close the demonstrations come to the target, and what BC and the expert command
in the last second before BC enters the 2 m goal radius.
"""
import collections
import sys

import numpy as np
import pyarrow.parquet as pq

from singer.learn.branches import references_by_branch
from singer.learn.data import read_branch_ids, split_branches
from singer.learn.jobs import PerceptionPaths, PolicyPaths, WorldPaths, fly_group, job_for
from singer.learn.world import load_scene
from singer.pipeline.targets import resolve

project = sys.argv[1] if len(sys.argv) > 1 and "=" not in sys.argv[1] else "."
overrides = [a for a in sys.argv[1:] if "=" in a]


def path(target: str) -> str:
    t = resolve(project, target, overrides)
    (_, out), = t.outputs()
    return str(t.store.object_path(out["hash"]))


ply, meta, field = path("scene.ply"), path("scene.meta"), path("scene.field")
seg_w, seg_c, emb = path("perception_train.weights"), path("perception_train.config"), path("perception_train.embeddings")
bc_w, bc_c = path("bc@centroid.weights"), path("bc@centroid.config")
traj, samples, heat = path("expert.trajectories"), path("augment.samples"), path("heatmaps.heatmaps")
scene = load_scene(ply, meta)
cent = {i: np.asarray(t.centroid) for i, t in enumerate(scene.targets)}
# 1. demonstrations
s = pq.read_table(samples, columns=["target_id", "state", "expert_cmd", "branch_id"]).to_pydict()
h = pq.read_table(heat, columns=["size", "confidence", "bearing", "elevation"]).to_pydict()
st = np.array(s["state"]); tid = np.array(s["target_id"]); cmd = np.array(s["expert_cmd"])
d = np.linalg.norm(st[:, :3] - np.stack([cent[t] for t in tid]), axis=1)
size = np.array(h["size"]); conf = np.array(h["confidence"])
speed = np.linalg.norm(st[:, 3:6], axis=1)
print("DEMOS: samples", len(d), "distance to centroid: min %.2f  p5 %.2f  median %.2f" % (d.min(), np.percentile(d, 5), np.median(d)))
for lo, hi in ((0, 1.0), (1.0, 1.5), (1.5, 2.0), (2.0, 3.0), (3.0, 9)):
    m = (d >= lo) & (d < hi)
    if m.any():
        print(f"  d in [{lo},{hi}): n={m.sum():5d} speed {speed[m].mean():.2f} m/s  centroid size {size[m].mean():.3f} (max {size[m].max():.3f})  conf {conf[m].mean():.2f}  thrust {cmd[m,0].mean():.3f}")
# 2. fly bc@centroid on held-out branches with expert labels
refs = references_by_branch(traj, "train")
ids = read_branch_ids([samples]); _, val = split_branches(ids, 0.15, 0)
base = {"world": WorldPaths(ply, meta, field), "perception": PerceptionPaths("learned", ply, meta, seg_w, seg_c, None, emb),
        "policy": PolicyPaths(bc_w, bc_c), "image_size": (64, 36),
        "sim": {"collision_radius_m": 0.15, "success_distance_m": 2.0, "sensor_noise_std": 0.0, "model_noise_std": 0.0, "max_time_s": 24.0},
        "augment": {"reps": 4, "pos_m": 0.4, "vel_mps": 0.4, "quat": 0.2, "mass_frac": 0.3, "thrust_frac": 0.3, "batch": 8},
        "mpc": {"horizon": 40, "solver": "sqpmethod"}}
jobs = [job_for(base, refs[int(b)], int(b), (0, "analysis", int(b), k), label=True, randomize_dynamics=False)
        for b in sorted(val) for k in range(2)]
print("\nBC@CENTROID on", len(jobs), "held-out starts (validation branches), expert labels every step")
res = fly_group(jobs)
rows = []
for job, r in zip(jobs, res):
    X = np.asarray(r["true_states"]); P = np.asarray(r["policy_cmds"]); E = np.asarray(r["expert_cmds"]); C = np.asarray(r["centroid"])
    dist = np.linalg.norm(X[:, :3] - cent[job.target_id], axis=1)
    near = np.flatnonzero(dist < 2.0)
    k = near[0] if len(near) else int(np.argmin(dist))
    w = slice(max(0, k - 20), k + 1)   # the last second before entering the goal radius
    after = slice(k, len(dist))
    rows.append(dict(outcome=r["outcome"], min_d=float(dist.min()), speed_at=float(np.linalg.norm(X[k, 3:6])),
                     thrust_p=P[w, 0].mean(), thrust_e=E[w, 0].mean(), wy_p=P[w, 2].mean(), wy_e=E[w, 2].mean(),
                     size_in=float(C[after, 2].max()) if len(near) else float("nan"), conf_in=float(C[after, 3].mean()) if len(near) else float("nan"),
                     err=float(np.abs(P[w] - E[w]).mean(axis=0)[0]), err_far=float(np.abs(P[:max(1, k - 20)] - E[:max(1, k - 20)]).mean(axis=0)[0])))
print("outcomes", collections.Counter(r["outcome"] for r in rows))
reached = [r for r in rows if not np.isnan(r["size_in"])]
print("reached the 2 m radius:", len(reached), "of", len(rows))
if reached:
    f = lambda k: np.mean([r[k] for r in reached])
    print("  speed when entering 2 m: %.2f m/s" % f("speed_at"))
    print("  last 1 s before: thrust policy %.3f vs expert %.3f; pitch rate wy policy %.3f vs expert %.3f rad/s" % (f("thrust_p"), f("thrust_e"), f("wy_p"), f("wy_e")))
    print("  |thrust error| last 1 s %.3f vs earlier %.3f" % (f("err"), f("err_far")))
    print("  inside 2 m: max centroid size %.3f (demos at <1.5 m: see above), mean confidence %.2f; min distance %.2f m" % (f("size_in"), f("conf_in"), f("min_d")))
