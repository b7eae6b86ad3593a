"""Policy-flight jobs: typed records that pickle to any worker, and the batched runner.

A `PolicyJob` names everything one closed-loop episode needs (files by path, settings as
plain values, the reference it starts from) and its `identity`, from which its start
perturbation, plant factors and noise stream are drawn. `group_jobs` puts jobs into fixed
batches, a pure function of the jobs' identities (sorted, then cut every `batch_size`), and
`fly_group` flies one batch in lockstep (`singer.learn.rollout.fly_policy_batch`). So an
episode's result depends on its job and its batch, never on the worker count or executor.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from singer.learn.branches import interleaved_branches, perturbed_start, references_by_branch  # noqa: F401
from singer.learn.world import (load_expert, load_field, load_heatmap_backend, load_policy_model, load_renderer,
                                load_scene, rng_for)

RUNTIMES = ("torch", "onnx")  # `rollout.runtime`: the engine of the networks in a flight


@functools.lru_cache(maxsize=8)
def load_flight_networks(runtime: str, weights: str, config: str, perception: tuple, width: int, height: int):
    """(policy, heatmap backend) as a flight runs them on `runtime`: "torch" (the SVNet and the
    backend of `load_heatmap_backend(*perception)`) or "onnx" (both exported once per process
    and run by ONNX Runtime on one thread: `singer.policy.onnx_loop`)."""
    if runtime not in RUNTIMES:
        raise ValueError(f"unknown rollout runtime {runtime!r}; known: {', '.join(RUNTIMES)}")
    model = load_policy_model(weights, config)
    backend = load_heatmap_backend(*perception)
    if runtime == "torch":
        return model, backend
    from singer.policy.onnx_loop import OnnxPolicyNet, onnx_heatmap_backend

    return OnnxPolicyNet(model), onnx_heatmap_backend(backend, width, height)


@dataclass(frozen=True)
class WorldPaths:
    ply: str
    meta: str
    field: str


@dataclass(frozen=True)
class PerceptionPaths:
    """The arguments of `singer.learn.world.load_heatmap_backend`."""

    kind: str
    ply: str
    meta: str
    seg_weights: str | None = None
    seg_config: str | None = None
    clipseg_path: str | None = None
    embeddings: str | None = None


@dataclass(frozen=True)
class PolicyPaths:
    weights: str
    config: str


@dataclass
class PolicyJob:
    world: WorldPaths
    perception: PerceptionPaths
    policy: PolicyPaths
    image_size: tuple[int, int]          # (W, H)
    sim: dict                            # the sim config: limits, noise, success distance
    augment: dict                        # start perturbation and plant randomization ranges
    mpc: dict                            # horizon, solver of the labeling expert
    branch_id: int
    target_id: int
    query: str
    ref_t: np.ndarray
    ref_x: np.ndarray
    ref_u: np.ndarray
    identity: tuple                      # drives start, plant factors and noise; unique per job
    regime: str = ""
    perturb: bool = True                 # perturb the reference's start state
    randomize_dynamics: bool = True      # draw mass / thrust factors
    label: bool = False                  # label every visited state with the MPC expert
    beta: float = 0.0                    # probability that the expert executes a step
    beta_identity: tuple | None = None
    keep_images: bool = False
    keep_features: bool = False
    start: tuple | None = None           # a start state (10,) instead of the reference's first (search starts)
    search_rule: tuple | None = None     # (yaw_rate, direction, confirm_frames): label with the search convention
    arrival_rule: tuple | None = None    # (threshold, consecutive): the policy's declaration ends the episode
    # An evaluation flight: it flies on after its outcome is decided until the reference horizon
    # (`reference_steps`) and returns its per-state trace, so any evaluation protocol can judge it.
    trace: bool = False
    runtime: str = "torch"               # the networks' engine: torch or onnx (`rollout.runtime`)
    extra: dict = field(default_factory=dict)  # the caller's bookkeeping, carried along

    @property
    def fleet_key(self) -> tuple:
        """Jobs that may share a batch: one world, perception, policy, image size, expert and rules."""
        return (self.world, self.perception, self.policy, tuple(self.image_size), tuple(sorted(self.mpc.items())),
                self.search_rule, self.arrival_rule, self.runtime)


# ---- starts ----------------------------------------------------------------------------
def start_state(job: PolicyJob) -> tuple[np.ndarray, float, float]:
    """The episode's start state and plant mass/thrust factors, from the job's identity."""
    x0 = np.asarray(job.ref_x)[0] if job.start is None else np.asarray(job.start, dtype=np.float64)
    if not job.perturb:
        return np.array(x0, dtype=np.float64), 1.0, 1.0
    rng = rng_for(*job.identity)
    start = perturbed_start(x0, rng, job.augment)
    if job.randomize_dynamics:
        a = job.augment
        return start, 1.0 + rng.uniform(-a["mass_frac"], a["mass_frac"]), 1.0 + rng.uniform(-a["thrust_frac"], a["thrust_frac"])
    return start, 1.0, 1.0


def job_for(base: dict, ref_entry, branch_id: int, identity, **fields) -> PolicyJob:
    """A job from the shared `base` fields (world, perception, policy, image_size, sim,
    augment, mpc) and one branch's (target_id, query, Reference)."""
    target_id, query, ref = ref_entry
    return PolicyJob(**base, branch_id=int(branch_id), target_id=int(target_id), query=str(query),
                     ref_t=np.asarray(ref.t), ref_x=np.asarray(ref.x), ref_u=np.asarray(ref.u),
                     identity=tuple(identity), **fields)


def rollout_jobs(base: dict, refs: dict, count: int, tag: str, seed: int, round_index: int, label: bool,
                 **fields) -> list[PolicyJob]:
    """`count` rollouts over the branches, interleaved across objects and continuing where
    the previous round stopped (so rounds together visit every branch); identity
    (seed, tag, round, i) drives each rollout's start and dynamics."""
    branches = interleaved_branches(refs)
    offset = round_index * count
    jobs = []
    for i in range(count):
        b = branches[(offset + i) % len(branches)]
        jobs.append(job_for(base, refs[b], b, (seed, tag, round_index, i), label=label, keep_images=label,
                            beta_identity=(seed, round_index, i), **fields))
    return jobs


def search_rollout_jobs(base: dict, searches: dict, count: int, tag: str, seed: int, round_index: int, label: bool,
                        **fields) -> list[PolicyJob]:
    """`count` rollouts from the search stage's starts (target out of view), interleaved
    across objects and continuing round after round, each tracking its demo's goal
    reference once confirmed. The start is the demo's own (not perturbed: a perturbation
    could bring the target into view)."""
    refs = {b: (tid, q, ref) for b, (tid, q, ref, _) in searches.items()}
    order = interleaved_branches(refs)
    offset = round_index * count
    jobs = []
    for i in range(count):
        b = order[(offset + i) % len(order)]
        jobs.append(job_for(base, refs[b], b, (seed, tag, round_index, i), label=label, keep_images=label,
                            beta_identity=(seed, round_index, 10_000 + i), start=tuple(searches[b][3].tolist()),
                            perturb=False, **fields))
    return jobs


# ---- batching ----------------------------------------------------------------------------
def _identity_key(job: PolicyJob) -> str:
    return json.dumps([str(p) for p in job.identity], separators=(",", ":"))


def group_jobs(jobs: list[PolicyJob], batch_size: int) -> tuple[list[list[PolicyJob]], list[list[int]]]:
    """Fixed batches: per fleet (world, perception, policy, image size), the jobs sorted by
    identity and cut every `batch_size`. Returns the batches and each batch's job indices."""
    if int(batch_size) < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    keys = [_identity_key(j) for j in jobs]
    if len(set(keys)) != len(keys):
        raise ValueError("two policy jobs share one identity: their episodes would be identical")
    fleets: dict[tuple, list[int]] = {}
    for i, job in enumerate(jobs):
        fleets.setdefault(job.fleet_key, []).append(i)
    groups: list[list[int]] = []
    for indices in fleets.values():
        ordered = sorted(indices, key=lambda i: keys[i])
        groups += [ordered[k:k + batch_size] for k in range(0, len(ordered), batch_size)]
    groups.sort(key=lambda g: keys[g[0]])
    return [[jobs[i] for i in g] for g in groups], groups


def longest_first(groups: list[list[PolicyJob]]) -> list[int]:
    """Indices of the batches, the one with the most step budget (sum of its episodes' time
    limits) first, ties in the given order: the order to hand batches to a pool so the last
    ones to start are the short ones (less idle time at the end). Only the schedule: a
    batch's results do not depend on when it runs."""
    budget = [sum(step_limit(job) for job in group) for group in groups]
    return sorted(range(len(groups)), key=lambda i: (-budget[i], i))


def ungroup(results: list[list[Any]], groups: list[list[int]]) -> list[Any]:
    """Per-batch results back in the jobs' original order."""
    out: list[Any] = [None] * sum(len(g) for g in groups)
    for indices, batch in zip(groups, results):
        for i, res in zip(indices, batch):
            out[i] = res
    return out


def fly_group(jobs: list[PolicyJob]) -> list[dict]:
    """Fly one batch in lockstep on one torch and one numba thread, whichever process runs it."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _fly_group(jobs)
    finally:
        torch.set_num_threads(previous)


def step_limit(job: PolicyJob) -> int:
    """The job's episode time limit in control steps: the reference's length with a margin,
    or the whole limit from a search start (the turn comes before the reference)."""
    from singer.sim import frames

    whole = float(job.sim["max_time_s"]) * frames.CONTROL_HZ
    if job.start is not None:
        return int(whole)
    n = len(job.ref_t)
    return int(min(whole, max(n * 1.5, n + 40)))


def reference_steps(job: PolicyJob) -> int:
    """The horizon of the code that made the paper's numbers, in control steps: the branch's
    own duration t0..tf (the reference's first to last sample, the hover pad included) rounded
    to whole seconds as FiGS rounds it (numpy's round, half to even). From a search start no
    branch fixes a duration: the job's own time limit.

    It never exceeds `step_limit` unless `sim.max_time_s` caps that: rounding adds at most
    0.5 s (10 steps) to the duration and the margin adds at least 40 steps (2 s). A capped
    flight flies on to it (`episode_for`)."""
    from singer.sim import frames

    if job.start is not None:
        return step_limit(job)
    t = np.asarray(job.ref_t, dtype=np.float64)
    return int(np.round(t[-1] - t[0])) * frames.CONTROL_HZ


def episode_for(job: PolicyJob, scene, field, camera, start, plant):
    """The job's episode: its time limit (the reference's length with a margin, or the whole
    limit from a search start), noise stream and ending rules. A job with an arrival rule ends
    when its policy declares, so the outside settle ending is off for it. An evaluation job
    (`trace`) flies on after its decision until the reference horizon, so that horizon's
    judgement is exact whatever ended the flight before (a settle inside 2 m may precede
    the reference code's first entry within r1 + 0.3 m, which is 1.9 m around two of the
    room's targets)."""
    from singer.sim import frames
    from singer.sim.episode import Episode

    sim = job.sim
    return Episode(scene, scene.targets[job.target_id], start, field=field, camera=camera,
                   params=plant, max_steps=step_limit(job), rng=rng_for(*job.identity, "noise"),
                   sensor_noise_std=float(sim["sensor_noise_std"]), model_noise_std=float(sim["model_noise_std"]),
                   success_distance=float(sim["success_distance_m"]), collision_radius=float(sim["collision_radius_m"]),
                   settle_steps=None if job.arrival_rule is not None else frames.CONTROL_HZ,
                   min_steps=reference_steps(job) if job.trace else 0)


def _fly_group(jobs: list[PolicyJob]) -> list[dict]:
    from singer.expert.reference import Reference
    from singer.learn.rollout import fly_policy_batch
    from singer.sim.dynamics import QuadParams

    if len({job.fleet_key for job in jobs}) != 1:
        raise ValueError("fly_group: a batch must share world, perception, policy, image size and expert settings")
    first = jobs[0]
    world = first.world
    scene = load_scene(world.ply, world.meta)
    field = load_field(world.field)
    width, height = first.image_size
    renderer = load_renderer(world.ply, world.meta, int(width), int(height))
    p = first.perception
    model, backend = load_flight_networks(first.runtime, first.policy.weights, first.policy.config,
                                          (p.kind, p.ply, p.meta, p.seg_weights, p.seg_config, p.clipseg_path,
                                           p.embeddings), int(width), int(height))
    episodes, references, plants, executes, factors = [], [], [], [], []
    for job in jobs:
        ref = Reference(t=np.asarray(job.ref_t), x=np.asarray(job.ref_x), u=np.asarray(job.ref_u))
        start, mass_factor, thrust_factor = start_state(job)
        plant = QuadParams(mass_factor=mass_factor, thrust_factor=thrust_factor)
        episodes.append(episode_for(job, scene, field, renderer.camera, start, plant))
        references.append(ref if job.label else None)
        plants.append(plant)
        factors.append((mass_factor, thrust_factor))
        executes.append(_beta_rule(job))
    expert = None
    if any(job.label for job in jobs):
        expert = load_expert(int(first.mpc["horizon"]), str(first.mpc["solver"]))
    search_rule = arrival_rule = None
    if first.search_rule is not None:
        from singer.expert.search import SearchRule

        search_rule = SearchRule(*first.search_rule)
    if first.arrival_rule is not None:
        from singer.policy.arrival import ArrivalRule

        arrival_rule = ArrivalRule(*first.arrival_rule)
    logs = fly_policy_batch(episodes, model, backend, [job.query for job in jobs], renderer=renderer, expert=expert,
                            references=references, expert_params=plants, expert_executes=executes,
                            keep_images=[job.keep_images for job in jobs],
                            keep_features=[job.keep_features for job in jobs],
                            search_rule=search_rule, arrival_rule=arrival_rule,
                            traces=any(job.trace for job in jobs))
    from singer.policy.arrival import arrival_labels

    out = []
    for job, log, episode, (mass_factor, thrust_factor) in zip(jobs, logs, episodes, factors):
        arrays = log.arrays()
        arrays.update(outcome=log.outcome, final_distance=log.final_distance, mass_factor=mass_factor,
                      thrust_factor=thrust_factor, declared=log.declared, declared_step=log.declared_step,
                      first_in_view_s=log.first_in_view_s, ever_at_target=log.ever_at_target,
                      path_length_m=log.path_length_m, decided_steps=log.decided_steps,
                      # What the expert's label would be at every visited state (dagger@verify learns it).
                      arrival_label=arrival_labels(arrays["true_states"], episode.centroid, arrays["state_in_view"],
                                                   episode.success_distance, episode.settle_speed))
        if job.trace:
            from singer.learn.protocols import trace_columns

            arrays.update(trace_columns(log.trace, reference_steps(job), float(episode.target.r1)))
        out.append(arrays)
    return out


def _beta_rule(job: PolicyJob):
    if not job.label or job.beta <= 0:
        return None
    from singer.learn.dagger import expert_executes

    seed, rnd, ep = job.beta_identity
    beta = float(job.beta)
    return lambda step: expert_executes(beta, seed, rnd, ep, step)
