"""bc: behavioral cloning of SV-Net; the history net first (mass/thrust), then the command.

Validation is split by branch (no branch in both), the best-validation checkpoint is kept,
and training streams from the Parquet tables so memory does not grow with the dataset.
A policy with an arrival output (`policy.arrival`, the verify variant) also trains on the
search stage's demonstrations and learns the arrival label beside the command.
"""

from __future__ import annotations

from singer.learn.data import training_streams
from stages.common import write_table


def curve_logger(ctx, phase: str):
    def log(row):
        ctx.log.info("%s epoch %d: train %.5f  val %.5f", phase, row["epoch"], row["train_loss"], row["val_loss"])
    return log


def run(ctx):
    import torch

    from singer.learn.bc import peak_rss_mb, resolve_precision, train_command, train_history_net
    from singer.learn.data import read_branch_ids, split_branches
    from singer.policy.io import save_policy
    from singer.policy.svnet import SVNet, SVNetConfig

    torch.set_num_threads(int(ctx.cfg.torch_threads))
    cfg = ctx.cfg.bc
    pol = ctx.cfg.policy
    image_size = (int(ctx.cfg.camera.width), int(ctx.cfg.camera.height))
    samples = [ctx.input("augment.samples")]
    heatmaps = [ctx.input("heatmaps.heatmaps")]
    arrival = bool(pol.arrival)
    if arrival:
        samples.append(ctx.input("search.samples"))
        heatmaps.append(ctx.input("search.heatmaps"))
    branch_ids = read_branch_ids(samples)
    train_ids, val_ids = split_branches(branch_ids, float(cfg.val_fraction), ctx.seed)
    torch.manual_seed(ctx.seed)
    model = SVNet(SVNetConfig(image_size=image_size, image_kind=str(pol.image_kind), centroid=bool(pol.centroid),
                              arrival=arrival))
    common = dict(image_kind=str(pol.image_kind), image_size=image_size, batch_size=int(cfg.batch_size),
                  seed=ctx.seed, train_ids=train_ids, val_ids=val_ids)
    h_train, h_val = training_streams(samples, heatmaps, load_images=False, **common)
    curves = train_history_net(model, h_train, h_val, int(cfg.history_epochs), progress=curve_logger(ctx, "history"),
                               seed=ctx.seed)
    c_train, c_val = training_streams(samples, heatmaps, load_arrival=arrival, **common)
    precision = resolve_precision(str(cfg.precision))
    ctx.log.info("command training in %s", precision)
    _, command_curves = train_command(model, c_train, c_val, epochs=int(cfg.epochs), lr=float(cfg.lr),
                                      progress=curve_logger(ctx, "command"), seed=ctx.seed, precision=precision,
                                      **({"arrival_weight": float(ctx.cfg.verify.arrival_weight)} if arrival else {}))
    curves += command_curves
    variant = ctx.variant or ""
    save_policy(model, ctx.output("weights"), ctx.output("config"),
                {"stage": "bc", "variant": variant, "precision": precision, "train_branches": len(train_ids), "val_branches": len(val_ids)})
    columns = {
        "variant": [variant] * len(curves), "phase": [r["phase"] for r in curves],
        "epoch": [int(r["epoch"]) for r in curves], "train_loss": [float(r["train_loss"]) for r in curves],
        "val_loss": [float(r["val_loss"]) for r in curves]}
    if arrival:  # the two parts of the command phase's loss (nan in the history phase)
        for part in ("val_command_loss", "val_arrival_loss"):
            columns[part] = [float(r.get(part, float("nan"))) for r in curves]
    write_table(ctx.output("curves"), columns)
    command = [r for r in curves if r["phase"] == "command"]
    ctx.summary.update(first_val_loss=command[0]["val_loss"], best_val_loss=min(r["val_loss"] for r in command),
                       epochs=len(command), precision=precision, train_branches=len(train_ids), val_branches=len(val_ids),
                       peak_rss_mb=peak_rss_mb())
