"""Benchmark: one control step of the exported pilot (ONNX Runtime) against torch eager.

One thread, batch 1, the policy's 64x36: heatmap (the learned segmenter) + centroid features +
turbo image + SV-Net, from an RGB frame and a state to a command; median and p99 over many
steps. Both sides run the same architecture with the same weights (random ones: latency does
not depend on their values) exported by `singer.policy.export.export_pilot`; the pilot flies
the export's fused step graph (`step.onnx`, one onnxruntime call a step). Also: the files'
sizes, and the peak memory of a process that only loads and flies the pilot.

Three ways of taking the same steps:
- `alone`: each side in a process of its own that runs nothing else, as a vehicle runs the
  pilot (BLOCK steps a process, the sides' processes alternating, BLOCKS rounds). The goal (the
  whole step at least 3x faster than torch eager) is judged on this figure.
- interleaved (the top-level figures): the sides in one process, step by step, so drifts of the
  machine fall on all of them alike; but each side then evicts the others' weights from the
  caches every step, a cost no vehicle pays, and one that weighs most on the shortest step.
- `blocks`: in one process, each side alone for BLOCK steps at a time, sides alternating.

`onnx_runtime_int8`: the same step with both graphs quantized to int8 (`export-policy --int8`,
calibrated on 256 of the frames); its speed-ups against torch eager and against fp32, its sizes.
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
    "alone_speedup_median": (">=", 3.0, "exported pilot step against torch eager, each in its own process, "
                                        "1 thread, batch 1 (x, median)"),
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
# The process's own high-water mark: getrusage's ru_maxrss would also count the pages of the
# benchmark process it was forked from (Linux keeps the larger of the two across exec).
try:
    print(next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:")))
except OSError:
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


def _frames_and_state():
    from deploy_helpers import HEIGHT, WIDTH

    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (STEPS + WARMUP, HEIGHT, WIDTH, 3), dtype=np.uint8)
    state = np.zeros(10)
    state[2], state[6] = 1.2, 1.0
    return frames, state


def _side_step(name: str, root: Path, frames: np.ndarray, state: np.ndarray):
    """`step(frame, t) -> command` of one side, built from the bench's folder `root` (the same
    random weights in every process: `random_models(0)`), reset at t = 0."""
    from singer.deploy import Pilot

    if name == "torch_eager":
        import torch

        from deploy_helpers import random_models
        from singer.perception.colormap import turbo
        from singer.perception.features import centroid_features_batch
        from singer.perception.segmenter import segment
        from singer.perception.text import load_embeddings
        from singer.policy.runtime import PolicyRuntime

        policy, segmenter = random_models(0)
        texts, vectors = load_embeddings(root / "text_embeddings.npz")
        query_vector = np.asarray(vectors[list(texts).index("green clock")], np.float32)
        torch.set_num_threads(1)
        runtime = PolicyRuntime(policy)
        runtime.reset(state, 0.0)

        def torch_step(frame, t):
            with torch.inference_mode():
                heat = segment(segmenter, frame[None], query_vector[None])
                feats = centroid_features_batch(heat)
                return runtime.act(turbo(heat)[0], state, feats[0, :3], t=t)
        return torch_step
    pilot = Pilot.from_dir(root / ("int8" if name == "onnx_runtime_int8" else "pilot"), threads=1)
    pilot.reset(state, 0.0)
    return lambda frame, t: pilot.act(frame, state, "green clock", t=t)


def _steps_alone(name: str, root: Path) -> list[float]:
    """BLOCK timed steps (after WARMUP) of one side in a process of its own."""
    script = ("import json, sys; from pathlib import Path; sys.path.insert(0, sys.argv[3]); "
              "from bench.bench_deploy import _alone; print(json.dumps(_alone(sys.argv[1], Path(sys.argv[2]))))")
    done = subprocess.run([sys.executable, "-c", script, name, str(root), str(REPO)], capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{name} alone: {done.stderr[-2000:]}")
    return json.loads(done.stdout.splitlines()[-1])


def _alone(name: str, root: Path) -> list[float]:
    sys.path.insert(0, str(REPO / "tests" / "deploy"))
    frames, state = _frames_and_state()
    step = _side_step(name, root, frames, state)
    times = []
    for k in range(BLOCK + WARMUP):
        start = time.perf_counter()
        step(frames[k % len(frames)], 0.05 * k)
        if k >= WARMUP:
            times.append(time.perf_counter() - start)
    return times


def main() -> dict:
    import torch

    sys.path.insert(0, str(REPO / "tests" / "deploy"))
    from deploy_helpers import random_models, write_embeddings

    from singer.policy.export import export_pilot

    torch.set_num_threads(1)
    root = Path(tempfile.mkdtemp(prefix="singer-bench-deploy-"))
    policy, segmenter = random_models(0)
    embeddings = write_embeddings(root / "text_embeddings.npz")
    export_pilot(root / "pilot", policy, segmenter, embeddings)
    frames, state = _frames_and_state()
    _int8_pilot(root, frames, state)
    side_names = ("torch_eager", "onnx_runtime", "onnx_runtime_int8")
    sides = {name: _side_step(name, root, frames, state) for name in side_names}

    out: dict = {}
    times: dict[str, list[float]] = {name: [] for name in sides}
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
    # Each side in a process of its own, as on a vehicle; processes alternate side by side.
    alone: dict[str, list[float]] = {name: [] for name in sides}
    for _ in range(BLOCKS):
        for name in sides:
            alone[name] += _steps_alone(name, root)
    out["alone"] = {name: _percentiles(alone[name]) for name in sides}
    out["alone_speedup_median"] = round(out["alone"]["torch_eager"]["median_ms"]
                                        / out["alone"]["onnx_runtime"]["median_ms"], 2)
    out["alone_int8_speedup_median"] = round(out["alone"]["torch_eager"]["median_ms"]
                                             / out["alone"]["onnx_runtime_int8"]["median_ms"], 2)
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
