"""eval_flights and eval_iql@*: the paper's evaluation protocol for every policy variant, plus the
oracle-heatmap check (the `evaluate` stage merges their episodes into one table).

The regimes and the table's rows are `singer.learn.evaluation`'s. The best Table-1 policy is
flown again with the privileged `similarity` heatmaps: the gap to its learned-heatmap score is
the share of failure that perception causes. Beyond the paper, `dagger@verify` (declared
arrival) flies the paper's seen and unseen regimes, ending a flight when it declares arrival,
and it and `dagger@centroid` fly the verification regimes (search, distractor, absent).
"""

from __future__ import annotations

import json

from dataclasses import replace

from singer.learn.evaluation import (EpisodeTable, episode_jobs, verification_jobs, verification_starts,
                                     with_reference_lengths, with_shortest_paths)
from singer.learn.jobs import references_by_branch
from singer.report.tables import TABLE1_POLICIES as TABLE1
from singer.report.tables import VERIFY_POLICY as VERIFY
from singer.report.tables import VERIFY_REGIMES
from stages.common import load_field, load_scene, world_paths, write_table
from stages.flights import fly_many, job_base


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


class _Flights:
    """The episodes table, flown policy by policy through `fly_many`."""

    def __init__(self, ctx, ev: dict, *, seen_per_object: int = 0, seen_branches=None, mcap_episodes: int = 0,
                 arrival_rule=None):
        self.ctx, self.ev = ctx, ev
        self.seen_per_object, self.seen_branches = seen_per_object, seen_branches
        self.mcap_episodes, self.arrival_rule = mcap_episodes, arrival_rule
        self.table = EpisodeTable()
        self.kept_images = 0  # dagger@centroid flights so far that keep their frames for the MCAP log

    def _jobs(self, name, backend, regimes, verification=()):
        ctx, ev = self.ctx, self.ev
        base = job_base(ctx, backend, ctx.input(f"{name}.weights"), ctx.input(f"{name}.config"))
        fields = {"arrival_rule": self.arrival_rule} if name == VERIFY else {}
        jobs = with_reference_lengths(episode_jobs(
            base, ev["refs"], self.seen_per_object, ev["launches"], ev["hard"], ctx.seed, regimes, ev["queries"],
            int(ctx.cfg.evaluate.hard_heldout_per_branch), self.seen_branches, **fields))
        jobs += verification_jobs(base, ev["refs"]["train"], list(verification), ctx.seed, **fields)
        jobs = [replace(job, keep_images=self.kept_images + i < self.mcap_episodes and name == "dagger@centroid")
                for i, job in enumerate(jobs)]
        self.kept_images += sum(job.keep_images for job in jobs)
        return jobs

    def fly(self, flights, desc):
        """flights: [(name, backend, regimes, verification entries)]. Every policy's batches
        go to the pool at once (each policy batched on its own, so the same episodes as
        flying them one by one); rows in the order of `flights`."""
        job_lists = [self._jobs(*flight) for flight in flights]
        for (name, backend, _, _), jobs, results in zip(flights, job_lists, fly_many(
                self.ctx, job_lists, desc, int(self.ctx.cfg.rollout.eval_batch_size))):
            self.table.add(name, backend, jobs, results)

    def write(self, path) -> None:
        write_table(path, self.table.columns())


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
    band, clearance = [float(x) for x in ctx.cfg.expert.altitude_band_m], float(ctx.cfg.expert.clearance_m)
    v = ctx.cfg.verify
    entries = []
    if VERIFY in policies:  # the verification regimes compare dagger@verify with dagger@centroid
        camera = Camera.scaled(int(ctx.cfg.camera.width), int(ctx.cfg.camera.height))
        entries = verification_starts(scene, field, camera, first_branch, ev["queries"], seed=ctx.seed,
                                      search_per_object=int(v.search_per_object),
                                      distractor_per_object=int(v.distractor_per_object),
                                      absent_per_query=int(v.absent_per_query), altitude_band=band, clearance=clearance)
    entries = with_shortest_paths(entries, field, first_branch, refs["train"], ctx.seed, band, clearance)
    flights_out = _Flights(ctx, ev, seen_per_object=int(cfg.seen_per_object), seen_branches=cfg.get("seen_branches"),
                           mcap_episodes=int(cfg.mcap_episodes), arrival_rule=(float(v.threshold), int(v.consecutive)))

    flights = [(name, learned, ("seen", "unseen", *ev["hard_regimes"]) if name == "dagger@centroid"
                else ("seen", "unseen"), ()) for name in TABLE1 if name in policies]
    flights += [(VERIFY, learned, ("seen", "unseen"), ())] if VERIFY in policies else []
    if entries:
        # The verification regimes, on the same starts.
        flights += [(name, learned, (), entries) for name in ("dagger@centroid", VERIFY) if name in policies]
    if flights:
        flights_out.fly(flights, f"evaluate {', '.join(dict.fromkeys(f[0] for f in flights))} ({learned})")
    # The best Table-1 policy on seen flights, again with the oracle heatmaps.
    table1 = [n for n in TABLE1 if n in policies]
    success = flights_out.table.seen_success(table1)
    best = max(table1, key=lambda n: (success[n], TABLE1.index(n))) if table1 else None
    oracle = str(cfg.oracle_backend)
    if best is not None and oracle != learned:
        flights_out.fly([(best, oracle, ("seen", "unseen"), ())], f"evaluate {best} ({oracle})")

    flights_out.write(ctx.output("episodes"))
    with FlightLog(ctx.output("mcap")) as log:
        for k, (name, backend, job, res) in enumerate(flights_out.table.logged):
            topic = f"/eval/{name}/{job.regime}/{k}"
            for j, t in enumerate(res["times"]):
                st = res["true_states"][j]
                log.pose(topic + "/pose", t, st[:3], st[6:10])
                log.image(topic + "/camera", t, res["rgb"][j])
                log.image(topic + "/heatmap", t, res["heatmap_turbo"][j])
                log.step_info(topic + "/info", t, res["executed_cmds"][j], bearing=res["centroid"][j][0],
                              elevation=res["centroid"][j][1], size=res["centroid"][j][2],
                              confidence=res["centroid"][j][3])
    ctx.summary.update(episodes=len(flights_out.table), policies=policies, best_policy=best, seen_success=success,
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
    ctx.summary.update(episodes=len(flights_out.table), policy=name)
