"""DAgger helpers: best-round rollback, the optional beta schedule, the per-round retrain.

The rollout / relabel / aggregate loop itself lives in the dagger stage; these are the
pure pieces it calls. Round 0 is the BC policy before any aggregation, so the rollback can
return it when no DAgger round beats it.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from singer.learn.bc import Progress, StreamFactory, train_command
from singer.policy.svnet import SVNet

BETA_SCHEDULES = ("off", "constant", "exponential", "linear")
ANNOTATE_RULES = ("all", "deviation")  # label every visited state | the reference code's filter (annotation_mask)
RETRAIN_EPOCHS = 10
RETRAIN_LR = 2e-5


def choose_best_round(rounds: list[dict]) -> int:
    """The `round` number to keep: highest val_success, ties -> lower val_collision, then
    the earlier round. Each dict needs `round`, `val_success`, `val_collision`; round 0
    (the BC policy) must be among them."""
    if not rounds:
        raise ValueError("choose_best_round needs at least one round (round 0 = the BC policy)")
    keyed = []
    for r in rounds:
        missing = {"round", "val_success", "val_collision"} - set(r)
        if missing:
            raise ValueError(f"round entry {r!r} lacks {sorted(missing)}")
        success, collision = float(r["val_success"]), float(r["val_collision"])
        if not (math.isfinite(success) and math.isfinite(collision)):
            raise ValueError(f"round {r['round']}: val_success / val_collision must be finite, got {success}, {collision}")
        keyed.append((-success, collision, int(r["round"])))
    numbers = [k[2] for k in keyed]
    if len(set(numbers)) != len(numbers):
        raise ValueError(f"duplicate round numbers in {sorted(numbers)}")
    if 0 not in numbers:
        raise ValueError("rounds must include round 0 (the BC policy before aggregation) so rollback can return it")
    return min(keyed)[2]


def beta_schedule(kind: str = "off", round: int = 1, *, beta0: float = 1.0, decay: float = 0.5, num_rounds: int | None = None) -> float:
    """Probability that the expert (not the policy) executes a step in DAgger round `round` (>= 1).

    off: 0 (the paper: the policy always flies); constant: beta0; exponential: beta0 *
    decay ** (round - 1) (Ross et al.'s beta_i = p ** (i - 1)); linear: beta0 falling to 0
    over num_rounds.
    """
    if kind not in BETA_SCHEDULES:
        raise ValueError(f"unknown beta schedule {kind!r}; choose one of {BETA_SCHEDULES}")
    if round < 1:
        raise ValueError(f"DAgger rounds with rollouts start at 1, got round {round}")
    if not 0.0 <= beta0 <= 1.0:
        raise ValueError(f"beta0 must be in [0, 1], got {beta0}")
    if kind == "off":
        return 0.0
    if kind == "constant":
        return float(beta0)
    if kind == "exponential":
        if not 0.0 <= decay <= 1.0:
            raise ValueError(f"decay must be in [0, 1], got {decay}")
        return float(beta0 * decay ** (round - 1))
    if num_rounds is None or num_rounds < 1:
        raise ValueError("the linear beta schedule needs num_rounds >= 1")
    return float(beta0 * max(0.0, 1.0 - (round - 1) / num_rounds))


def annotation_mask(times, true_states, ref_t, ref_x, centroid, entry_radius_m: float, *, rule: str = "all",
                    min_deviation_m: float = 0.3, min_deviation_deg: float = 15.0,
                    near_goal_m: float = 5.0) -> np.ndarray:
    """Which of a rollout's visited states keep their expert label (bool per state).

    `all`: every state (singer's DAgger). `deviation`: the filter of the code that made the
    paper's numbers: a state is kept where its position is more than `min_deviation_m` from
    the reference's state at the same time (the reference held at its end), or its attitude
    more than `min_deviation_deg` from the reference's, or it lies within `near_goal_m` of the
    target's centroid; and none from the first goal entry (within `entry_radius_m` of the
    centroid) on. A collision ends the rollout, so nothing after it is ever labelled."""
    if rule not in ANNOTATE_RULES:
        raise ValueError(f"unknown annotation rule {rule!r}; choose one of {ANNOTATE_RULES}")
    times = np.asarray(times, dtype=np.float64)
    n = len(times)
    if rule == "all" or n == 0:
        return np.ones(n, dtype=bool)
    states = np.asarray(true_states, dtype=np.float64)[:n]
    ref_t, ref_x = np.asarray(ref_t, dtype=np.float64), np.asarray(ref_x, dtype=np.float64)
    at = np.clip(np.searchsorted(ref_t, times - 1e-9), 0, len(ref_t) - 1)  # the reference's state at each time
    ref = ref_x[at]
    position_dev = np.linalg.norm(states[:, :3] - ref[:, :3], axis=1)
    dots = np.clip(np.abs(np.sum(states[:, 6:10] * ref[:, 6:10], axis=1)), 0.0, 1.0)
    attitude_dev = np.degrees(2.0 * np.arccos(dots))
    to_goal = np.linalg.norm(states[:, :3] - np.asarray(centroid, dtype=np.float64)[None, :3], axis=1)
    keep = (position_dev > min_deviation_m) | (attitude_dev > min_deviation_deg) | (to_goal <= near_goal_m)
    entered = np.flatnonzero(to_goal <= entry_radius_m)
    if entered.size:
        keep[entered[0]:] = False
    return keep


def expert_executes(beta: float, seed: int, round: int, episode: int, step: int) -> bool:
    """A deterministic coin with P(True) = beta, from (seed, round, episode, step) only, so the
    mixture does not depend on worker order."""
    if beta <= 0.0:
        return False
    if beta >= 1.0:
        return True
    return bool(np.random.default_rng([int(seed), int(round), int(episode), int(step)]).random() < beta)


def retrain_command_head(
    model: SVNet,
    train_stream_factory: StreamFactory,
    val_stream_factory: StreamFactory,
    *,
    epochs: int = RETRAIN_EPOCHS,
    lr: float = RETRAIN_LR,
    progress: Progress = None,
    seed: int = 0,
    cache_frozen_vision: bool = True,
    device: str | torch.device = "cpu",
    precision: str = "fp32",
    vision_cache=None,
    arrival_weight: float = 1.0,
) -> tuple[dict[str, torch.Tensor], list[dict]]:
    """One DAgger round's retrain on the aggregated data: vision encoder and history net
    frozen, only the command head learns (paper: 10 epochs, lr 2e-5). Curve rows carry
    phase "dagger". With the vision features cached (default), every sample's image is
    needed only the first time it is seen, i.e. in epoch 1: the stream factories may pass
    load_images=(epoch == 1) to skip decoding images afterwards."""
    return train_command(model, train_stream_factory, val_stream_factory, epochs=epochs, lr=lr,
                         freeze_vision=True, progress=progress, seed=seed, phase="dagger",
                         cache_frozen_vision=cache_frozen_vision, device=device, precision=precision,
                         vision_cache=vision_cache, arrival_weight=arrival_weight)


def write_vision_features(path, sample_ids: np.ndarray, features: np.ndarray) -> None:
    """Frozen-encoder features as Parquet: sample_id (int64), features (fixed list of float32)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    features = np.ascontiguousarray(features, dtype=np.float32)
    width = features.shape[1] if features.ndim == 2 else 0
    column = pa.FixedSizeListArray.from_arrays(pa.array(features.reshape(-1), pa.float32()), width)
    pq.write_table(pa.table({"sample_id": pa.array(np.asarray(sample_ids, np.int64)), "features": column}), str(path))


def read_vision_features(path) -> tuple[np.ndarray, np.ndarray]:
    """(sample ids (N,), features (N, F) float32) written by `write_vision_features`."""
    import pyarrow.parquet as pq

    table = pq.read_table(str(path))
    column = table.column("features").combine_chunks()
    width = column.type.list_size
    flat = column.flatten().to_numpy(zero_copy_only=False).astype(np.float32)
    return table.column("sample_id").to_numpy().astype(np.int64), flat.reshape(-1, width)
