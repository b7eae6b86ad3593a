"""The evaluation's flights, a stage per policy so that an ablation re-flies only the policies it
changed (the `evaluate` stage merges their episodes into one table):

- eval_bc@* and eval_dagger@* (`fly_policy`): one policy in the paper's regimes; dagger@centroid
  also in the hard regimes from the failure stage's branches, and its first flights keep their
  frames for the MCAP log. Beyond the paper, `dagger@verify` (declared arrival) ends a flight
  when it declares arrival.
- eval_verify (`fly_verification`): dagger@centroid and dagger@verify on the verification
  regimes' starts (search, distractor, absent).
- eval_oracle (`fly_oracle`): the best Table-1 policy again, with the privileged `similarity`
  heatmaps; the gap to its learned-heatmap score is the share of failure that perception causes.
- eval_iql@* (`fly_iql`): an IQL policy on the unseen launches and the hard regimes.

The regimes and the table's rows are `singer.learn.evaluation`'s. `fly_many` batches each policy
on its own, so a policy's episodes are the same bits whichever stage flies it.
"""

from __future__ import annotations

import json

from dataclasses import replace

from singer.learn.evaluation import (EpisodeTable, best_policy, episode_jobs, seen_success, verification_jobs,
                                     verification_starts, with_reference_lengths, with_shortest_paths)
from singer.learn.jobs import references_by_branch
from singer.report.tables import TABLE1_POLICIES as TABLE1
from singer.report.tables import VERIFY_POLICY as VERIFY
from singer.report.tables import VERIFY_REGIMES
from stages.common import load_field, load_scene, world_paths, write_table
from stages.flights import fly_many, job_base

# The paper's final policy: flown on the failure stage's hard branches (its own failures), its
# first flights keep their frames for the MCAP log, and dagger@verify is compared with it.
FINAL_POLICY = "dagger@centroid"


def _evaluation(ctx, *, hard_regimes: bool = False) -> dict:
    """What every evaluation stage shares: the training and unseen references, the unseen
    launches (`unseen_per_object` per object), the queries (`evaluate.queries`) and the
    learned backend's name; with `hard_regimes`, the failure stage's hard branches and the
    regimes flown from them (none without them: an optional input)."""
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
    hard = json.loads(ctx.input("failures.hard").read_text()) if hard_regimes and ctx.has_input("failures.hard") else []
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
                 arrival_rule=None, hard_heldout_per_branch: int = 0):
        self.ctx, self.ev = ctx, ev
        self.seen_per_object, self.seen_branches = seen_per_object, seen_branches
        self.mcap_episodes, self.arrival_rule = mcap_episodes, arrival_rule
        self.hard_heldout_per_branch = hard_heldout_per_branch
        self.seen_start = str(ctx.cfg.evaluate.seen_start) if seen_per_object else "perturbed"
        self.table = EpisodeTable()
        self.kept_images = 0  # flights so far that keep their frames for the MCAP log

    def _jobs(self, name, backend, regimes, verification=()):
        ctx, ev = self.ctx, self.ev
        base = job_base(ctx, backend, ctx.input(f"{name}.weights"), ctx.input(f"{name}.config"))
        fields = {"arrival_rule": self.arrival_rule} if name == VERIFY else {}
        jobs = with_reference_lengths(episode_jobs(
            base, ev["refs"], self.seen_per_object, ev["launches"], ev["hard"], ctx.seed, regimes, ev["queries"],
            self.hard_heldout_per_branch, self.seen_branches, self.seen_start, **fields))
        jobs += verification_jobs(base, ev["refs"]["train"], list(verification), ctx.seed, **fields)
        jobs = [replace(job, keep_images=self.kept_images + i < self.mcap_episodes) for i, job in enumerate(jobs)]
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

    def write_log(self, path) -> None:
        """The kept flights' poses, camera and heatmap frames and commands, for Foxglove."""
        from singer.io.foxglove import FlightLog

        with FlightLog(path) as log:
            for k, (name, backend, job, res) in enumerate(self.table.logged):
                topic = f"/eval/{name}/{job.regime}/{k}"
                for j, t in enumerate(res["times"]):
                    st = res["true_states"][j]
                    log.pose(topic + "/pose", t, st[:3], st[6:10])
                    log.image(topic + "/camera", t, res["rgb"][j])
                    log.image(topic + "/heatmap", t, res["heatmap_turbo"][j])
                    log.step_info(topic + "/info", t, res["executed_cmds"][j], bearing=res["centroid"][j][0],
                                  elevation=res["centroid"][j][1], size=res["centroid"][j][2],
                                  confidence=res["centroid"][j][3])


def _seen_flights(ctx, ev, **options) -> _Flights:
    cfg = ctx.cfg.evaluate
    return _Flights(ctx, ev, seen_per_object=int(cfg.seen_per_object), seen_branches=cfg.get("seen_branches"), **options)


def fly_policy(ctx):
    """eval_bc@* / eval_dagger@*: that policy in the seen and unseen regimes (dagger@centroid
    also in the hard regimes when the failure stage ran)."""
    name = f"{ctx.stage.removeprefix('eval_')}@{ctx.variant}"
    ev = _evaluation(ctx, hard_regimes=name == FINAL_POLICY)
    regimes = ("seen", "unseen")
    options = {}
    if name == FINAL_POLICY:
        regimes += ev["hard_regimes"]
        options = {"hard_heldout_per_branch": int(ctx.cfg.evaluate.hard_heldout_per_branch)}
    if name == VERIFY:
        options = {"arrival_rule": (float(ctx.cfg.verify.threshold), int(ctx.cfg.verify.consecutive))}
    logged = ctx.has_output("mcap")  # the variant that declares the flight log keeps its first flights' frames
    if logged:
        options["mcap_episodes"] = int(ctx.cfg.evaluate.mcap_episodes)
    flights_out = _seen_flights(ctx, ev, **options)
    flights_out.fly([(name, ev["learned"], regimes, ())], f"evaluate {name} ({ev['learned']})")
    flights_out.write(ctx.output("episodes"))
    if logged:
        flights_out.write_log(ctx.output("mcap"))
    ctx.summary.update(episodes=len(flights_out.table), policy=name,
                       seen_success=flights_out.table.seen_success([name])[name])


def fly_verification(ctx):
    """eval_verify: dagger@centroid and dagger@verify on the same starts in the verification
    regimes, each start with the expert's RRT* path length from it (for SPL)."""
    from singer.sim.camera import Camera

    ev = _evaluation(ctx)
    paths = world_paths(ctx)
    scene = load_scene(paths["ply"], paths["meta"])
    field = load_field(paths["field"])
    refs = ev["refs"]
    first_branch: dict[int, int] = {}
    for b, (tid, _, _) in sorted(refs["train"].items()):
        first_branch.setdefault(tid, b)
    band, clearance = [float(x) for x in ctx.cfg.expert.altitude_band_m], float(ctx.cfg.expert.clearance_m)
    v = ctx.cfg.verify
    camera = Camera.scaled(int(ctx.cfg.camera.width), int(ctx.cfg.camera.height))
    entries = verification_starts(scene, field, camera, first_branch, ev["queries"], seed=ctx.seed,
                                  search_per_object=int(v.search_per_object),
                                  distractor_per_object=int(v.distractor_per_object),
                                  absent_per_query=int(v.absent_per_query), altitude_band=band, clearance=clearance)
    entries = with_shortest_paths(entries, field, first_branch, refs["train"], ctx.seed, band, clearance)
    flights_out = _Flights(ctx, ev, arrival_rule=(float(v.threshold), int(v.consecutive)))
    if entries:
        flights_out.fly([(name, ev["learned"], (), entries) for name in (FINAL_POLICY, VERIFY)],
                        f"evaluate {FINAL_POLICY}, {VERIFY} ({ev['learned']}, verification regimes)")
    flights_out.write(ctx.output("episodes"))
    ctx.summary.update(episodes=len(flights_out.table),
                       verification_starts={r: sum(e["regime"] == r for e in entries) for r in VERIFY_REGIMES})


def fly_oracle(ctx):
    """eval_oracle: the best Table-1 policy (seen success over its eval stage's flights) in the
    seen and unseen regimes again, with `evaluate.oracle_backend`'s heatmaps (no flights when
    that is the learned backend, or no Table-1 policy is in the run)."""
    import pyarrow.parquet as pq

    ev = _evaluation(ctx)
    learned, oracle = ev["learned"], str(ctx.cfg.evaluate.oracle_backend)
    policy, regime, success = [], [], []
    table1 = [n for n in TABLE1 if ctx.has_input(f"eval_{n}.episodes")]
    for name in table1:
        flown = pq.read_table(ctx.input(f"eval_{name}.episodes"), columns=["policy", "regime", "success"])
        policy += flown.column("policy").to_pylist()
        regime += flown.column("regime").to_pylist()
        success += flown.column("success").to_pylist()
    rates = seen_success(policy, regime, success, table1)
    best = best_policy(rates, table1)
    flights_out = _seen_flights(ctx, ev)
    if best is not None and oracle != learned:
        flights_out.fly([(best, oracle, ("seen", "unseen"), ())], f"evaluate {best} ({oracle})")
    flights_out.write(ctx.output("episodes"))
    ctx.summary.update(episodes=len(flights_out.table), best_policy=best, seen_success=rates)


def fly_iql(ctx):
    """eval_iql@full / eval_iql@head: that IQL policy on the unseen launches and the hard
    regimes. A stage per policy, so an IQL ablation recomputes only the flights of the
    policy it changed, and the rest of the evaluation does not wait for IQL's training."""
    ev = _evaluation(ctx, hard_regimes=True)
    name = f"iql@{ctx.variant}"
    flights_out = _Flights(ctx, ev, hard_heldout_per_branch=int(ctx.cfg.evaluate.hard_heldout_per_branch))
    flights_out.fly([(name, ev["learned"], ("unseen", *ev["hard_regimes"]), ())], f"evaluate {name} ({ev['learned']})")
    flights_out.write(ctx.output("episodes"))
    ctx.summary.update(episodes=len(flights_out.table), policy=name)
