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


def test_two_jobs_with_one_identity_are_refused():
    jobs = rollout_jobs(base(), refs_for([2]), 2, "x", 0, 0, label=False)
    with pytest.raises(ValueError, match="identity"):
        group_jobs(jobs + jobs[:1], 4)
