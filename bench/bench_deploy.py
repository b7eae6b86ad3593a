"""Benchmark: one control step of the exported pilot (ONNX Runtime) against torch eager.

One thread, batch 1, the policy's 64x36, the two interleaved step by step: heatmap (the learned segmenter) + centroid features +
turbo image + SV-Net, from an RGB frame and a state to a command; median and p99 over many
steps. Both sides run the same architecture with the same weights (random ones: latency does
not depend on their values) exported by `singer.policy.export.export_pilot`. Also: the ONNX
files' sizes, and the peak memory of a process that only loads and flies the pilot.
Goal: the whole step at least 3x faster than torch eager.

`blocks`: the same three steps measured in blocks of 200 (each side alone, sides alternating
block by block), beside the interleaved figures: step by step interleaving makes each side
evict the other's weights from the caches, which a vehicle running only the pilot never does.
The goal is judged on the interleaved figure.

`onnx_runtime_int8`: the same step with both graphs quantized to int8 (`export-policy --int8`,
calibrated on 256 of the frames), interleaved with the other two; its speed-ups against torch
eager and against the fp32 graphs, and its file sizes.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
STEPS = 600
BLOCKS, BLOCK = 3, 200  # the block-wise measurement: 3 rounds of 200 steps per side
WARMUP = 20
GOALS = {
    "speedup_median": (">=", 3.0, "exported pilot step against torch eager, 1 thread, batch 1 (x, median)"),
}

_PEAK = """
import resource, sys, numpy as np
from singer.deploy import Pilot
pilot = Pilot.from_dir(sys.argv[1], threads=1)
rng = np.random.default_rng(0)
state = np.zeros(10); state[2] = 1.2; state[6] = 1.0
pilot.reset(state, 0.0)
for k in range(50):
    pilot.act(rng.integers(0, 256, (36, 64, 3), dtype=np.uint8), state, "green clock", t=0.05 * k)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def _percentiles(times: list[float]) -> dict:
    ms = np.asarray(times) * 1e3
    return {"median_ms": round(float(np.median(ms)), 3), "p99_ms": round(float(np.percentile(ms, 99)), 3)}


def _int8_pilot(root: Path, frames: np.ndarray, state: np.ndarray):
    """The pilot quantized to int8 (`singer export-policy --int8`'s quantizer), calibrated on
    256 of the bench's frames: latency depends on the graph, not on the calibrated ranges."""
    from deploy_helpers import QUERIES

    from singer.deploy import Pilot
    from singer.policy.quantize import quantize_pilot

    n = 256
    calibration = {"rgb": frames[:n], "states": np.repeat(state[None], n, axis=0),
                   "histories": np.random.default_rng(1).normal(size=(n, 75)).astype(np.float32),
                   "queries": [QUERIES[i % len(QUERIES)] for i in range(n)]}
    quantize_pilot(root / "pilot", root / "int8", calibration)
    return Pilot.from_dir(root / "int8", threads=1)


def main() -> dict:
    import torch

    sys.path.insert(0, str(REPO / "tests" / "deploy"))
    from deploy_helpers import HEIGHT, WIDTH, random_models, write_embeddings

    from singer.deploy import Pilot
    from singer.perception.colormap import turbo
    from singer.perception.features import centroid_features_batch
    from singer.perception.segmenter import segment
    from singer.perception.text import load_embeddings
    from singer.policy.export import export_pilot
    from singer.policy.runtime import PolicyRuntime

    torch.set_num_threads(1)
    root = Path(tempfile.mkdtemp(prefix="singer-bench-deploy-"))
    policy, segmenter = random_models(0)
    embeddings = write_embeddings(root / "text_embeddings.npz")
    export_pilot(root / "pilot", policy, segmenter, embeddings)
    texts, vectors = load_embeddings(embeddings)
    query_vector = np.asarray(vectors[list(texts).index("green clock")], np.float32)
    pilot = Pilot.from_dir(root / "pilot", threads=1)
    runtime = PolicyRuntime(policy)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (STEPS + WARMUP, HEIGHT, WIDTH, 3), dtype=np.uint8)
    state = np.zeros(10)
    state[2], state[6] = 1.2, 1.0

    def torch_step(frame, t):
        heat = segment(segmenter, frame[None], query_vector[None])
        feats = centroid_features_batch(heat)
        return runtime.act(turbo(heat)[0], state, feats[0, :3], t=t)

    def onnx_step(frame, t):
        return pilot.act(frame, state, "green clock", t=t)

    int8 = _int8_pilot(root, frames, state)

    def int8_step(frame, t):
        return int8.act(frame, state, "green clock", t=t)

    out: dict = {}
    sides = {"torch_eager": torch_step, "onnx_runtime": onnx_step, "onnx_runtime_int8": int8_step}
    times: dict[str, list[float]] = {name: [] for name in sides}
    runtime.reset(state, 0.0)
    pilot.reset(state, 0.0)
    int8.reset(state, 0.0)
    with torch.inference_mode():
        # Interleaved, step by step, so drifts of the machine (clock, caches, neighbours) fall on both.
        for k, frame in enumerate(frames):
            for name, step in sides.items():
                start = time.perf_counter()
                step(frame, 0.05 * k)
                if k >= WARMUP:
                    times[name].append(time.perf_counter() - start)
    for name in sides:
        out[name] = _percentiles(times[name])
    out["speedup_median"] = round(out["torch_eager"]["median_ms"] / out["onnx_runtime"]["median_ms"], 2)
    # The same steps in blocks, each side alone for BLOCK steps at a time (sides alternating
    # block by block): interleaved step by step, each side evicts the other's weights from the
    # caches, which a vehicle running only the pilot never does. Reported beside, not instead.
    blocks: dict[str, list[float]] = {name: [] for name in sides}
    with torch.inference_mode():
        for rep in range(BLOCKS):
            for name, step in sides.items():
                for k in range(BLOCK + WARMUP):
                    frame = frames[(rep * BLOCK + k) % len(frames)]
                    start = time.perf_counter()
                    step(frame, 0.05 * (STEPS + WARMUP + rep * (BLOCK + WARMUP) + k + 1) + 1000.0 * (rep + 1))
                    if k >= WARMUP:
                        blocks[name].append(time.perf_counter() - start)
    out["blocks"] = {name: _percentiles(blocks[name]) for name in sides}
    out["blocks_speedup_median"] = round(out["blocks"]["torch_eager"]["median_ms"]
                                         / out["blocks"]["onnx_runtime"]["median_ms"], 2)
    out["blocks_int8_speedup_median"] = round(out["blocks"]["torch_eager"]["median_ms"]
                                              / out["blocks"]["onnx_runtime_int8"]["median_ms"], 2)
    out["onnx_step_vs_20hz_budget"] = round(out["onnx_runtime"]["p99_ms"] / 50.0, 4)
    out["int8_speedup_median"] = round(out["torch_eager"]["median_ms"] / out["onnx_runtime_int8"]["median_ms"], 2)
    out["int8_vs_fp32_onnx_median"] = round(out["onnx_runtime"]["median_ms"] / out["onnx_runtime_int8"]["median_ms"], 2)
    out["files_kb"] = {p.name: round(p.stat().st_size / 1024, 1) for p in sorted((root / "pilot").iterdir())}
    out["files_kb_int8"] = {p.name: round(p.stat().st_size / 1024, 1) for p in sorted((root / "int8").iterdir())}
    peak = subprocess.run([sys.executable, "-c", _PEAK, str(root / "pilot")], capture_output=True, text=True,
                          env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    if peak.returncode != 0:
        raise RuntimeError(peak.stderr[-2000:])
    out["pilot_process_peak_rss_mb"] = round(int(peak.stdout.split()[-1]) / 1024, 1)
    out["steps"] = STEPS
    return out


if __name__ == "__main__":
    print(json.dumps(main(), indent=1))
