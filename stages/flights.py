"""Glue for the stages that fly policies (dagger, failures, evaluate): the job fields a stage
shares, from its inputs and config, and batched flights through `ctx.map`.

Apart from stages/common.py so that the stages that fly no policy do not carry the rollout
code (singer.learn.jobs and what it imports) in their traced code closures, and so in their keys.
"""

from __future__ import annotations

from singer.learn.jobs import (PerceptionPaths, PolicyPaths, WorldPaths, fly_group, group_jobs, longest_first,
                               ungroup)
from stages.common import perception_paths, world_paths


def job_base(ctx, perception_kind: str, weights, config) -> dict:
    """The fields every policy job of a stage shares (see singer.learn.jobs.PolicyJob)."""
    return {"world": WorldPaths(**world_paths(ctx)), "perception": PerceptionPaths(**perception_paths(ctx, perception_kind)),
            "policy": PolicyPaths(str(weights), str(config)),
            "image_size": (int(ctx.cfg.camera.width), int(ctx.cfg.camera.height)),
            "sim": ctx.cfg.sim.to_dict(), "augment": ctx.cfg.augment.to_dict(), "mpc": ctx.cfg.expert.mpc.to_dict(),
            "runtime": str(ctx.cfg.rollout.runtime)}


def fly(ctx, jobs: list, desc: str, batch_size: int | None = None) -> list[dict]:
    """Fly policy jobs in fixed batches of `batch_size` (default `rollout.batch_size`;
    membership a pure function of the jobs' identities), one `ctx.map` item per batch;
    results in job order."""
    return fly_many(ctx, [jobs], desc, batch_size)[0]


def fly_many(ctx, job_lists: list[list], desc: str, batch_size: int | None = None) -> list[list[dict]]:
    """`fly` for several job lists at once: each list is batched on its own (the same batches
    as `fly(ctx, jobs)` gives it, so the same results), and all the batches go to one
    `ctx.map`, longest first, so no worker idles at the end of one list while another
    finishes it. Results per list, in job order."""
    size = int(batch_size if batch_size is not None else ctx.cfg.rollout.batch_size)
    grouped = [group_jobs(jobs, size) for jobs in job_lists]
    batches = [(li, gi, batch) for li, (groups, _) in enumerate(grouped) for gi, batch in enumerate(groups)]
    order = longest_first([batch for _, _, batch in batches])
    n_jobs = sum(len(jobs) for jobs in job_lists)
    flown = ctx.map(fly_group, [batches[k][2] for k in order],
                    desc=f"{desc} ({n_jobs} in {len(batches)} batches)") if batches else []
    per_list: list[list] = [[None] * len(groups) for groups, _ in grouped]
    for k, result in zip(order, flown):
        li, gi, _ = batches[k]
        per_list[li][gi] = result
    return [ungroup(per_list[li], indices) for li, (_, indices) in enumerate(grouped)]
