"""The evaluation protocol: every regime's starts (held-out hard starts share the hard branches
but none of the selection's identities), and the episodes table's rows."""

import numpy as np

from singer.learn.evaluation import (EPISODE_COLUMNS, EpisodeTable, best_policy, episode_jobs, seen_success,
                                     with_reference_lengths)
from singer.learn.jobs import PerceptionPaths, PolicyPaths, WorldPaths, start_state


class Ref:
    t = np.zeros(3)
    x = np.tile(np.array([1.0, 2.0, 1.2, 0, 0, 0, 1.0, 0, 0, 0]), (3, 1))
    u = np.zeros((3, 4))


BASE = {"world": WorldPaths("a.ply", "a.yaml", "f.npz"), "perception": PerceptionPaths("learned", "a.ply", "a.yaml"),
        "policy": PolicyPaths("p.safetensors", "p.json"), "image_size": (64, 36), "sim": {},
        "augment": {"pos_m": 0.4, "vel_mps": 0.4, "quat": 0.2, "mass_frac": 0.3, "thrust_frac": 0.3}, "mpc": {}}
REFS = {"train": {b: (b // 100, f"q{b // 100}", Ref) for b in (0, 1, 2, 100, 101)},
        "unseen": {500: (0, "q0", Ref)}}
HARD = [{"branch_id": 1, "identity": [0, "failures", 1, 0]}, {"branch_id": 1, "identity": [0, "failures", 1, 3]},
        {"branch_id": 101, "identity": [0, "failures", 101, 2]}]


def test_held_out_hard_starts_share_branches_not_identities():
    jobs = episode_jobs(BASE, REFS, 2, {500}, HARD, 0, regimes=("seen", "unseen", "hard", "hard_heldout"),
                        heldout_per_branch=3)
    by_regime = {}
    for job in jobs:
        by_regime.setdefault(job.regime, []).append(job)
    assert len(by_regime["seen"]) == 2 * 2 and len(by_regime["unseen"]) == 1
    selection, heldout = by_regime["hard"], by_regime["hard_heldout"]
    assert [j.identity for j in selection] == [tuple(h["identity"]) for h in HARD]
    assert len(heldout) == 3 * 2  # three fresh starts per distinct hard branch
    assert {j.branch_id for j in heldout} == {j.branch_id for j in selection} == {1, 101}
    assert not {j.identity for j in heldout} & {j.identity for j in selection}
    assert len({j.identity for j in jobs}) == len(jobs)  # unique over every regime
    starts = [start_state(j)[0] for j in heldout + selection]
    assert len({s.tobytes() for s in starts}) == len(starts)  # each identity perturbs its own start
    assert all(j.perturb for j in heldout)
    none = episode_jobs(BASE, REFS, 1, set(), HARD, 0, regimes=("hard_heldout",), heldout_per_branch=0)
    assert none == []


def test_seen_branches_limits_seen_starts_to_each_targets_first_branches():
    """With `seen_branches`, runs trained on nested branch sets fly identical seen starts."""
    more = {**REFS["train"], 3: (0, "q0", Ref), 102: (1, "q1", Ref)}
    few = episode_jobs(BASE, REFS, 4, set(), [], 0, regimes=("seen",), seen_branches=2)
    many = episode_jobs(BASE, {"train": more, "unseen": {}}, 4, set(), [], 0, regimes=("seen",), seen_branches=2)
    assert [(j.branch_id, j.identity) for j in few] == [(j.branch_id, j.identity) for j in many]
    assert {j.branch_id for j in few} == {0, 1, 100, 101}
    everything = episode_jobs(BASE, {"train": more, "unseen": {}}, 4, set(), [], 0, regimes=("seen",))
    assert {j.branch_id for j in everything} == {0, 1, 2, 3, 100, 101, 102}



def _result(outcome: str, steps: int, declared: bool = False, flown_on: int = 0) -> dict:
    flown = steps + flown_on  # states after the decision: the trace has them, the flight's columns do not
    return {"outcome": outcome, "final_distance": 1.5, "times": np.arange(flown) * 0.05,
            "true_states": np.ones((flown, 10)), "declared": declared, "ever_at_target": outcome == "success",
            "path_length_m": 2.0, "first_in_view_s": 0.1, "decided_steps": steps,
            "trace_distance_m": np.full(flown + 1, 1.5), "trace_in_view": np.ones(flown + 1, bool),
            "trace_yaw_error_deg": np.zeros(flown + 1), "trace_clearance_m": np.ones(flown + 1),
            "trace_collision": np.arange(flown + 1) == flown if outcome == "collision" else np.zeros(flown + 1, bool),
            "trace_out_of_bounds": np.zeros(flown + 1, bool), "trace_speed_mps": np.zeros(flown + 1),
            "trace_end": "collision" if outcome == "collision" else "limit", "horizon_steps": steps,
            "reference_steps": flown, "goal_radius_m": 1.6, "success_distance_m": 2.0, "settle_steps": 20,
            "settle_speed_mps": 0.2}


def test_the_episode_table_has_a_row_per_flight_and_the_seen_success_per_policy():
    import pyarrow as pa

    jobs = with_reference_lengths(episode_jobs(BASE, REFS, 2, {500}, [], 0, regimes=("seen", "unseen")))
    assert {j.extra["shortest_path_m"] for j in jobs} == {0.0}  # Ref stands still
    table = EpisodeTable()
    seen = [j for j in jobs if j.regime == "seen"]
    table.add("bc@plain", "learned", seen, [_result("success", 3)] + [_result("collision", 2)] * (len(seen) - 1))
    table.add("dagger@plain", "learned", jobs[-1:], [_result("success", 4, declared=True, flown_on=5)])
    assert len(table) == len(seen) + 1 and tuple(table.rows) == EPISODE_COLUMNS
    assert table.seen_success(["bc@plain", "dagger@plain"]) == {"bc@plain": 1 / len(seen), "dagger@plain": 0.0}
    assert table.rows["declared_at_target"][-1] and table.rows["steps"][:2] == [3, 2]
    columns = pa.table(table.columns())
    assert columns.schema.field("traj_pos_m").type == pa.list_(pa.float32())
    assert columns.column("traj_pos_m")[0].as_py() == [1.0] * 9
    # A flight that flew on after its decision: its own columns stop at the decision, its trace does not.
    assert columns.column("steps")[-1].as_py() == 4 and len(columns.column("traj_pos_m")[-1].as_py()) == 4 * 3
    assert len(columns.column("trace_distance_m")[-1].as_py()) == 4 + 5 + 1
    assert columns.schema.field("trace_distance_m").type == pa.list_(pa.float64())
    assert columns.schema.field("trace_clearance_m").type == pa.list_(pa.float32())
    assert columns.schema.field("trace_in_view").type == pa.list_(pa.bool_())
    assert columns.schema.field("reference_steps").type == pa.int64()
    assert table.logged == []  # no job kept its frames
    assert all(j.trace for j in jobs)  # every evaluation flight keeps its trace


def test_the_best_policy_is_the_highest_seen_success_and_a_tie_goes_to_the_later_one():
    policies = ["bc@plain", "bc@plain", "dagger@plain", "dagger@plain", "bc@centroid"]
    regimes = ["seen", "unseen", "seen", "seen", "unseen"]
    success = [True, True, True, False, True]
    rates = seen_success(policies, regimes, success, ["bc@plain", "dagger@plain", "bc@centroid"])
    assert rates == {"bc@plain": 1.0, "dagger@plain": 0.5, "bc@centroid": 0.0}  # unseen rows do not count
    assert best_policy(rates, ["bc@plain", "dagger@plain", "bc@centroid"]) == "bc@plain"
    assert best_policy({"a": 0.5, "b": 0.5, "c": 0.25}, ["a", "b", "c"]) == "b"
    assert best_policy({}, []) is None


def test_exact_seen_starts_fly_the_branch_first_state_with_the_same_identities():
    perturbed = episode_jobs(BASE, REFS, 4, set(), [], 0, regimes=("seen",))
    exact = episode_jobs(BASE, REFS, 4, set(), [], 0, regimes=("seen",), seen_start="exact")
    assert [j.identity for j in exact] == [j.identity for j in perturbed]
    assert [j.branch_id for j in exact] == [j.branch_id for j in perturbed]
    for job in exact:
        start, mass, thrust = start_state(job)
        np.testing.assert_array_equal(start, Ref.x[0])
        assert (mass, thrust) == (1.0, 1.0)
    assert not any(np.array_equal(start_state(j)[0], Ref.x[0]) for j in perturbed)
    try:
        episode_jobs(BASE, REFS, 1, set(), [], 0, regimes=("seen",), seen_start="jittered")
    except ValueError as e:
        assert "seen_start" in str(e)
    else:
        raise AssertionError("an unknown seen_start must be refused")


def test_the_validation_subset_is_the_evaluations_own_first_seen_starts():
    from singer.learn.evaluation import seen_subset_jobs

    evaluation = episode_jobs(BASE, REFS, 5, set(), [], 7, regimes=("seen",), seen_branches=2, seen_start="exact")
    subset = seen_subset_jobs(BASE, REFS["train"], 3, 7, seen_branches=2, seen_start="exact")
    by_identity = {j.identity: j for j in evaluation}
    assert len(subset) == 3 and all(j.identity in by_identity for j in subset)
    for job in subset:
        twin = by_identity[job.identity]
        assert (job.branch_id, job.perturb, job.trace) == (twin.branch_id, twin.perturb, twin.trace)
    assert [j.target_id for j in subset] == [0, 1, 0]  # round-robin over the targets
    assert [j.identity[3] for j in subset] == [0, 0, 1]  # each target's first starts
    assert seen_subset_jobs(BASE, REFS["train"], 0, 7) == []
