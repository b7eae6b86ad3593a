"""eval_flights and eval_iql@*: the paper's evaluation protocol for every policy variant, plus the
oracle-heatmap check (the `evaluate` stage merges their episodes into one table).

Regimes: `seen` (rollouts from training branches, `seen_per_object` per object), `unseen`
(the expert stage's new launches), `hard` (the failure stage's hard branches, same starts),
`hard_heldout` (fresh start perturbations of the hard branches, `hard_heldout_per_branch` each,
identities the selection never flew: Table 3 without the selection bias).
The best Table-1 policy is flown again with the privileged `similarity` heatmaps: the gap
to its learned-heatmap score is the share of failure that perception causes.

Beyond the paper, `dagger@verify` (declared arrival) flies the paper's seen and unseen
regimes, ending a flight when it declares arrival, and it and `dagger@centroid` fly the
verification regimes (`singer.learn.regimes`): `search` (target out of view at the start),
`distractor` (facing a look-alike) and `absent` (queries naming nothing in the room). Every
row records whether the policy declared, where it was, the path it flew, the expert's
(RRT*) path length from its start, and when the target was first in view.
"""

from __future__ import annotations

import functools
import json

import numpy as np

from dataclasses import replace

from singer.learn.jobs import job_for, references_by_branch
from singer.report.tables import TABLE1_POLICIES as TABLE1
from singer.report.tables import VERIFY_POLICY as VERIFY
from singer.report.tables import VERIFY_REGIMES
from stages.common import derive_seed, load_field, load_scene, rng_for, world_paths, write_table
from stages.flights import fly_many, job_base

def episode_jobs(base: dict, refs: dict, seen_per_object: int, launches: dict, hard: list, seed: int,
                 regimes=("seen", "unseen", "hard"), queries=None, heldout_per_branch: int = 0,
                 seen_branches: int | None = None, **fields) -> list:
    """`seen_branches`: the seen starts cycle over each target's first that many training
    branches (by id) instead of all of them, so runs trained on more branches of the same
    planner tree (nested branch sets) fly the very same seen starts."""
    jobs = []
    _job = functools.partial(_regime_job, **fields)
    if "seen" in regimes:
        by_target: dict[int, list[int]] = {}
        for b, (tid, _, _) in sorted(refs["train"].items()):
            by_target.setdefault(tid, []).append(b)
        for tid, branches in sorted(by_target.items()):
            branches = branches[: int(seen_branches)] if seen_branches else branches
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


def _regime_job(base, ref_entry, branch_id, regime, identity, **fields):
    return job_for(base, ref_entry, branch_id, identity, regime=regime, randomize_dynamics=False, **fields)


def verification_jobs(base: dict, refs: dict, entries: list[dict], seed: int, **fields) -> list:
    """Jobs of `verification_starts` entries: the entry's own start, unperturbed; the
    branch's reference only fills the record (nothing is labelled in evaluation)."""
    jobs = []
    for e in entries:
        tid, _, ref = refs[e["branch_id"]]
        jobs.append(_regime_job(base, (e["target_id"], e["query"], ref), e["branch_id"], e["regime"],
                                [seed, f"eval-{e['regime']}", e["query"], e["k"]], start=tuple(e["start"].tolist()),
                                perturb=False, extra={"shortest_path_m": e["shortest_path_m"]}, **fields))
    return jobs


def verification_starts(ctx, scene, field, camera, first_branch: dict, queries) -> list[dict]:
    """The verification regimes' starts: [{regime, target_id, query, branch_id, start, k}].
    `first_branch`: target id -> a training branch id (its reference fills the job record)."""
    from singer.learn.regimes import absent_queries, distractor_starts, free_starts, search_starts

    v = ctx.cfg.verify
    band = [float(x) for x in ctx.cfg.expert.altitude_band_m]
    clearance = float(ctx.cfg.expert.clearance_m)
    out = []
    for ti, target in enumerate(scene.targets):
        if ti not in first_branch or (queries is not None and target.query not in queries):
            continue
        for k, s in enumerate(search_starts(scene, field, camera, target, int(v.search_per_object),
                                            rng_for(ctx.seed, "eval-search", target.query), altitude_band=band,
                                            clearance=clearance)):
            out.append({"regime": "search", "target_id": ti, "query": target.query, "start": s, "k": k})
        for distractor in scene.distractors.get(target.query, [])[:1]:
            for k, s in enumerate(distractor_starts(scene, field, camera, target, distractor, int(v.distractor_per_object),
                                                    rng_for(ctx.seed, "eval-distractor", target.query),
                                                    altitude_band=band, clearance=clearance)):
                out.append({"regime": "distractor", "target_id": ti, "query": target.query, "start": s, "k": k})
    targets = sorted(first_branch)
    for qi, query in enumerate(absent_queries(scene)):
        for k, s in enumerate(free_starts(scene, field, int(v.absent_per_query), rng_for(ctx.seed, "eval-absent", query),
                                          altitude_band=band, clearance=clearance)):
            # The episode measures against some real object; only whether the policy declares counts.
            out.append({"regime": "absent", "target_id": targets[(qi + k) % len(targets)], "query": query,
                        "start": s, "k": k})
    for entry in out:
        entry["branch_id"] = first_branch[entry["target_id"]]
    return out


def expert_path_lengths(field, starts_by_target: dict, goals: dict, seed: int, band, clearance: float) -> dict:
    """(target id, start index) -> length (m) of the RRT* path the expert would fly from that
    start to the target's goal (SPL's shortest path); nan where no path is found."""
    from singer.expert.plan import plan_paths
    from singer.report.verification import path_length

    out = {}
    for ti, starts in sorted(starts_by_target.items()):
        positions = [np.clip(np.asarray(s)[:3], [-np.inf, -np.inf, band[0]], [np.inf, np.inf, band[1]]) for s in starts]
        paths = plan_paths(field, positions, goals[ti], seed=derive_seed(seed, "eval-spl", ti) % (2**31),
                           altitude_band=tuple(band), clearance=clearance)
        for k, path in enumerate(paths):
            out[(ti, k)] = float("nan") if path is None else path_length(path)
    return out


def _evaluation(ctx) -> dict:
    """What every evaluation stage shares: the training and unseen references, the unseen
    launches (`unseen_per_object` per object), the failure stage's hard branches and the
    regimes flown from them (none without them), the queries (`evaluate.queries`) and the
    learned backend's name."""
    import pyarrow.parquet as pq

    cfg = ctx.cfg.evaluate
    paths = world_paths(ctx)
    refs = {"train": references_by_branch(ctx.input("expert.trajectories"), "train"),
            "unseen": references_by_branch(ctx.input("expert.trajectories"), "unseen")}
    launches = {int(b) for b in pq.read_table(ctx.input("expert.launches")).column("launch_id").to_pylist()}
    launches &= set(refs["unseen"])
    per_target: dict[int, list[int]] = {}
    for b in sorted(launches):
        per_target.setdefault(refs["unseen"][b][0], []).append(b)
    launches = {b for bs in per_target.values() for b in bs[: int(cfg.unseen_per_object)]}
    # The hard regimes need the failure stage's branches (`engine.skip` may leave it out).
    hard = json.loads(ctx.input("failures.hard").read_text()) if ctx.has_input("failures.hard") else []
    queries = None
    if cfg.get("queries"):
        # Only these objects; an unknown query is bad input (exit 2), not an empty table.
        scene = load_scene(paths["ply"], paths["meta"])
        queries = {scene.target(str(q)).query for q in cfg.queries}
    return {"refs": refs, "launches": launches, "hard": hard, "queries": queries,
            "hard_regimes": ("hard", "hard_heldout") if hard else (), "learned": str(ctx.cfg.perception.eval_backend)}


EPISODE_COLUMNS = ("policy", "regime", "perception", "query", "episode", "branch_id", "outcome", "success",
                   "collision", "final_distance_m", "steps", "traj_pos_m", "declared", "declared_at_target",
                   "ever_at_target", "path_length_m", "shortest_path_m", "first_in_view_s")


class _Flights:
    """Rows of the episodes table, flown policy by policy through `fly_many`."""

    def __init__(self, ctx, ev: dict, *, seen_per_object: int = 0, seen_branches=None, mcap_episodes: int = 0,
                 arrival_rule=None):
        self.ctx, self.ev = ctx, ev
        self.seen_per_object, self.seen_branches = seen_per_object, seen_branches
        self.mcap_episodes, self.arrival_rule = mcap_episodes, arrival_rule
        self.rows = {k: [] for k in EPISODE_COLUMNS}
        self.logged = []
        self.kept_images = 0  # dagger@centroid flights so far that keep their frames for the MCAP log

    def _jobs(self, name, backend, regimes, verification=()):
        from singer.report.verification import path_length

        ctx, ev = self.ctx, self.ev
        base = job_base(ctx, backend, ctx.input(f"{name}.weights"), ctx.input(f"{name}.config"))
        fields = {"arrival_rule": self.arrival_rule} if name == VERIFY else {}
        jobs = episode_jobs(base, ev["refs"], self.seen_per_object, ev["launches"], ev["hard"], ctx.seed, regimes,
                            ev["queries"], int(ctx.cfg.evaluate.hard_heldout_per_branch), self.seen_branches, **fields)
        jobs = [replace(job, extra={"shortest_path_m": path_length(np.asarray(job.ref_x)[:, :3])}) for job in jobs]
        jobs += verification_jobs(base, ev["refs"]["train"], list(verification), ctx.seed, **fields)
        jobs = [replace(job, keep_images=self.kept_images + i < self.mcap_episodes and name == "dagger@centroid")
                for i, job in enumerate(jobs)]
        self.kept_images += sum(job.keep_images for job in jobs)
        return jobs

    def _record(self, name, backend, jobs, results):
        rows = self.rows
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
            rows["declared"].append(bool(res["declared"]))
            rows["declared_at_target"].append(bool(res["declared"]) and res["outcome"] == "success")
            rows["ever_at_target"].append(bool(res["ever_at_target"]))
            rows["path_length_m"].append(float(res["path_length_m"]))
            rows["shortest_path_m"].append(float(job.extra["shortest_path_m"]))
            rows["first_in_view_s"].append(float(res["first_in_view_s"]))
            if job.keep_images:
                self.logged.append((name, backend, job, res))

    def fly(self, flights, desc):
        """flights: [(name, backend, regimes, verification entries)]. Every policy's batches
        go to the pool at once (each policy batched on its own, so the same episodes as
        flying them one by one); rows in the order of `flights`."""
        job_lists = [self._jobs(*flight) for flight in flights]
        for (name, backend, _, _), jobs, results in zip(flights, job_lists, fly_many(
                self.ctx, job_lists, desc, int(self.ctx.cfg.rollout.eval_batch_size))):
            self._record(name, backend, jobs, results)

    def write(self, path) -> None:
        import pyarrow as pa

        out = dict(self.rows)
        out["final_distance_m"] = pa.array(out["final_distance_m"], pa.float32())
        out["traj_pos_m"] = pa.array(out["traj_pos_m"], pa.list_(pa.float32()))
        write_table(path, out)


def _present(ctx, names) -> list[str]:
    """The policies this run has (`engine.skip` may leave some out)."""
    return [n for n in names if ctx.has_input(f"{n}.weights")]


def fly_policies(ctx):
    """eval_flights: every policy but IQL's (Table 1 and the verify variant) in its regimes,
    the verification regimes, and the best Table-1 policy again on the oracle heatmaps."""
    from singer.io.foxglove import FlightLog

    cfg = ctx.cfg.evaluate
    ev = _evaluation(ctx)
    learned = ev["learned"]
    policies = _present(ctx, [*TABLE1, VERIFY])
    paths = world_paths(ctx)

    # The verification regimes' starts, and the expert's RRT* path length from each (SPL).
    scene = load_scene(paths["ply"], paths["meta"])
    field = load_field(paths["field"])
    from singer.sim.camera import Camera

    refs = ev["refs"]
    first_branch: dict[int, int] = {}
    for b, (tid, _, _) in sorted(refs["train"].items()):
        first_branch.setdefault(tid, b)
    # The verification regimes compare dagger@verify with dagger@centroid: flown when both are here.
    entries = verification_starts(ctx, scene, field, Camera.scaled(int(ctx.cfg.camera.width), int(ctx.cfg.camera.height)),
                                  first_branch, ev["queries"]) if VERIFY in policies else []
    goals = {tid: refs["train"][b][2].x[-1, :3] for tid, b in first_branch.items()}
    findable = [e for e in entries if e["regime"] != "absent"]
    by_target: dict[int, list] = {}
    for e in findable:
        by_target.setdefault(e["target_id"], []).append(e)
    lengths = expert_path_lengths(field, {t: [e["start"] for e in es] for t, es in by_target.items()}, goals, ctx.seed,
                                  [float(x) for x in ctx.cfg.expert.altitude_band_m], float(ctx.cfg.expert.clearance_m))
    for t, es in by_target.items():
        for k, e in enumerate(es):
            e["shortest_path_m"] = lengths[(t, k)]
    for e in entries:
        e.setdefault("shortest_path_m", float("nan"))
    v = ctx.cfg.verify
    flights_out = _Flights(ctx, ev, seen_per_object=int(cfg.seen_per_object), seen_branches=cfg.get("seen_branches"),
                           mcap_episodes=int(cfg.mcap_episodes), arrival_rule=(float(v.threshold), int(v.consecutive)))

    plan = [(name, learned, ("seen", "unseen", *ev["hard_regimes"]) if name == "dagger@centroid"
             else ("seen", "unseen")) for name in TABLE1 if name in policies]
    plan += [(VERIFY, learned, ("seen", "unseen"))] if VERIFY in policies else []
    flights = [(name, backend, regimes, ()) for name, backend, regimes in plan]
    if entries:
        # The verification regimes, on the same starts.
        flights += [(name, learned, (), entries) for name in ("dagger@centroid", VERIFY) if name in policies]
    if flights:
        flights_out.fly(flights, f"evaluate {', '.join(dict.fromkeys(f[0] for f in flights))} ({learned})")
    # The best Table-1 policy on seen flights, again with the oracle heatmaps.
    rows = flights_out.rows
    success = {}
    table1 = [n for n in TABLE1 if n in policies]
    for name in table1:
        mask = [p == name and r == "seen" for p, r in zip(rows["policy"], rows["regime"])]
        success[name] = float(np.mean([s for s, m in zip(rows["success"], mask) if m])) if any(mask) else 0.0
    best = max(table1, key=lambda n: (success[n], TABLE1.index(n))) if table1 else None
    oracle = str(cfg.oracle_backend)
    if best is not None and oracle != learned:
        flights_out.fly([(best, oracle, ("seen", "unseen"), ())], f"evaluate {best} ({oracle})")

    flights_out.write(ctx.output("episodes"))
    with FlightLog(ctx.output("mcap")) as log:
        for k, (name, backend, job, res) in enumerate(flights_out.logged):
            topic = f"/eval/{name}/{job.regime}/{k}"
            for j, t in enumerate(res["times"]):
                st = res["true_states"][j]
                log.pose(topic + "/pose", t, st[:3], st[6:10])
                log.image(topic + "/camera", t, res["rgb"][j])
                log.image(topic + "/heatmap", t, res["heatmap_turbo"][j])
                log.step_info(topic + "/info", t, res["executed_cmds"][j], bearing=res["centroid"][j][0],
                              elevation=res["centroid"][j][1], size=res["centroid"][j][2],
                              confidence=res["centroid"][j][3])
    ctx.summary.update(episodes=len(rows["policy"]), policies=policies, best_policy=best, seen_success=success,
                       verification_starts={r: sum(e["regime"] == r for e in entries) for r in VERIFY_REGIMES})


def fly_iql(ctx):
    """eval_iql@full / eval_iql@head: that IQL policy on the unseen launches and the hard
    regimes. A stage per policy, so an IQL ablation recomputes only the flights of the
    policy it changed, and the rest of the evaluation does not wait for IQL's training."""
    ev = _evaluation(ctx)
    name = f"iql@{ctx.variant}"
    flights_out = _Flights(ctx, ev)
    flights_out.fly([(name, ev["learned"], ("unseen", *ev["hard_regimes"]), ())], f"evaluate {name} ({ev['learned']})")
    flights_out.write(ctx.output("episodes"))
    ctx.summary.update(episodes=len(flights_out.rows["policy"]), policy=name)
