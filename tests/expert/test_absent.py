"""With nothing to find, the expert holds position and turns for the configured number of turns."""

import numpy as np
import pytest

from singer.expert.absent import absent_search_steps, fly_absent_search
from singer.expert.mpc import MPCExpert
from singer.expert.search import SearchRule
from singer.sim import frames
from singer.sim.episode import Episode

START = np.array([2.0, 2.5, 1.2])


def test_steps_of_a_number_of_turns():
    rule = SearchRule(yaw_rate=0.5)
    assert absent_search_steps(rule, 1.0) == int(np.ceil(4 * np.pi * frames.CONTROL_HZ))
    assert absent_search_steps(rule, 0.5) == int(np.ceil(2 * np.pi * frames.CONTROL_HZ))
    with pytest.raises(ValueError, match="positive"):
        absent_search_steps(rule, 0.0)


@pytest.mark.parametrize("direction", [1, -1])
def test_it_holds_and_turns_past_the_target_without_confirming(world, direction):
    scene, field, camera = world
    rule = SearchRule(yaw_rate=1.0, direction=direction)
    steps = absent_search_steps(rule, 1.1)
    # Facing the object at the start: a searching expert would confirm at once; this one never does.
    episode = Episode(scene, scene.targets[0], frames.hover_state(START, 0.0), field=field, camera=camera,
                      max_steps=steps, settle_steps=None)
    assert episode.target_in_view(episode.observe().true_state)
    flight = fly_absent_search(episode, MPCExpert(horizon=20), rule)
    assert flight.outcome != "collision" and len(flight.commands) == steps
    assert flight.searching.all() and flight.confirmed_at is None
    yaw = np.unwrap(frames.quat_to_yaw(flight.states[:, 6:10]))
    assert direction * (yaw[-1] - yaw[0]) > 2 * np.pi  # past one full turn, the configured way
    drift = np.linalg.norm(flight.states[:, :3] - START, axis=1)
    assert drift.max() < 0.15
