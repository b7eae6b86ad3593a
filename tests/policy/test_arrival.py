"""The arrival label and the declaration rule on constructed episodes."""

import numpy as np
import pytest

from singer.policy.arrival import ArrivalDeclaration, ArrivalRule, arrival_labels, declaration_steps
from singer.sim import frames

CENTROID = np.array([5.0, 0.0, 1.0])


def _states(xs, speeds):
    s = np.zeros((len(xs), frames.STATE_DIM))
    s[:, 0], s[:, 2], s[:, 3], s[:, 6] = xs, 1.0, speeds, 1.0
    return s


def test_label_needs_distance_view_and_low_speed():
    # 4.0 m away; inside 2 m but fast; inside, slow, not in view; inside, slow, in view; exactly at 2 m.
    states = _states([1.0, 3.5, 3.5, 3.5, 3.0], [0.0, 0.5, 0.1, 0.1, 0.0])
    in_view = [True, True, False, True, True]
    labels = arrival_labels(states, CENTROID, in_view, success_distance=2.0, settle_speed=0.2)
    assert labels.tolist() == [0.0, 0.0, 0.0, 1.0, 1.0]
    assert labels.dtype == np.float32
    with pytest.raises(ValueError, match="in_view"):
        arrival_labels(states, CENTROID, in_view[:-1], 2.0, 0.2)


def test_declaration_needs_consecutive_steps_above_threshold():
    rule = ArrivalRule(threshold=0.6, consecutive=3)
    p = [0.7, 0.9, 0.5, 0.61, 0.8, 0.99, 0.2]
    assert declaration_steps(p, rule) == 5
    assert declaration_steps([0.6] * 10, rule) is None  # not above the threshold
    batch = ArrivalDeclaration(rule, rows=3)
    declared = [batch.update([p[k], 0.0, 0.9], [0, 1, 2]).tolist() for k in range(4)]
    assert declared == [[], [], [2], [2]]
    batch.reset(2)
    assert batch.update([0.9], [2]).tolist() == []


@pytest.mark.parametrize("bad", [dict(threshold=0.0), dict(threshold=1.0), dict(consecutive=0)])
def test_rule_rejects_bad_settings(bad):
    with pytest.raises(ValueError):
        ArrivalRule(**bad)
