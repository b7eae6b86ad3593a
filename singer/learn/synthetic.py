"""A synthetic dataset in the samples.parquet / heatmaps.parquet formats, for tests and benchmarks.

Not used by the pipeline. The "expert" command is a fixed function of what the policy can
observe (the heatmap blob and centroid, the state, and the mass / thrust factor visible in
the history's thrust commands), so behavioral cloning on it has something real to learn.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from singer.policy.history import HISTORY_DIM, history_features
from singer.sim.frames import CONTROL_HZ, HOVER_THRUST, INPUT_DIM, STATE_DIM, yaw_to_quat


def _fixed(values: np.ndarray, width: int) -> pa.FixedSizeListArray:
    flat = pa.array(np.ascontiguousarray(values, dtype=np.float32).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, width)


def _blob_image(bearing: float, elevation: float, size: float, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """A heatmap with one Gaussian blob; returns (raw uint8 (H, W), 3-channel colour (H, W, 3))."""
    u = (0.5 - bearing) * w
    v = (0.5 - elevation) * h
    sigma = max(1.5, size * w)
    yy, xx = np.mgrid[0:h, 0:w]
    raw = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma ** 2))
    raw8 = np.round(raw * 255).astype(np.uint8)
    colour = np.stack([raw8, (raw * 128).astype(np.uint8), (255 - raw8)], axis=-1)
    return raw8, colour


def write_synthetic_dataset(
    out_dir: Path,
    *,
    n_branches: int = 8,
    steps_per_branch: int = 20,
    image_size: tuple[int, int] = (64, 36),
    seed: int = 0,
    row_group_size: int = 64,
    first_sample_id: int = 0,
    first_branch_id: int = 0,
    arrival: bool = False,
) -> tuple[Path, Path]:
    """Write samples.parquet and heatmaps.parquet under out_dir; returns their paths.
    arrival: add an `arrival` label column, 1 where the blob is large (the target close)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    w, h = image_size
    rng = np.random.default_rng(seed)
    cols: dict[str, list] = {k: [] for k in ("sample_id", "branch_id", "rep", "step", "t_s", "state", "history",
                                              "expert_cmd", "mass_factor", "thrust_factor", "rgb",
                                              "heatmap", "heatmap_turbo", "bearing", "elevation", "size",
                                              "arrival")}
    samples_path, heatmaps_path = out_dir / "samples.parquet", out_dir / "heatmaps.parquet"
    writers: list[pq.ParquetWriter] = []

    def flush() -> None:
        # Written a row group at a time so that writing a large set does not hold it in memory.
        if not cols["sample_id"]:
            return
        samples, heatmaps = _tables(cols, arrival)
        if not writers:
            writers.append(pq.ParquetWriter(samples_path, samples.schema, compression="zstd"))
            writers.append(pq.ParquetWriter(heatmaps_path, heatmaps.schema, compression="zstd"))
        writers[0].write_table(samples, row_group_size=row_group_size)
        writers[1].write_table(heatmaps, row_group_size=row_group_size)
        for v in cols.values():
            v.clear()

    sid = first_sample_id
    for b in range(n_branches):
        mass_f, thrust_f = rng.uniform(0.7, 1.3, size=2)
        t = np.arange(steps_per_branch) / CONTROL_HZ
        phase = rng.uniform(0, 2 * np.pi)
        states = np.zeros((steps_per_branch, STATE_DIM))
        states[:, 0:3] = rng.uniform(-2, 2, 3) + np.outer(t, rng.uniform(-1, 1, 3))
        states[:, 2] = 1.0 + 0.3 * np.sin(t + phase)
        states[:, 3:6] = rng.normal(0, 0.5, 3) + 0.2 * np.sin(np.outer(t, [1.0, 2.0, 3.0]) + phase)
        states[:, 6:10] = yaw_to_quat(phase + 0.5 * t)
        bearing = 0.3 * np.sin(2 * t + phase)
        elevation = 0.2 * np.cos(t + phase)
        size = 0.05 + 0.05 * (1 + np.sin(t))
        cmds = np.zeros((steps_per_branch, INPUT_DIM))
        cmds[:, 0] = HOVER_THRUST * mass_f / thrust_f - 0.1 * states[:, 5]
        cmds[:, 1] = -2.0 * bearing
        cmds[:, 2] = 1.5 * elevation
        # Not physics: the yaw-rate term makes the mass factor visible in the commanded
        # history on its own (real data shows only the thrust / mass ratio).
        cmds[:, 3] = 0.5 * states[:, 4] + 3.0 * bearing * size + 2.0 * (mass_f - 1.0)
        for k in range(steps_per_branch):
            raw, colour = _blob_image(bearing[k], elevation[k], size[k], w, h)
            rgb = np.clip(colour.astype(np.int16) + rng.integers(-20, 20, colour.shape), 0, 255).astype(np.uint8)
            cols["sample_id"].append(sid)
            cols["branch_id"].append(first_branch_id + b)
            cols["rep"].append(0)
            cols["step"].append(k)
            cols["t_s"].append(t[k])
            cols["state"].append(states[k])
            cols["history"].append(history_features(t, states, cmds, k))
            cols["expert_cmd"].append(cmds[k])
            cols["mass_factor"].append(mass_f)
            cols["thrust_factor"].append(thrust_f)
            cols["rgb"].append(rgb.tobytes())
            cols["heatmap"].append(raw.tobytes())
            cols["heatmap_turbo"].append(colour.tobytes())
            cols["bearing"].append(bearing[k])
            cols["elevation"].append(elevation[k])
            cols["size"].append(size[k])
            cols["arrival"].append(float(size[k] > 0.125))
            sid += 1
            if len(cols["sample_id"]) >= row_group_size:
                flush()
    flush()
    if not writers:
        raise ValueError("write_synthetic_dataset needs n_branches >= 1 and steps_per_branch >= 1")
    for writer in writers:
        writer.close()
    return samples_path, heatmaps_path


def _tables(cols: dict[str, list], arrival: bool = False) -> tuple[pa.Table, pa.Table]:
    n = len(cols["sample_id"])
    extra = {"arrival": pa.array(cols["arrival"], pa.float32())} if arrival else {}
    samples = pa.table({
        "sample_id": pa.array(cols["sample_id"], pa.int64()),
        "branch_id": pa.array(cols["branch_id"], pa.int32()),
        "rep": pa.array(cols["rep"], pa.int32()),
        "step": pa.array(cols["step"], pa.int32()),
        "t_s": pa.array(cols["t_s"], pa.float64()),
        "query": pa.array(["synthetic target"] * n, pa.string()),
        "target_id": pa.array([0] * n, pa.int32()),
        "state": _fixed(np.array(cols["state"]), STATE_DIM),
        "history": _fixed(np.array(cols["history"]), HISTORY_DIM),
        "expert_cmd": _fixed(np.array(cols["expert_cmd"]), INPUT_DIM),
        "mass_factor": pa.array(cols["mass_factor"], pa.float32()),
        "thrust_factor": pa.array(cols["thrust_factor"], pa.float32()),
        "rgb": pa.array(cols["rgb"], pa.binary()),
        **extra,
    })
    heatmaps = pa.table({
        "sample_id": pa.array(cols["sample_id"], pa.int64()),
        "heatmap": pa.array(cols["heatmap"], pa.binary()),
        "heatmap_turbo": pa.array(cols["heatmap_turbo"], pa.binary()),
        "bearing": pa.array(cols["bearing"], pa.float32()),
        "elevation": pa.array(cols["elevation"], pa.float32()),
        "size": pa.array(cols["size"], pa.float32()),
        "confidence": pa.array([1.0] * n, pa.float32()),
    })
    return samples, heatmaps
