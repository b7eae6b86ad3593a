from stages.dagger import interleaved_branches, rollout_jobs


def refs_for(counts):
    refs = {}
    for target, n in enumerate(counts):
        for k in range(n):
            refs[target * 10_000 + k] = (target, f"q{target}", None)
    return refs


def test_branches_alternate_over_objects():
    order = interleaved_branches(refs_for([3, 2, 3]))
    assert order == [0, 10000, 20000, 1, 10001, 20001, 2, 20002]


def test_rounds_continue_over_the_branches_and_cover_every_object():
    class Ref:
        t = x = u = None

    refs = {b: (t, q, Ref) for b, (t, q, _) in refs_for([4, 4, 4]).items()}
    first = [j["branch_id"] for j in rollout_jobs({}, refs, 6, "dagger", 0, 1, label=True)]
    second = [j["branch_id"] for j in rollout_jobs({}, refs, 6, "dagger", 0, 2, label=True)]
    assert {b // 10_000 for b in first} == {0, 1, 2}
    assert set(first).isdisjoint(second) and len(set(first) | set(second)) == 12
