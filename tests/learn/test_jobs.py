"""Policy-flight job records: branch order, round continuation, fixed batches."""

import numpy as np
import pytest

from singer.learn.jobs import (PerceptionPaths, PolicyPaths, WorldPaths, group_jobs, interleaved_branches,
                               rollout_jobs, ungroup)


class Ref:
    t = np.zeros(3)
    x = np.zeros((3, 10))
    u = np.zeros((3, 4))


def refs_for(counts):
    refs = {}
    for target, n in enumerate(counts):
        for k in range(n):
            refs[target * 10_000 + k] = (target, f"q{target}", Ref)
    return refs


def base(policy="p"):
    return {"world": WorldPaths("a.ply", "a.yaml", "f.npz"), "perception": PerceptionPaths("learned", "a.ply", "a.yaml"),
            "policy": PolicyPaths(f"{policy}.safetensors", f"{policy}.json"), "image_size": (64, 36),
            "sim": {}, "augment": {}, "mpc": {}}


def test_branches_alternate_over_objects():
    order = interleaved_branches(refs_for([3, 2, 3]))
    assert order == [0, 10000, 20000, 1, 10001, 20001, 2, 20002]


def test_rounds_continue_over_the_branches_and_cover_every_object():
    refs = refs_for([4, 4, 4])
    first = [j.branch_id for j in rollout_jobs(base(), refs, 6, "dagger", 0, 1, label=True)]
    second = [j.branch_id for j in rollout_jobs(base(), refs, 6, "dagger", 0, 2, label=True)]
    assert {b // 10_000 for b in first} == {0, 1, 2}
    assert set(first).isdisjoint(second) and len(set(first) | set(second)) == 12


def test_batches_are_a_function_of_identity_not_of_job_order():
    jobs = rollout_jobs(base(), refs_for([5, 5]), 10, "eval", 0, 0, label=False)
    groups, indices = group_jobs(jobs, 4)
    assert [len(g) for g in groups] == [4, 4, 2]
    shuffled = [jobs[i] for i in np.random.default_rng(1).permutation(len(jobs))]
    groups2, _ = group_jobs(shuffled, 4)
    assert [[j.identity for j in g] for g in groups] == [[j.identity for j in g] for g in groups2]
    # Results come back in the jobs' own order.
    results = [[j.identity for j in g] for g in groups]
    assert ungroup(results, indices) == [j.identity for j in jobs]


def test_jobs_of_different_policies_never_share_a_batch():
    refs = refs_for([3])
    jobs = rollout_jobs(base("a"), refs, 3, "x", 0, 0, label=False) + rollout_jobs(base("b"), refs, 3, "y", 0, 0,
                                                                                       label=False)
    groups, _ = group_jobs(jobs, 8)
    assert sorted(len(g) for g in groups) == [3, 3]
    assert all(len({j.policy for j in g}) == 1 for g in groups)


def test_jobs_flown_on_different_runtimes_never_share_a_batch():
    refs = refs_for([3])
    jobs = rollout_jobs(base(), refs, 3, "x", 0, 0, label=False) + rollout_jobs(
        {**base(), "runtime": "onnx"}, refs, 3, "y", 0, 0, label=False)
    groups, _ = group_jobs(jobs, 8)
    assert sorted(len(g) for g in groups) == [3, 3]
    assert all(len({j.runtime for j in g}) == 1 for g in groups)


def test_two_jobs_with_one_identity_are_refused():
    jobs = rollout_jobs(base(), refs_for([2]), 2, "x", 0, 0, label=False)
    with pytest.raises(ValueError, match="identity"):
        group_jobs(jobs + jobs[:1], 4)



def test_a_declaring_policy_ends_its_own_flight_not_the_settle_rule():
    """Jobs with an arrival rule fly episodes without the outside settle ending (a verify
    policy hovering at the goal without declaring is a missed arrival, not an early end);
    search starts get the whole time limit."""
    from dataclasses import replace

    from singer.expert.reference import Reference
    from singer.learn.jobs import episode_for
    from singer.sim import frames
    from singer.sim.camera import Camera
    from singer.sim.collision import DistanceField
    from singer.sim.dynamics import QuadParams
    from singer.sim.room import build_room

    scene = build_room(0, density=0.3)
    field = DistanceField.from_scene(scene)
    hover = frames.hover_state(np.asarray(scene.start_regions["seen"]).mean(axis=0))
    ref = Reference(t=np.arange(40) * 0.05, x=np.tile(hover, (40, 1)), u=np.zeros((40, 4)))
    sim = {"max_time_s": 12.0, "sensor_noise_std": 0.0, "model_noise_std": 0.0, "success_distance_m": 2.0,
           "collision_radius_m": 0.15}
    job = rollout_jobs({**base(), "sim": sim}, {0: (0, "green clock", ref)}, 1, "t", 0, 0, label=False)[0]
    start = hover
    plain = episode_for(job, scene, field, Camera.scaled(32, 24), start, QuadParams())
    declaring = episode_for(replace(job, arrival_rule=(0.5, 5)), scene, field, Camera.scaled(32, 24), start,
                            QuadParams())
    assert plain.settle_steps == frames.CONTROL_HZ and declaring.settle_steps is None
    searching = episode_for(replace(job, start=tuple(start)), scene, field, Camera.scaled(32, 24), start,
                            QuadParams())
    assert searching.max_steps == int(job.sim["max_time_s"] * 20) >= plain.max_steps


def test_the_reference_horizon_is_the_branch_duration_rounded_and_fits_in_every_uncapped_flight():
    """FiGS rounds tf - t0 to whole seconds (numpy: half to even) and flies that many control
    steps; rounding adds at most 10 steps, the margin at least 40, so only the time cap can
    make the paper-text limit the shorter one: such a flight flies on (min_steps)."""
    from dataclasses import replace

    from singer.expert.reference import Reference
    from singer.learn.jobs import reference_steps, step_limit

    def job_of(samples, max_time_s=1e6):
        ref = Reference(t=np.arange(samples) * 0.05, x=np.zeros((samples, 10)), u=np.zeros((samples, 4)))
        sim = {"max_time_s": max_time_s}
        return rollout_jobs({**base(), "sim": sim}, {0: (0, "q", ref)}, 1, "t", 0, 0, label=False)[0]

    assert reference_steps(job_of(51)) == 40       # 2.5 s rounds to 2 s (half to even)
    assert reference_steps(job_of(71)) == 80       # 3.5 s rounds to 4 s
    assert reference_steps(job_of(60)) == 60       # 2.95 s -> 3 s: more than the 59 steps of the reference
    for samples in range(2, 1200):
        job = job_of(samples)
        assert reference_steps(job) <= samples + 9 < step_limit(job)
    capped = job_of(500, max_time_s=24.0)          # 24.95 s -> 25 s, above the 24 s cap
    assert reference_steps(capped) == 500 > step_limit(capped) == 480
    searching = replace(job_of(500, max_time_s=24.0), start=tuple(np.zeros(10)))
    assert reference_steps(searching) == step_limit(searching) == 480  # no branch duration from a search start


def test_an_evaluation_flight_flies_on_to_the_reference_horizon():
    from dataclasses import replace

    from singer.expert.reference import Reference
    from singer.learn.jobs import episode_for
    from singer.sim import frames
    from singer.sim.camera import Camera
    from singer.sim.collision import DistanceField
    from singer.sim.dynamics import QuadParams
    from singer.sim.room import build_room

    scene = build_room(0, density=0.3)
    field = DistanceField.from_scene(scene)
    hover = frames.hover_state(np.asarray(scene.start_regions["seen"]).mean(axis=0))
    ref = Reference(t=np.arange(41) * 0.05, x=np.tile(hover, (41, 1)), u=np.zeros((41, 4)))
    sim = {"max_time_s": 12.0, "sensor_noise_std": 0.0, "model_noise_std": 0.0, "success_distance_m": 2.0,
           "collision_radius_m": 0.15}
    job = rollout_jobs({**base(), "sim": sim}, {0: (0, "green clock", ref)}, 1, "t", 0, 0, label=False)[0]
    camera = Camera.scaled(32, 24)
    assert episode_for(job, scene, field, camera, hover, QuadParams()).min_steps == 0  # training: as before
    flown = episode_for(replace(job, trace=True), scene, field, camera, hover, QuadParams())
    assert flown.min_steps == 40 and flown.max_steps == 81
