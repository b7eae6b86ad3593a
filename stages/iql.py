"""iql: offline implicit Q-learning of the centroid DAgger policy's command head.

`full` updates the whole command head, `head` only its output layer; the rest of SV-Net
(vision, history) is the DAgger policy's, unchanged.
"""

from __future__ import annotations

import numpy as np

from stages.common import fixed_list, read_table, write_table


def run(ctx):
    import torch

    from singer.learn.iql import IQLConfig, train_iql
    from singer.policy.io import load_policy, save_policy

    torch.set_num_threads(int(ctx.cfg.torch_threads))
    cfg = ctx.cfg.iql
    mode = str(cfg.mode)
    model = load_policy(ctx.input("dagger@centroid.weights"), ctx.input("dagger@centroid.config"))
    table = read_table(ctx.input("failures.offline"))
    losses = []
    if table.num_rows:
        data = {"obs": fixed_list(table, "obs", np.float32), "actions": fixed_list(table, "action", np.float32),
                "rewards": np.array(table.column("reward").to_numpy(), dtype=np.float32),
                "next_obs": fixed_list(table, "next_obs", np.float32),
                "terminals": np.array(table.column("terminal").to_numpy(zero_copy_only=False), dtype=np.float32)}
        steps = int(cfg.steps_full if mode == "full" else cfg.steps_head)
        icfg = IQLConfig(expectile=float(cfg.expectile), temperature=float(cfg.temperature), gamma=float(cfg.gamma),
                         tau=float(cfg.tau), lr=float(cfg.lr), batch_size=int(cfg.batch_size), steps=steps, mode=mode,
                         log_every=max(1, steps // 50))
        _, losses = train_iql(model.command, data, icfg, seed=ctx.seed, progress=_logger(ctx, steps))
    else:
        ctx.log.warning("empty offline dataset: the IQL policy is the DAgger policy unchanged")
    save_policy(model, ctx.output("weights"), ctx.output("config"), {"stage": "iql", "variant": mode})
    names = sorted(losses[0]) if losses else ["step"]
    write_table(ctx.output("losses"), {k: [float(row[k]) for row in losses] for k in names})
    ctx.summary.update(mode=mode, transitions=table.num_rows, steps=len(losses),
                       final={k: float(v) for k, v in losses[-1].items()} if losses else {})


def _logger(ctx, steps: int):
    def log(row):
        ctx.log.info("iql step %d/%d: v %.4g  q %.4g  actor %.4g", row["step"], steps, row["v_loss"], row["q_loss"],
                     row["actor_loss"])
    return log
