"""Policy benchmarks: inference ms per step, BC epoch time on a small-profile-sized set, training
throughput per precision, peak memory.

The BC figure trains on a synthetic dataset in the samples / heatmaps Parquet formats
(6000 samples at 128x72, like the small profile) through the same stream and training code
as the bc stage. To stay within the benchmark budget on a 2-core machine it times the first
`bc_batches` batches of an epoch and scales to the full epoch (the per-batch cost is flat:
the stream reads row groups at a steady rate); `full_epoch=True` times a whole one.

Training precision (`singer.learn.bc`, `bc.precision`): `train_samples_per_s` is one SV-Net
training step (forward, MSE, backward, Adam) on random 64x36 batches of 64 at 2 torch threads,
in fp32, fp32 with the vision encoder and images in channels_last, and bf16 autocast +
channels_last (what `precision="bf16"` runs; "unsupported" where the CPU has no bf16), each the
best of a few timed repeats after a warm-up. `val_loss_after_epochs` trains the same model from
the same seed through `train_command` on the synthetic set, in fp32 and in precision "auto", for
the same epochs and batches, and reports the last epoch's validation loss (under each run's own
precision), the best one, and the fp32 validation loss of the returned (best-epoch) weights.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from singer.learn.bc import bf16_supported, evaluate_command_loss, peak_rss_mb, resolve_precision, train_command
from singer.learn.data import ParquetSampleStream, read_branch_ids, split_branches
from singer.learn.synthetic import write_synthetic_dataset
from singer.policy.runtime import PolicyRuntime
from singer.policy.svnet import SVNet, SVNetConfig
from singer.sim.frames import hover_state


def _inference_ms(image_size: tuple[int, int], steps: int = 40, warmup: int = 5) -> dict:
    torch.manual_seed(0)
    w, h = image_size
    runtime = PolicyRuntime(SVNet(SVNetConfig(image_size=image_size)))
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    state = hover_state([0.0, 0.0, 1.0])
    runtime.reset(state, 0.0)
    times = []
    for k in range(warmup + steps):
        t0 = time.perf_counter()
        runtime.act(image, state, np.array([0.1, 0.0, 0.05]), 0.05 * k)
        if k >= warmup:
            times.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": statistics.median(times), "p90_ms": float(np.percentile(times, 90)), "steps": steps}


def _train_step(mode: str, image_size: tuple[int, int] = (64, 36), batch: int = 64) -> Callable[[], None]:
    """One SV-Net training step (forward + MSE + backward + Adam, history frozen) in `mode`:
    "fp32", "channels_last" (fp32, encoder + images channels_last) or "bf16_channels_last"
    (bf16 autocast as well, as `train_command(precision="bf16")`). Random inputs: only the
    arithmetic is measured, not the data stream."""
    torch.manual_seed(0)
    w, h = image_size
    model = SVNet(SVNetConfig(image_size=image_size))
    model.freeze_history()
    model.train()
    channels_last = mode in ("channels_last", "bf16_channels_last")
    if channels_last:
        model.vision.encoder.to(memory_format=torch.channels_last)
    g = torch.Generator().manual_seed(0)
    image = torch.rand(batch, 3, h, w, generator=g)
    if channels_last:
        image = image.contiguous(memory_format=torch.channels_last)
    inputs = (image, torch.randn(batch, 5, generator=g), torch.randn(batch, 8, generator=g),
              torch.randn(batch, 75, generator=g), torch.rand(batch, 3, generator=g))
    target = torch.randn(batch, 4, generator=g)
    params = [p for name, p in model.named_parameters() if p.requires_grad and not name.startswith("history.")]
    opt = torch.optim.Adam(params, lr=1e-4)

    def step() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16) if mode == "bf16_channels_last" else contextlib.nullcontext():
            loss = torch.nn.functional.mse_loss(model(*inputs), target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def _train_throughput(threads: int = 2, batch: int = 64, warmup: int = 3, repeats: int = 6, steps: int = 4) -> dict:
    """Samples/s per mode, the best of `repeats` timings of `steps` steps after `warmup` steps.
    The modes take turns within each repeat, so that load from other jobs hits them alike."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        modes = ["fp32", "channels_last"] + (["bf16_channels_last"] if bf16_supported() else [])
        stepper = {m: _train_step(m, batch=batch) for m in modes}
        for m in modes:
            for _ in range(warmup):
                stepper[m]()
        best = dict.fromkeys(modes, math.inf)
        for _ in range(repeats):
            for m in modes:
                t0 = time.perf_counter()
                for _ in range(steps):
                    stepper[m]()
                best[m] = min(best[m], time.perf_counter() - t0)
    finally:
        torch.set_num_threads(before)
    rates: dict = {m: batch * steps / best[m] for m in modes}
    rates.setdefault("bf16_channels_last", "unsupported")
    return rates


def main(full_epoch: bool = False, bc_batches: int = 12, n_samples: int = 6000, bc_threads: int = 1,
         val_epochs: int = 3, val_batches: int = 24) -> dict:
    result: dict = {"load_average_at_start": list(os.getloadavg()), "cpu_count": os.cpu_count()}
    threads_before = torch.get_num_threads()
    torch.set_num_threads(1)
    result["inference_threads"] = 1
    result["inference_128x72"] = _inference_ms((128, 72))
    result["inference_224x224"] = _inference_ms((224, 224))

    result["train_throughput_setup"] = {"image_size": [64, 36], "batch": 64, "threads": 2,
                                        "step": "SV-Net forward + MSE + backward + Adam, history frozen",
                                        "timing": "best of 6 x 4 steps after 3 warm-up steps, modes interleaved"}
    result["bf16_supported"] = bf16_supported()
    result["precision_auto_resolves_to"] = resolve_precision("auto")
    result["train_samples_per_s"] = _train_throughput(threads=2)
    result["load_average_after_train_throughput"] = list(os.getloadavg())
    rates = result["train_samples_per_s"]
    result["train_speedup_vs_fp32"] = {k: v / rates["fp32"] for k, v in rates.items() if isinstance(v, float)}

    # One thread: on a shared 2-core machine two OpenMP threads spin-wait and ran 2-8x
    # slower per batch than one in our measurements.
    torch.set_num_threads(bc_threads)
    result["bc_threads"] = bc_threads
    size = (128, 72)
    steps_per_branch = 120
    n_branches = math.ceil(n_samples / steps_per_branch)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        sp, hp = write_synthetic_dataset(Path(tmp), n_branches=n_branches, steps_per_branch=steps_per_branch,
                                         image_size=size, row_group_size=256)
        result["dataset"] = {"samples": n_branches * steps_per_branch, "image_size": list(size),
                             "bytes_on_disk": sp.stat().st_size + hp.stat().st_size,
                             "write_s": time.perf_counter() - t0}
        train, val = split_branches(read_branch_ids([sp]), 0.1, seed=0)

        def stream(ids, shuffle, epoch, load_images=True):
            return ParquetSampleStream([sp], [hp], image_size=size, batch_size=64, shuffle=shuffle, seed=0,
                                       epoch=epoch, filter_branch_ids=ids, load_images=load_images)

        # Reading alone: the whole training split, images decoded to tensors.
        t0 = time.perf_counter()
        n_rows = sum(len(b["sample_id"]) for b in stream(train, True, 1))
        result["stream_read_train_split_s"] = time.perf_counter() - t0
        result["stream_rows"] = n_rows
        full_batches = math.ceil(n_rows / 64)

        torch.manual_seed(0)
        model = SVNet(SVNetConfig(image_size=size))
        model.freeze_history()
        limit = None if full_epoch else bc_batches

        def train_factory(epoch):
            return itertools.islice(stream(train, True, epoch), limit)

        def val_factory(epoch):
            return itertools.islice(stream(val, False, epoch), None if full_epoch else 2)

        t0 = time.perf_counter()
        _, curves = train_command(model, train_factory, val_factory, epochs=1, lr=1e-4)
        elapsed = time.perf_counter() - t0
        batches = full_batches if full_epoch else min(bc_batches, full_batches)
        result["bc_command_epoch"] = {
            "measured_batches": batches,
            "measured_s": elapsed,
            "s_per_batch_of_64": elapsed / batches,
            "epoch_s": elapsed if full_epoch else elapsed / batches * full_batches,
            "epoch_is_extrapolated": not full_epoch,
            "train_loss": curves[-1]["train_loss"],
        }

        result["peak_rss_mb_after_bc"] = peak_rss_mb()

        # A DAgger-style retrain: vision frozen, its features cached per sample, so the
        # second pass over the same rows skips SqueezeNet entirely.
        def fixed_rows(epoch):
            return itertools.islice(stream(train, False, epoch), limit)

        stamps = [time.perf_counter()]
        train_command(model, fixed_rows, val_factory, epochs=2, lr=2e-5, freeze_vision=True,
                      progress=lambda row: stamps.append(time.perf_counter()))
        result["dagger_retrain"] = {
            "batches_per_epoch": batches,
            "epoch1_s_fills_cache": stamps[1] - stamps[0],
            "epoch2_s_cached": stamps[2] - stamps[1],
        }

        # fp32 vs "auto" (bf16 where supported): same seed, data, epochs and batches (the first
        # `val_batches` of each epoch's shuffle); validation on the whole validation split. lr
        # 1e-3 rather than the bc stage's 1e-4, so that these few steps learn something.
        def val_train(epoch):
            return itertools.islice(stream(train, True, epoch), None if full_epoch else val_batches)

        def val_all(epoch):
            return stream(val, False, epoch)

        lr = 1e-3
        last, best, fp32_eval, seconds = {}, {}, {}, {}
        for precision in ("fp32", "auto"):
            torch.manual_seed(0)
            model = SVNet(SVNetConfig(image_size=size))
            model.freeze_history()
            if precision == "fp32":
                initial = evaluate_command_loss(model, val_all(0))
            t0 = time.perf_counter()
            _, curves = train_command(model, val_train, val_all, epochs=val_epochs, lr=lr, seed=0, precision=precision)
            seconds[precision] = time.perf_counter() - t0
            last[precision] = curves[-1]["val_loss"]
            best[precision] = min(c["val_loss"] for c in curves)
            fp32_eval[precision] = evaluate_command_loss(model, val_all(0), precision="fp32")  # the returned (best) weights
        result["val_loss_setup"] = {"epochs": val_epochs, "batch": 64,
                                    "train_batches_per_epoch": full_batches if full_epoch else min(val_batches, full_batches),
                                    "val_rows": sum(len(b["sample_id"]) for b in val_all(0)), "lr": lr,
                                    "threads": bc_threads, "image_size": list(size), "seed": 0,
                                    "initial_val_loss": initial}
        result["val_loss_after_epochs"] = last  # the last epoch's, each under its own precision
        result["best_val_loss"] = best
        result["val_loss_fp32_eval_of_returned_model"] = fp32_eval
        result["val_loss_train_s"] = seconds  # the whole train_command call: stream, training, validation
    torch.set_num_threads(threads_before)
    result["peak_rss_mb"] = peak_rss_mb()
    result["note"] = "measured on a shared 2-core CPU under load from other jobs; expect large run-to-run noise"
    return result


if __name__ == "__main__":
    import json

    print(json.dumps(main(), indent=2))
