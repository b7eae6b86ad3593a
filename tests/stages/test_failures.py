"""The failure stage's judgement: which flights count as failures, and where each offline
episode ends, under the protocol the stage is told to use."""

import numpy as np
import pytest

from singer.learn.protocols import BUILTIN
from stages.failures import judged_episode, step_rewards


def _flight(n_states: int, entry: int, crash: int | None) -> dict:
    """A traced flight of n_states - 1 steps that enters the reference zone (r1 + 0.3 = 1.9 m) at
    state `entry` and, optionally, crashes at state `crash` (its last)."""
    distance = np.where(np.arange(n_states) >= entry, 1.0, 5.0)
    collision = np.zeros(n_states, bool)
    if crash is not None:
        collision[crash] = True
    steps = n_states - 1
    return {"outcome": "collision" if crash is not None else "timeout", "decided_steps": steps,
            "final_distance": 1.0, "times": np.arange(steps) / 20.0, "in_view": np.ones(steps, bool),
            "head_features": np.zeros((steps, 3), np.float32), "executed_cmds": np.zeros((steps, 4), np.float32),
            "trace_distance_m": distance, "trace_in_view": np.zeros(n_states, bool),  # never in view
            "trace_yaw_error_deg": np.full(n_states, 90.0), "trace_clearance_m": np.ones(n_states),
            "trace_collision": collision, "trace_out_of_bounds": np.zeros(n_states, bool),
            "trace_speed_mps": np.ones(n_states), "trace_end": "collision" if crash is not None else "limit",
            "horizon_steps": steps, "reference_steps": steps, "goal_radius_m": 1.6, "success_distance_m": 2.0,
            "settle_steps": 20, "settle_speed_mps": 0.2}


def test_reaching_the_zone_then_crashing_is_no_failure_for_the_reference_and_its_episode_ends_at_entry():
    flight = _flight(31, entry=12, crash=30)
    reference = judged_episode(flight, BUILTIN["reference"])
    assert reference["outcome"] == "success"
    assert len(reference["times"]) == len(reference["head_features"]) == len(reference["executed_cmds"]) == 12
    rewards, terminals = step_rewards(reference["in_view"], reference["outcome"])
    assert rewards[-1] == 1000.0 and terminals.tolist() == [False] * 11 + [True]
    paper = judged_episode(flight, BUILTIN["paper_text"])
    assert paper["outcome"] == "collision" and len(paper["times"]) == 30  # the flight as flown


def test_an_untraced_flight_keeps_its_own_outcome_and_steps_and_cannot_be_judged_by_the_reference():
    flight = {k: v for k, v in _flight(31, entry=12, crash=30).items() if not k.startswith("trace") and
              k not in ("horizon_steps", "reference_steps", "goal_radius_m", "success_distance_m", "settle_steps",
                        "settle_speed_mps")}
    paper = judged_episode(flight, BUILTIN["paper_text"])
    assert paper["outcome"] == "collision" and len(paper["times"]) == 30
    with pytest.raises(ValueError, match="trace"):
        judged_episode(flight, BUILTIN["reference"])
