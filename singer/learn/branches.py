"""Training branches and start perturbations: what the augmentation and every policy flight
start from (rebuilt from the expert's trajectories table), without the rollout machinery."""

from __future__ import annotations

import numpy as np


def references_by_branch(trajectories_path, split: str = "train") -> dict:
    """branch_id -> (target_id, query, Reference) rebuilt from the expert's trajectories table."""
    import pyarrow.parquet as pq

    from singer.expert.reference import Reference

    table = pq.read_table(trajectories_path)
    mask = np.asarray(table.column("split").to_pylist()) == split
    branch = table.column("branch_id").to_numpy()[mask]
    target = table.column("target_id").to_numpy()[mask]
    query = np.asarray(table.column("query").to_pylist())[mask]
    t = table.column("t_s").to_numpy()[mask]
    rx = _fixed_list(table, "ref_state")[mask]
    ru = _fixed_list(table, "ref_input")[mask]
    out = {}
    for b in np.unique(branch):
        m = branch == b
        out[int(b)] = (int(target[m][0]), str(query[m][0]), Reference(t=t[m], x=rx[m], u=ru[m]))
    return out


def _fixed_list(table, name: str) -> np.ndarray:
    col = table.column(name).combine_chunks()
    return np.array(col.flatten().to_numpy(zero_copy_only=False), dtype=np.float64).reshape(-1, col.type.list_size)


def perturbed_start(ref_x0: np.ndarray, rng: np.random.Generator, cfg: dict) -> np.ndarray:
    """Start-state perturbation of the facts file: +-pos, +-vel, +-per quaternion component."""
    from singer.sim import frames

    x = np.array(ref_x0, dtype=np.float64)
    x[frames.POS] += rng.uniform(-cfg["pos_m"], cfg["pos_m"], 3)
    x[frames.VEL] += rng.uniform(-cfg["vel_mps"], cfg["vel_mps"], 3)
    q = x[frames.QUAT] + rng.uniform(-cfg["quat"], cfg["quat"], 4)
    x[frames.QUAT] = frames.quat_normalize(q)
    return x


def interleaved_branches(refs: dict) -> list[int]:
    """Branch ids alternating over targets (first branch of each target, then the second...),
    so any prefix of the list covers every object evenly."""
    by_target: dict[int, list[int]] = {}
    for b in sorted(refs):
        by_target.setdefault(refs[b][0], []).append(b)
    lists = [by_target[t] for t in sorted(by_target)]
    return [lst[k] for k in range(max(map(len, lists))) for lst in lists if k < len(lst)]


def search_references(searches_path) -> dict:
    """branch_id -> (target_id, query, Reference, start state (10,)) of the search stage's
    demonstrations: where each started (target out of view) and the goal reference it flew
    after confirming the target."""
    import pyarrow.parquet as pq

    from singer.expert.reference import Reference

    out = {}
    for row in pq.read_table(searches_path).to_pylist():
        t = np.asarray(row["ref_t_s"], dtype=np.float64)
        ref = Reference(t=t, x=np.asarray(row["ref_state"], dtype=np.float64).reshape(len(t), -1),
                        u=np.asarray(row["ref_input"], dtype=np.float64).reshape(len(t), -1))
        out[int(row["branch_id"])] = (int(row["target_id"]), str(row["query"]), ref,
                                      np.asarray(row["start_state"], dtype=np.float64))
    return out
