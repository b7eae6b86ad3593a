"""The search convention when there is nothing to find (queries that name nothing in the scene).

The expert never confirms a target that does not exist, so it holds its position and turns
for the whole flight: the same hold-and-turn label (`singer.expert.search`) that an empty
heatmap gets while a present target is still out of view. A flight of `turns` full turns is
the demonstration a policy needs to stay in place and keep its arrival output low on an
absent query (the "not found" form that a policy-called timeout completes, see
`singer.report.abstention`).

Kept apart from `singer.expert.search`, which the rollout and job code import: this module is
only the search stage's, so adding it changes no other stage's key.
"""

from __future__ import annotations

import math

import numpy as np

from singer.expert.search import SearchFlight, SearchRule, hold_and_turn_reference
from singer.sim import frames


def absent_search_steps(rule: SearchRule, turns: float, rate_hz: int = frames.CONTROL_HZ) -> int:
    """Control steps of `turns` full turns at the rule's yaw rate."""
    if not (math.isfinite(turns) and turns > 0):
        raise ValueError(f"absent search turns must be positive, got {turns!r}")
    return max(1, int(math.ceil(turns * rule.full_turn_s() * rate_hz)))


def fly_absent_search(episode, mpc, rule: SearchRule, params=None) -> SearchFlight:
    """Fly `episode` to its end holding position and turning (the episode's own time limit sets
    how long); every command is the search rule's and nothing is ever confirmed. The episode
    should have no settle ending (`settle_steps=None`): hovering near some object is not an
    arrival here."""
    mpc.reset()
    commands, images = [], []
    while not episode.done:
        obs = episode.observe()
        if obs.frame is not None:
            images.append(obs.frame.rgb_uint8())
        u = mpc.command(obs.state, hold_and_turn_reference(obs.state, rule), 0.0, params)
        commands.append(u)
        episode.step(u)
    log = episode.log()
    n = len(commands)
    return SearchFlight(states=log.states, commands=np.asarray(commands).reshape(-1, frames.INPUT_DIM),
                        times=log.times, in_view=log.in_view, searching=np.ones(n, dtype=bool),
                        confirmed_at=None, outcome=episode.outcome, images=images)
