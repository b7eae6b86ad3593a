"""dagger: rounds of policy rollouts, expert relabeling, aggregation and head retraining.

Round 0 is the BC policy. Each round r >= 1 is a cached sub-step: roll the round r-1 policy
out from perturbed training-branch starts, label every visited state with the MPC expert,
render and compute heatmaps through the same perception code path, aggregate with all
earlier data, retrain the command head (vision and history frozen), and measure success and
collision on fixed held-out validation rollouts. The output is the best round (rollback).

The vision encoder is frozen in every round, so a sample's vision features are computed once:
the BC data's in a sub-step of their own, each round's new samples in that round's sub-step
(fixed batches over the sample's own table, so they are a pure function of weights and data),
and every retrain preloads them instead of decoding and encoding all images again.

The verify variant (a policy with an arrival output) also aggregates the search stage's
demonstrations, flies `verify.search_rollouts_per_round` extra rollouts per round (and as
many validation flights) from search starts, labels every visited state with the search
convention, learns the arrival label, and ends its flights when the policy declares arrival.
"""

from __future__ import annotations

import json
import shutil

import numpy as np

from singer.learn.data import training_streams
from singer.learn.jobs import references_by_branch, rollout_jobs, search_rollout_jobs
from stages.common import HeatmapRows, SampleRows, load_scene, world_paths, write_table
from stages.flights import fly, job_base


def outcome_rates(results: list[dict], protocol) -> tuple[float, float]:
    """Success and collision rates of validation flights judged by `protocol`."""
    from singer.learn.protocols import judge_flight

    judged = [judge_flight(r, protocol) for r in results]
    n = max(1, len(judged))
    return sum(j.success for j in judged) / n, sum(j.collision for j in judged) / n


def write_round_data(out_dir, results: list[dict], jobs: list[dict], first_id: int, keep=None) -> int:
    """The round's relabeled states as samples + heatmaps tables (the augment/heatmaps schema);
    `keep(job, result)`: which states keep their label (bool per state; None: all)."""
    samples, heatmaps = SampleRows(first_id), HeatmapRows()
    for job, res in zip(jobs, results):
        mask = None if keep is None else keep(job, res)
        pick = (lambda a: a) if mask is None else (lambda a: np.asarray(a)[mask])
        ids = samples.add_rollout(branch_id=job.branch_id, rep=-1 - job.identity[3],  # negative: DAgger
                                  query=job.query, target_id=job.target_id, times=pick(res["times"]),
                                  states=pick(res["states"]), history=pick(res["history"]),
                                  expert_cmd=pick(res["expert_cmds"]), mass_factor=res["mass_factor"],
                                  thrust_factor=res["thrust_factor"], images=pick(res["rgb"]),
                                  arrival=pick(res["arrival_label"]))
        if mask is not None and len(ids):  # the kept states' own control steps, not 0, 1, ...
            samples.columns["step"][-len(ids):] = [int(i) for i in np.flatnonzero(mask)]
        heatmaps.add(ids, pick(res["heatmap"]), pick(res["heatmap_turbo"]), pick(res["centroid"]))
    samples.write(out_dir / "samples.parquet")
    heatmaps.write(out_dir / "heatmaps.parquet")
    return samples.next_id - first_id


def run(ctx):
    import torch

    from singer.learn.bc import FrozenVisionCache, resolve_precision, vision_features
    from singer.learn.dagger import (beta_schedule, choose_best_round, read_vision_features, retrain_command_head,
                                     write_vision_features)
    from singer.learn.evaluation import seen_subset_jobs
    from singer.learn.protocols import BUILTIN, protocol_named
    from singer.learn.data import ParquetSampleStream, read_branch_ids, split_branches
    from singer.policy.io import load_policy, save_policy

    torch.set_num_threads(int(ctx.cfg.torch_threads))
    cfg = ctx.cfg.dagger
    image_size = (int(ctx.cfg.camera.width), int(ctx.cfg.camera.height))
    perception = str(ctx.cfg.perception.eval_backend)
    refs = references_by_branch(ctx.input("expert.trajectories"))
    base_samples = [ctx.input("augment.samples")]
    base_heatmaps = [ctx.input("heatmaps.heatmaps")]
    policy = {"weights": str(ctx.input(f"bc@{ctx.variant}.weights")), "config": str(ctx.input(f"bc@{ctx.variant}.config"))}
    verify = bool(ctx.cfg.policy.arrival)
    rules, searches, search_count, arrival_weight = {}, {}, 0, {}
    if verify:
        from singer.learn.branches import search_references

        v = ctx.cfg.verify
        rules = {"search_rule": (float(v.search.yaw_rate_rps), int(v.search.direction), int(v.search.confirm_frames)),
                 "arrival_rule": (float(v.threshold), int(v.consecutive))}
        searches = search_references(ctx.input("search.searches"))
        search_count = int(v.search_rollouts_per_round)
        arrival_weight = {"arrival_weight": float(v.arrival_weight)}
        base_samples.append(ctx.input("search.samples"))
        base_heatmaps.append(ctx.input("search.heatmaps"))

    def round_jobs(base, count, tag, round_index, label, **fields):
        jobs = rollout_jobs(base, refs, count, tag, ctx.seed, round_index, label=label, **rules, **fields)
        if search_count:
            jobs += search_rollout_jobs(base, searches, search_count, f"{tag}-search", ctx.seed, round_index,
                                        label=label, **rules, **fields)
        return jobs

    protocol = protocol_named(str(cfg.protocol))
    judged_by_trace = protocol != BUILTIN["paper_text"]  # a flight's own outcome is paper_text's

    def validation_jobs(base):
        if str(cfg.validation) == "test_subset":
            # The reference code's choice: the evaluation's own seen starts (a subset of the test).
            e = ctx.cfg.evaluate
            return seen_subset_jobs(base, refs, int(cfg.val_rollouts), ctx.seed, e.seen_branches, str(e.seen_start),
                                    **rules)
        return round_jobs(base, int(cfg.val_rollouts), "dagger-val", 0, label=False, trace=judged_by_trace)

    def validate(policy_paths, round_index):
        base = job_base(ctx, perception, policy_paths["weights"], policy_paths["config"])
        return outcome_rates(fly(ctx, validation_jobs(base), f"round {round_index} validation"), protocol)

    keep = None
    if str(cfg.annotate) != "all":
        from singer.learn.dagger import annotation_mask

        scene = load_scene(*(world_paths(ctx)[k] for k in ("ply", "meta")))
        entry = BUILTIN["reference"].radius_plus_m  # goal entry as the reference code's success radius

        def keep(job, res):
            target = scene.targets[job.target_id]
            return annotation_mask(res["times"], res["true_states"], job.ref_t, job.ref_x, target.centroid,
                                   float(target.r1) + entry, rule=str(cfg.annotate),
                                   min_deviation_m=float(cfg.annotate_deviation_m),
                                   min_deviation_deg=float(cfg.annotate_deviation_deg),
                                   near_goal_m=float(cfg.annotate_near_goal_m))

    precision = resolve_precision(str(cfg.precision))

    def features_into(out_path, model, samples, heatmaps):
        # Vision is frozen in every round (only the command head retrains), so each sample's
        # features are computed once, in fixed batches over its own table, and stored.
        stream = ParquetSampleStream(samples, heatmaps, image_kind=model.config.image_kind, image_size=image_size,
                                     batch_size=64, shuffle=False)
        write_vision_features(out_path, *vision_features(model, stream, precision))

    val0 = ctx.substep("validate-bc", {"round": 0},
                       lambda out: (out / "val.json").write_text(json.dumps(validate(policy, 0))))
    base_features = ctx.substep("vision-features", {"round": 0}, lambda out: features_into(
        out / "features.parquet", load_policy(policy["weights"], policy["config"]), base_samples, base_heatmaps))
    feature_files = [base_features / "features.parquet"]
    success0, collision0 = json.loads((val0 / "val.json").read_text())
    import pyarrow.parquet as pq

    base_rows = sum(pq.ParquetFile(p).metadata.num_rows for p in base_samples)
    rounds = [{"round": 0, "samples": base_rows, "val_success": success0, "val_collision": collision0,
               "train_loss": float("nan"), "val_loss": float("nan"), "weights": policy}]
    data_dirs = []
    for r in range(1, int(cfg.rounds) + 1):
        prev = rounds[-1]

        def compute(out, r=r, prev=prev, data_dirs=tuple(data_dirs), feature_files=tuple(feature_files)):
            base = job_base(ctx, perception, prev["weights"]["weights"], prev["weights"]["config"])
            beta = beta_schedule(str(cfg.beta_schedule), r, beta0=float(cfg.beta), decay=float(cfg.beta_decay),
                                 num_rounds=int(cfg.rounds))
            jobs = round_jobs(base, int(cfg.rollouts_per_round), "dagger", r, label=True, beta=beta)
            results = fly(ctx, jobs, f"round {r} rollouts")
            first_id = prev["samples"] + 10**9 * r  # ids stay unique across rounds (and beside the search demos')
            added = write_round_data(out, results, jobs, first_id, keep)
            samples = base_samples + [d / "samples.parquet" for d in data_dirs] + [out / "samples.parquet"]
            heatmaps = base_heatmaps + [d / "heatmaps.parquet" for d in data_dirs] + [out / "heatmaps.parquet"]
            model = load_policy(prev["weights"]["weights"], prev["weights"]["config"])
            features_into(out / "features.parquet", model, [out / "samples.parquet"], [out / "heatmaps.parquet"])
            model.freeze_vision()
            cache = FrozenVisionCache(model)
            for path in (*feature_files, out / "features.parquet"):
                cache.preload(*read_vision_features(path))
            train_ids, val_ids = split_branches(read_branch_ids(base_samples), 0.15, ctx.seed)
            train, val = training_streams(samples, heatmaps, image_kind=model.config.image_kind, image_size=image_size,
                                 batch_size=64, seed=ctx.seed + r, train_ids=train_ids, val_ids=val_ids,
                                 load_images=False, load_arrival=verify)
            _, curves = retrain_command_head(model, train, val, epochs=int(cfg.epochs), lr=float(cfg.lr), seed=ctx.seed + r,
                                             precision=precision, vision_cache=cache, **arrival_weight)
            save_policy(model, out / "policy.safetensors", out / "policy.json",
                        {"stage": "dagger", "variant": ctx.variant or "", "round": r, "precision": precision})
            success, collision = validate({"weights": str(out / "policy.safetensors"), "config": str(out / "policy.json")}, r)
            (out / "round.json").write_text(json.dumps({
                "round": r, "samples": prev["samples"] + added, "val_success": success, "val_collision": collision,
                "train_loss": curves[-1]["train_loss"], "val_loss": min(c["val_loss"] for c in curves),
                "rollout_success": sum(x["outcome"] == "success" for x in results) / max(1, len(results))},
                sort_keys=True))

        step_dir = ctx.substep("round", {"round": r}, compute)
        row = json.loads((step_dir / "round.json").read_text())
        row["weights"] = {"weights": str(step_dir / "policy.safetensors"), "config": str(step_dir / "policy.json")}
        rounds.append(row)
        data_dirs.append(step_dir)
        feature_files.append(step_dir / "features.parquet")
        ctx.log.info("round %d: %d samples, validation success %.2f collision %.2f", r, row["samples"],
                     row["val_success"], row["val_collision"])
        if cfg.patience is not None and r - choose_best_round(rounds) >= int(cfg.patience):
            ctx.log.info("no round beat round %d in %d rounds (dagger.patience): stopping", choose_best_round(rounds),
                         int(cfg.patience))
            break

    best = choose_best_round(rounds)
    chosen = rounds[best]["weights"]
    shutil.copyfile(chosen["weights"], ctx.output("weights"))
    shutil.copyfile(chosen["config"], ctx.output("config"))
    write_table(ctx.output("rounds"), {
        "variant": [ctx.variant or ""] * len(rounds), "round": [int(x["round"]) for x in rounds],
        "samples": [int(x["samples"]) for x in rounds], "val_success": [float(x["val_success"]) for x in rounds],
        "val_collision": [float(x["val_collision"]) for x in rounds],
        "train_loss": [float(x["train_loss"]) for x in rounds], "val_loss": [float(x["val_loss"]) for x in rounds],
        "chosen": [i == best for i in range(len(rounds))]})
    ctx.summary.update(chosen_round=best, best_val_success=rounds[best]["val_success"],
                       bc_val_success=rounds[0]["val_success"], final_samples=rounds[-1]["samples"])
