"""Flying several policies' jobs through one pool map: each list batched on its own (the same
batches as flying it alone), batches handed out longest first, results back per list."""

from dataclasses import replace
from types import SimpleNamespace

import numpy as np

from singer.learn.jobs import PerceptionPaths, PolicyPaths, WorldPaths, group_jobs, longest_first, rollout_jobs
from stages.flights import fly, fly_many


def refs(n, length=20):
    ref = SimpleNamespace(t=np.zeros(length), x=np.zeros((length, 10)), u=np.zeros((length, 4)))
    return {k: (0, "green clock", ref) for k in range(n)}


def base(policy):
    return {"world": WorldPaths("a.ply", "a.yaml", "f.npz"), "perception": PerceptionPaths("learned", "a.ply", "a.yaml"),
            "policy": PolicyPaths(f"{policy}.safetensors", f"{policy}.json"), "image_size": (64, 36),
            "sim": {"max_time_s": 24.0}, "augment": {}, "mpc": {}}


class RecordingContext:
    """ctx.map that "flies" a batch by naming its jobs, and remembers the batches it got."""

    def __init__(self):
        self.cfg = SimpleNamespace(rollout=SimpleNamespace(batch_size=4))
        self.calls = []

    def map(self, fn, items, desc=None):
        self.calls.append(items)
        return [[(job.policy.weights, job.identity, len(batch)) for job in batch] for batch in items]


def test_each_list_gets_the_batches_and_results_it_gets_alone():
    a = rollout_jobs(base("a"), refs(6), 6, "x", 0, 0, label=False)
    # Same identities, and a policy flown twice (two lists): never merged into shared batches.
    b = rollout_jobs(base("b"), refs(6), 6, "x", 0, 0, label=False)
    a_again = rollout_jobs(base("a"), refs(3), 3, "y", 0, 0, label=False)
    ctx = RecordingContext()
    together = fly_many(ctx, [a, b, [], a_again], "test", batch_size=4)
    assert len(ctx.calls) == 1 and len(ctx.calls[0]) == 2 + 2 + 1
    alone = [fly(RecordingContext(), jobs, "test", batch_size=4) for jobs in (a, b, [], a_again)]
    assert together == alone
    assert [r[1] for r in together[0]] == [j.identity for j in a]  # job order
    assert [r[2] for r in together[3]] == [3, 3, 3]  # a_again's own batch, not topped up from a


def test_batches_go_to_the_pool_longest_first():
    short = rollout_jobs(base("a"), refs(5, length=20), 5, "x", 0, 0, label=False)
    long = rollout_jobs(base("b"), refs(5, length=200), 5, "x", 0, 0, label=False)
    ctx = RecordingContext()
    fly_many(ctx, [short, long], "test", batch_size=4)
    sent = ctx.calls[0]
    assert [(batch[0].policy.weights, len(batch)) for batch in sent] == [
        ("b.safetensors", 4), ("b.safetensors", 1), ("a.safetensors", 4), ("a.safetensors", 1)]
    groups = group_jobs(short, 4)[0] + group_jobs(long, 4)[0]
    budget = [sum(min(480, max(len(j.ref_t) * 1.5, len(j.ref_t) + 40)) for j in g) for g in groups]
    order = longest_first(groups)
    assert [budget[i] for i in order] == sorted(budget, reverse=True)
    # A search start flies the whole time limit (24 s at 20 Hz), whatever its reference's length.
    searching = [replace(j, start=tuple(np.zeros(10))) for j in short[:1]]
    assert longest_first([short[1:2], searching]) == [1, 0]
