"""The search convention: out of view, the expert holds altitude and turns in the configured
direction; once it has seen the target for a few frames it plans with RRT* and arrives."""

import numpy as np
import pytest

from singer.expert.mpc import MPCExpert
from singer.expert.search import (SearchingExpert, SearchPhase, SearchRule, fly_searching_expert,
                                  hold_and_turn_reference, rrt_planner)
from singer.sim import frames
from singer.sim.episode import Episode

CENTROID = np.array([4.5, 2.5, 1.2])  # as the `world` fixture (conftest.py)
START = np.array([2.0, 2.5, 1.2])
GOAL = np.array([3.3, 2.5, 1.2])


@pytest.fixture(scope="module")
def mpc():
    return MPCExpert(horizon=20)


def _fly(world, mpc, direction, start_yaw=np.pi):
    scene, field, camera = world
    rule = SearchRule(yaw_rate=0.8, direction=direction, confirm_frames=3)
    plan = rrt_planner(field, GOAL, CENTROID, seed=3, altitude_band=(1.0, 1.4), clearance=0.3, speed=1.0, hover_s=2.0)
    expert = SearchingExpert(mpc, rule, plan=plan)
    episode = Episode(scene, scene.targets[0], frames.hover_state(START, start_yaw), field=field, camera=camera,
                      max_steps=400)
    assert not episode.target_in_view(episode.observe().true_state)  # the target is behind the drone
    return fly_searching_expert(episode, expert), rule


@pytest.mark.parametrize("direction", [1, -1])
def test_search_turns_the_configured_way_then_arrives(world, mpc, direction):
    flight, rule = _fly(world, mpc, direction)
    yaw = np.unwrap(frames.quat_to_yaw(flight.states[:, 6:10]))
    searching = np.flatnonzero(flight.searching)
    assert searching[0] == 0 and flight.confirmed_at is not None
    turned = yaw[searching[-1] + 1] - yaw[0]
    # It turned the configured way, by less than a full turn (the target lies behind it).
    assert np.sign(turned) == direction and 0.5 < abs(turned) < 2 * np.pi
    # ... holding its position and altitude meanwhile.
    drift = np.linalg.norm(flight.states[: searching[-1] + 1, :3] - START, axis=1).max()
    assert drift < 0.15
    # Searching stops only after confirm_frames steps in view, and never resumes.
    k = searching[-1] + 1
    assert flight.in_view[k - rule.confirm_frames + 1: k + 1].all()
    assert not flight.searching[k:].any()
    assert flight.outcome == "success"
    assert np.linalg.norm(flight.states[-1, :3] - CENTROID) <= 2.0


def test_search_label_depends_on_the_state_alone(mpc):
    # The hold-and-turn reference is a function of the state: the same state, the same window.
    state = frames.hover_state([1.0, 2.0, 1.1], 0.3)
    rule = SearchRule(yaw_rate=0.5, direction=-1)
    a, b = hold_and_turn_reference(state, rule), hold_and_turn_reference(state.copy(), rule)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_allclose(a.x[:, :3], np.tile(state[:3], (len(a), 1)))
    np.testing.assert_allclose(np.diff(np.unwrap(frames.quat_to_yaw(a.x[:, 6:10]))), -0.5 / frames.CONTROL_HZ)
    assert (a.u[:, 3] == -0.5).all() and np.allclose(a.u[:, 0], frames.HOVER_THRUST)


def test_phase_needs_consecutive_frames():
    phase = SearchPhase(SearchRule(confirm_frames=3))
    seen = [True, True, False, True, True, True, False]
    events = [phase.update(v, 0.05 * k) for k, v in enumerate(seen)]
    assert events == [False, False, False, False, False, True, False]
    assert phase.confirmed_at == pytest.approx(0.25) and not phase.searching


@pytest.mark.parametrize("bad", [dict(yaw_rate=0.0), dict(yaw_rate=9.0), dict(direction=0), dict(confirm_frames=0)])
def test_rule_rejects_bad_settings(bad):
    with pytest.raises(ValueError):
        SearchRule(**bad)


def test_a_flight_that_starts_with_the_target_in_view_never_searches(world, mpc):
    scene, field, camera = world
    plan = rrt_planner(field, GOAL, CENTROID, seed=3, altitude_band=(1.0, 1.4), clearance=0.3, speed=1.0, hover_s=2.0)
    expert = SearchingExpert(mpc, SearchRule(confirm_frames=3), plan=plan)
    episode = Episode(scene, scene.targets[0], frames.hover_state(START, 0.0), field=field, camera=camera,
                      max_steps=200)
    flight = fly_searching_expert(episode, expert)
    assert flight.confirmed_at == 0.0 and not flight.searching.any()
    assert flight.outcome == "success"
    phase = SearchPhase(SearchRule())
    phase.reset(True, 1.5)
    assert not phase.searching and phase.confirmed_at == 1.5
