"""The evaluation protocol's job lists and its episodes table.

Regimes: `seen` (rollouts from training branches, `seen_per_object` per object), `unseen`
(the expert's new launches), `hard` (the failure collection's hard branches, same starts),
`hard_heldout` (fresh start perturbations of the hard branches, `heldout_per_branch` each,
identities the selection never flew: Table 3 without the selection bias), and the
verification regimes `search`, `distractor` and `absent` (`singer.learn.regimes`), flown from
their own starts.

`EpisodeTable` turns flown jobs into the rows of the episodes table: one row per episode,
with whether the policy declared, where it was, the path it flew, the expert's (RRT*) path
length from its start, and when the target was first in view, all as the flight's outcome
saw it (up to the state that decided it); and the flight's whole per-state trace
(`singer.learn.protocols.TRACE_COLUMNS`: an evaluation flight flies on after its decision to
the reference horizon), which the evaluate stage judges under each protocol.
"""

from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np

from singer.learn.jobs import PolicyJob, job_for
from singer.learn.protocols import TRACE_COLUMNS, TRACE_LISTS, TRACE_SCALARS
from singer.learn.world import derive_seed, rng_for

SEEN_STARTS = ("perturbed", "exact")
EPISODE_COLUMNS = ("policy", "regime", "perception", "query", "episode", "branch_id", "outcome", "success",
                   "collision", "final_distance_m", "steps", "traj_pos_m", "declared", "declared_at_target",
                   "ever_at_target", "path_length_m", "shortest_path_m", "first_in_view_s", *TRACE_COLUMNS)


def episode_jobs(base: dict, refs: dict, seen_per_object: int, launches: set, hard: list, seed: int,
                 regimes=("seen", "unseen", "hard"), queries=None, heldout_per_branch: int = 0,
                 seen_branches: int | None = None, seen_start: str = "perturbed", **fields) -> list[PolicyJob]:
    """The jobs of the paper's regimes. `refs`: {"train": {branch: (target id, query, ref)},
    "unseen": {...}}; `launches`: the unseen branches to fly; `hard`: the failure stage's
    [{branch_id, identity}]. `seen_branches`: the seen starts cycle over each target's first
    that many training branches (by id) instead of all of them, so runs trained on more
    branches of the same planner tree (nested branch sets) fly the very same seen starts.
    `seen_start`: `perturbed` (singer: the branch's first state perturbed by the job's
    identity) or `exact` (the reference code: the branch's own first state; each flight keeps
    its identity's noise stream)."""
    if seen_start not in SEEN_STARTS:
        raise ValueError(f"unknown seen_start {seen_start!r}; choose one of {SEEN_STARTS}")
    jobs = []
    _job = functools.partial(_regime_job, **fields)
    if "seen" in regimes:
        for tid, branches in sorted(_seen_branches(refs["train"], seen_branches).items()):
            for k in range(seen_per_object):
                b = branches[k % len(branches)]
                jobs.append(_job(base, refs["train"][b], b, "seen", [seed, "eval-seen", b, k],
                                 perturb=seen_start == "perturbed"))
    if "unseen" in regimes:
        for b in sorted(launches):
            jobs.append(_job(base, refs["unseen"][b], b, "unseen", [seed, "eval-unseen", b], perturb=False))
    if "hard" in regimes:
        for h in hard:
            b = int(h["branch_id"])
            jobs.append(_job(base, refs["train"][b], b, "hard", list(h["identity"])))
    if "hard_heldout" in regimes:
        # Fresh perturbations of the hard branches: same branches, identities no selection flew.
        for b in sorted({int(h["branch_id"]) for h in hard}):
            for k in range(int(heldout_per_branch)):
                jobs.append(_job(base, refs["train"][b], b, "hard_heldout", [seed, "eval-hard-heldout", b, k]))
    return [j for j in jobs if queries is None or j.query in queries]


def _seen_branches(train_refs: dict, seen_branches: int | None) -> dict[int, list[int]]:
    """target id -> the training branches its seen starts cycle over, by id."""
    by_target: dict[int, list[int]] = {}
    for b, (tid, _, _) in sorted(train_refs.items()):
        by_target.setdefault(tid, []).append(b)
    return {t: bs[: int(seen_branches)] if seen_branches else bs for t, bs in by_target.items()}


def seen_subset_jobs(base: dict, train_refs: dict, count: int, seed: int, seen_branches: int | None = None,
                     seen_start: str = "perturbed", **fields) -> list[PolicyJob]:
    """`count` of the evaluation's own seen jobs (the same identities, so the same starts and
    noise streams as `episode_jobs` gives them): each target's first starts, taken round-robin
    across the targets. They are a subset of the seen regime's jobs whenever
    `evaluate.seen_per_object` is at least ceil(count / targets) and the seed, `seen_branches`
    and `seen_start` are the evaluation's: the reference code's way of choosing DAgger's best
    round on (likely) test starts, which `dagger.validation = test_subset` reproduces."""
    per_target = _seen_branches(train_refs, seen_branches)
    if not per_target or count < 1:
        return []
    each = -(-int(count) // len(per_target))
    by_target = {t: episode_jobs(base, {"train": {b: train_refs[b] for b in bs}, "unseen": {}}, each, set(), [], seed,
                                 ("seen",), seen_branches=None, seen_start=seen_start, **fields)
                 for t, bs in sorted(per_target.items())}
    order = [by_target[t][k] for k in range(each) for t in sorted(by_target)]
    return order[: int(count)]


def _regime_job(base, ref_entry, branch_id, regime, identity, **fields):
    # Every evaluation flight keeps its trace, for the protocols that judge it afterwards.
    return job_for(base, ref_entry, branch_id, identity, regime=regime, randomize_dynamics=False, trace=True,
                   **fields)


def verification_jobs(base: dict, refs: dict, entries: list[dict], seed: int, **fields) -> list[PolicyJob]:
    """Jobs of `verification_starts` entries: the entry's own start, unperturbed; the
    branch's reference only fills the record (nothing is labelled in evaluation)."""
    jobs = []
    for e in entries:
        tid, _, ref = refs[e["branch_id"]]
        jobs.append(_regime_job(base, (e["target_id"], e["query"], ref), e["branch_id"], e["regime"],
                                [seed, f"eval-{e['regime']}", e["query"], e["k"]], start=tuple(e["start"].tolist()),
                                perturb=False, extra={"shortest_path_m": e["shortest_path_m"]}, **fields))
    return jobs


def verification_starts(scene, field, camera, first_branch: dict, queries, *, seed: int, search_per_object: int,
                        distractor_per_object: int, absent_per_query: int, altitude_band, clearance: float) -> list[dict]:
    """The verification regimes' starts: [{regime, target_id, query, branch_id, start, k}].
    `first_branch`: target id -> a training branch id (its reference fills the job record);
    `queries`: only these targets (None: all)."""
    from singer.learn.regimes import absent_queries, distractor_starts, free_starts, search_starts

    band = [float(x) for x in altitude_band]
    clearance = float(clearance)
    out = []
    for ti, target in enumerate(scene.targets):
        if ti not in first_branch or (queries is not None and target.query not in queries):
            continue
        for k, s in enumerate(search_starts(scene, field, camera, target, int(search_per_object),
                                            rng_for(seed, "eval-search", target.query), altitude_band=band,
                                            clearance=clearance)):
            out.append({"regime": "search", "target_id": ti, "query": target.query, "start": s, "k": k})
        for distractor in scene.distractors.get(target.query, [])[:1]:
            for k, s in enumerate(distractor_starts(scene, field, camera, target, distractor, int(distractor_per_object),
                                                    rng_for(seed, "eval-distractor", target.query),
                                                    altitude_band=band, clearance=clearance)):
                out.append({"regime": "distractor", "target_id": ti, "query": target.query, "start": s, "k": k})
    targets = sorted(first_branch)
    for qi, query in enumerate(absent_queries(scene)):
        for k, s in enumerate(free_starts(scene, field, int(absent_per_query), rng_for(seed, "eval-absent", query),
                                          altitude_band=band, clearance=clearance)):
            # The episode measures against some real object; only whether the policy declares counts.
            out.append({"regime": "absent", "target_id": targets[(qi + k) % len(targets)], "query": query,
                        "start": s, "k": k})
    for entry in out:
        entry["branch_id"] = first_branch[entry["target_id"]]
    return out


def expert_path_lengths(field, starts_by_target: dict, goals: dict, seed: int, band, clearance: float) -> dict:
    """(target id, start index) -> length (m) of the RRT* path the expert would fly from that
    start to the target's goal (SPL's shortest path); nan where no path is found."""
    from singer.expert.plan import plan_paths
    from singer.report.verification import path_length

    out = {}
    for ti, starts in sorted(starts_by_target.items()):
        positions = [np.clip(np.asarray(s)[:3], [-np.inf, -np.inf, band[0]], [np.inf, np.inf, band[1]]) for s in starts]
        paths = plan_paths(field, positions, goals[ti], seed=derive_seed(seed, "eval-spl", ti) % (2**31),
                           altitude_band=tuple(band), clearance=clearance)
        for k, path in enumerate(paths):
            out[(ti, k)] = float("nan") if path is None else path_length(path)
    return out


def with_shortest_paths(entries: list[dict], field, first_branch: dict, refs_train: dict, seed: int, band,
                        clearance: float) -> list[dict]:
    """`entries` (verification starts) with `shortest_path_m` filled in: the expert's RRT* path
    length from each findable start to its target's goal (nan for the absent regime)."""
    goals = {tid: refs_train[b][2].x[-1, :3] for tid, b in first_branch.items()}
    by_target: dict[int, list] = {}
    for e in entries:
        if e["regime"] != "absent":
            by_target.setdefault(e["target_id"], []).append(e)
    lengths = expert_path_lengths(field, {t: [e["start"] for e in es] for t, es in by_target.items()}, goals, seed,
                                  [float(x) for x in band], float(clearance))
    for t, es in by_target.items():
        for k, e in enumerate(es):
            e["shortest_path_m"] = lengths[(t, k)]
    for e in entries:
        e.setdefault("shortest_path_m", float("nan"))
    return entries


def with_reference_lengths(jobs: list[PolicyJob]) -> list[PolicyJob]:
    """Jobs whose record carries their reference's path length as the shortest path."""
    from singer.report.verification import path_length

    return [replace(job, extra={"shortest_path_m": path_length(np.asarray(job.ref_x)[:, :3])}) for job in jobs]


def seen_success(policies, regimes, successes, names) -> dict[str, float]:
    """Success rate on the seen regime of each policy in `names`, from an episodes table's
    policy, regime and success columns (0 for a policy with no seen rows)."""
    out = {}
    for name in names:
        flown = [s for p, r, s in zip(policies, regimes, successes) if p == name and r == "seen"]
        out[name] = float(np.mean(flown)) if flown else 0.0
    return out


def best_policy(success: dict[str, float], names) -> str | None:
    """The policy of `names` with the highest seen success (a tie goes to the one later in
    `names`); None when `names` is empty."""
    names = list(names)
    return max(names, key=lambda n: (success[n], names.index(n))) if names else None


class EpisodeTable:
    """The episodes table's rows (`EPISODE_COLUMNS`), appended policy by policy; the flights
    that kept their frames are collected in `logged` for the flight log."""

    def __init__(self):
        self.rows: dict[str, list] = {k: [] for k in EPISODE_COLUMNS}
        self.logged: list[tuple] = []  # (policy, perception, job, result)

    def add(self, name: str, perception: str, jobs: list[PolicyJob], results: list[dict]) -> None:
        rows = self.rows
        for i, (job, res) in enumerate(zip(jobs, results)):
            steps = int(res["decided_steps"])  # the commands up to the decision; the trace goes on
            rows["policy"].append(name)
            rows["regime"].append(job.regime)
            rows["perception"].append(perception)
            rows["query"].append(job.query)
            rows["episode"].append(i)
            rows["branch_id"].append(int(job.branch_id))
            rows["outcome"].append(res["outcome"])
            rows["success"].append(res["outcome"] == "success")
            rows["collision"].append(res["outcome"] == "collision")
            rows["final_distance_m"].append(float(res["final_distance"]))
            rows["steps"].append(steps)
            rows["traj_pos_m"].append(np.asarray(res["true_states"])[:steps, :3].astype(np.float32).reshape(-1).tolist())
            rows["declared"].append(bool(res["declared"]))
            rows["declared_at_target"].append(bool(res["declared"]) and res["outcome"] == "success")
            rows["ever_at_target"].append(bool(res["ever_at_target"]))
            rows["path_length_m"].append(float(res["path_length_m"]))
            rows["shortest_path_m"].append(float(job.extra["shortest_path_m"]))
            rows["first_in_view_s"].append(float(res["first_in_view_s"]))
            for column in TRACE_COLUMNS:
                rows[column].append(res[column])
            if job.keep_images:
                self.logged.append((name, perception, job, res))

    def __len__(self) -> int:
        return len(self.rows["policy"])

    def seen_success(self, names) -> dict[str, float]:
        """Success rate on the seen regime of each policy in `names` (0 for one with no seen rows)."""
        return seen_success(self.rows["policy"], self.rows["regime"], self.rows["success"], names)

    def columns(self) -> dict:
        """The rows as Arrow-ready columns (float32 distances and trajectories; the trace's types
        as `singer.learn.protocols` gives them)."""
        import pyarrow as pa

        out = dict(self.rows)
        out["final_distance_m"] = pa.array(out["final_distance_m"], pa.float32())
        out["traj_pos_m"] = pa.array(out["traj_pos_m"], pa.list_(pa.float32()))
        for name, kind in TRACE_LISTS.items():
            values = out[name]
            flat = np.concatenate([np.asarray(v) for v in values]) if values else np.zeros(0)
            offsets = np.concatenate([[0], np.cumsum([len(v) for v in values])]).astype(np.int32)
            out[name] = pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat.astype(kind)))
        for name, kind in TRACE_SCALARS.items():
            out[name] = pa.array(out[name], getattr(pa, "string" if kind == "string" else kind)())
        return out
