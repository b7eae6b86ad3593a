"""Policy benchmarks: inference ms per step, BC epoch time on a small-profile-sized set, peak memory.

The BC figure trains on a synthetic dataset in the samples / heatmaps Parquet formats
(6000 samples at 128x72, like the small profile) through the same stream and training code
as the bc stage. To stay within the benchmark budget on a 2-core machine it times the first
`bc_batches` batches of an epoch and scales to the full epoch (the per-batch cost is flat:
the stream reads row groups at a steady rate); `full_epoch=True` times a whole one.
"""

from __future__ import annotations

import itertools
import math
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from singer.learn.bc import peak_rss_mb, train_command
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


def main(full_epoch: bool = False, bc_batches: int = 12, n_samples: int = 6000, bc_threads: int = 1) -> dict:
    result: dict = {"load_average_at_start": list(os.getloadavg()), "cpu_count": os.cpu_count()}
    threads_before = torch.get_num_threads()
    torch.set_num_threads(1)
    result["inference_threads"] = 1
    result["inference_128x72"] = _inference_ms((128, 72))
    result["inference_224x224"] = _inference_ms((224, 224))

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
    torch.set_num_threads(threads_before)
    result["peak_rss_mb"] = peak_rss_mb()
    result["note"] = "measured on a shared 2-core CPU under load from other jobs; expect large run-to-run noise"
    return result


if __name__ == "__main__":
    import json

    print(json.dumps(main(), indent=2))
