"""Glue for the stages that fly policies (dagger, failures, evaluate): the job fields a stage
shares, from its inputs and config, and batched flights through `ctx.map`.

Apart from stages/common.py so that the stages that fly no policy do not carry the rollout
code (singer.learn.jobs and what it imports) in their traced code closures, and so in their keys.
"""

from __future__ import annotations

from singer.learn.jobs import PerceptionPaths, PolicyPaths, WorldPaths, fly_group, group_jobs, ungroup
from stages.common import perception_paths, world_paths


def job_base(ctx, perception_kind: str, weights, config) -> dict:
    """The fields every policy job of a stage shares (see singer.learn.jobs.PolicyJob)."""
    return {"world": WorldPaths(**world_paths(ctx)), "perception": PerceptionPaths(**perception_paths(ctx, perception_kind)),
            "policy": PolicyPaths(str(weights), str(config)),
            "image_size": (int(ctx.cfg.camera.width), int(ctx.cfg.camera.height)),
            "sim": ctx.cfg.sim.to_dict(), "augment": ctx.cfg.augment.to_dict(), "mpc": ctx.cfg.expert.mpc.to_dict()}


def fly(ctx, jobs: list, desc: str, batch_size: int | None = None) -> list[dict]:
    """Fly policy jobs in fixed batches of `batch_size` (default `rollout.batch_size`;
    membership a pure function of the jobs' identities), one `ctx.map` item per batch;
    results in job order."""
    if not jobs:
        return []
    groups, indices = group_jobs(jobs, int(batch_size if batch_size is not None else ctx.cfg.rollout.batch_size))
    return ungroup(ctx.map(fly_group, groups, desc=f"{desc} ({len(jobs)} in {len(groups)} batches)"), indices)
