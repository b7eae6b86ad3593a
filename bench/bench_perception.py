"""Perception: ms per frame of each heatmap backend at 128x72, and segmenter training time.

- text: MiniLM load time and ms per new string (cached strings are dictionary lookups).
- similarity: 32 frames of random 16-label weights (float16, as stored in samples.parquet).
- learned: the default text segmenter (random weights; speed does not depend on them),
  batch 32, with 1 and 2 torch threads.
- clipseg: a full-size randomly initialized `CLIPSegConfig()` (ViT-B/16, ~150M parameters,
  352x352 input like CIDAS/clipseg-rd64-refined) saved to a temporary directory and loaded
  through `ClipSegBackend`, batch 4. Random weights run exactly the real model's arithmetic.
- train: the default segmenter on a synthetic 128x72 set (coloured squares queried by
  colour), a few epochs, 1 torch thread: seconds per epoch, ms per training frame, IoU.

The machine is shared: each timing is the minimum over repeats, since load only adds time.
"""

from __future__ import annotations

import tempfile
import time

import numpy as np

WIDTH, HEIGHT = 128, 72
REPEATS = 3


def _best_ms_per_frame(fn, frames: int, repeats: int = REPEATS) -> float:
    fn()  # warm-up: first calls allocate and pick kernels
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return 1000.0 * best / frames


def _squares(n: int, seed: int):
    """Coloured squares on a noisy background; the target is the queried colour's square."""
    colours = np.array([[220, 40, 40], [40, 200, 60], [50, 80, 230], [230, 210, 40]], np.uint8)
    rng = np.random.default_rng(seed)
    rgb = (rng.integers(90, 140, (n, HEIGHT, WIDTH, 1)) + rng.integers(-10, 10, (n, HEIGHT, WIDTH, 3)))
    rgb = rgb.clip(0, 255).astype(np.uint8)
    query_ids = rng.integers(0, len(colours), n)
    targets = np.zeros((n, HEIGHT, WIDTH), np.float32)
    absent = rng.random(n) < 0.25
    for i in range(n):
        others = [c for c in range(len(colours)) if c != query_ids[i]]
        rng.shuffle(others)
        for colour in ([] if absent[i] else [query_ids[i]]) + others[:2]:
            side = int(rng.integers(HEIGHT // 6, HEIGHT // 3))
            y, x = int(rng.integers(0, HEIGHT - side)), int(rng.integers(0, WIDTH - side))
            rgb[i, y:y + side, x:x + side] = colours[colour]
            targets[i, y:y + side, x:x + side] = 1.0 if colour == query_ids[i] else 0.0
    return rgb, query_ids, targets, absent


def main() -> dict:
    import torch

    from singer.perception.backend import make_heatmap_backend
    from singer.perception.clipseg import write_random_clipseg
    from singer.perception.segmenter import build_segmenter, count_parameters, train_segmenter
    from singer.perception.text import TextEncoder

    result: dict = {"resolution": [WIDTH, HEIGHT], "torch_threads_default": torch.get_num_threads()}
    rng = np.random.default_rng(0)
    frames_rgb = rng.integers(0, 255, (32, HEIGHT, WIDTH, 3), dtype=np.uint8)

    start = time.perf_counter()
    encoder = TextEncoder()
    encoder.embed(["warm up"])
    result["text_load_s"] = time.perf_counter() - start
    words = [f"object number {i}" for i in range(10)]
    start = time.perf_counter()
    encoder.embed(words)
    result["text_ms_per_new_string"] = 1000.0 * (time.perf_counter() - start) / len(words)

    labels = ["green clock", "red clock", "green spray bottle", "orange leaf blower", "cardboard boxes",
              "wall", "floor", "ceiling", "ladder", "blue chair", "wooden table", "potted plant",
              "shelf", "door", "window", "lamp"]
    weights = rng.dirichlet(np.ones(len(labels)), size=(32, HEIGHT, WIDTH)).astype(np.float16)
    similarity = make_heatmap_backend("similarity", label_names=labels, text_encoder=encoder)
    result["similarity_ms_per_frame"] = _best_ms_per_frame(
        lambda: similarity.heatmaps(frames_rgb, weights, "green clock"), 32
    )

    torch.manual_seed(0)
    model = build_segmenter()
    result["segmenter_parameters"] = count_parameters(model)
    learned = make_heatmap_backend("learned", text_encoder=encoder, segmenter=model, batch_size=32)
    previous = torch.get_num_threads()
    for threads in (1, 2):
        torch.set_num_threads(threads)
        result[f"learned_ms_per_frame_{threads}thread"] = _best_ms_per_frame(
            lambda: learned.heatmaps(frames_rgb, None, "green clock"), 32
        )
    torch.set_num_threads(previous)

    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        path = write_random_clipseg(f"{tmp}/clipseg-full", size="full", seed=0)
        clipseg = make_heatmap_backend("clipseg", clipseg_path=path, batch_size=4)
        result["clipseg_build_save_load_s"] = time.perf_counter() - start
        result["clipseg_parameters"] = int(sum(p.numel() for p in clipseg.clipseg.model.parameters()))
        result["clipseg_ms_per_frame"] = _best_ms_per_frame(
            lambda: clipseg.heatmaps(frames_rgb[:8], None, "green clock"), 8, repeats=1
        )
        del clipseg

    rgb, query_ids, targets, absent = _squares(480, seed=0)
    embeds = encoder.embed(["red square", "green square", "blue square", "yellow square"])
    epochs = 3
    start = time.perf_counter()
    _, metrics = train_segmenter(
        rgb, query_ids, targets, embeds, epochs=epochs, batch_size=32, lr=3e-3, seed=0,
        val_fraction=0.15, distractor_mask=absent, num_threads=1,
    )
    seconds = time.perf_counter() - start
    result["train"] = {
        "frames": int(rgb.shape[0]),
        "train_frames": metrics["train_frames"],
        "epochs": epochs,
        "threads": 1,
        "seconds": seconds,
        "seconds_per_epoch": seconds / epochs,
        "ms_per_train_frame_step": 1000.0 * metrics["train_seconds"] / (epochs * metrics["train_frames"]),
        "val_iou": metrics["iou"],
        "val_iou_all_positive": metrics["iou_all_positive"],
        "val_distractor_fpr": metrics["distractor_fpr"],
    }
    result["note"] = "measured on a shared, loaded 2-core CPU: timings are upper bounds"
    return result


if __name__ == "__main__":
    import json

    print(json.dumps(main(), indent=2))
