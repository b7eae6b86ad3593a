"""singer.deploy's history buffer is singer.policy.history's, bit for bit."""

import numpy as np
import pytest

from singer.deploy.errors import PilotError
from singer.deploy.history import FRAME_DIM, FRAME_LAYOUT, HistoryBuffer
from singer.policy import history as original
from singer.sim.frames import quat_normalize


def _buffer():
    return HistoryBuffer(frames=original.HISTORY_FRAMES, nominal_dt=original.NOMINAL_DT,
                         hover_command=original.HOVER_COMMAND)


def _flight(rng, n):
    states = np.zeros((n, 10))
    states[:, :6] = np.cumsum(rng.normal(0, 0.1, (n, 6)), axis=0)
    q = np.cumsum(rng.normal(0, 0.2, (n, 4)), axis=0) + np.array([3.0, 0, 0, 0])
    q[::7] *= -1  # the sign flips a quaternion can take without the rotation changing
    states[:, 6:] = quat_normalize(q)
    times = np.cumsum(rng.uniform(0.04, 0.06, n)) + 1.5
    commands = np.column_stack([rng.uniform(0, 1, n), rng.uniform(-5, 5, (n, 3))])
    return times, states, commands


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_online_features_equal_the_originals_bit_for_bit(seed):
    times, states, commands = _flight(np.random.default_rng(seed), 40)
    ours, theirs = _buffer(), original.HistoryBuffer()
    ours.reset(states[0], times[0])
    theirs.reset(states[0], times[0])
    for k in range(len(times)):
        if k:
            ours.push(times[k], states[k], commands[k - 1])
            theirs.push(times[k], states[k], commands[k - 1])
        f = ours.features()
        assert f.dtype == np.float32 and f.shape == (original.HISTORY_DIM,)
        np.testing.assert_array_equal(f, theirs.features())
        # and the offline features training computed from the logged flight
        np.testing.assert_array_equal(f, original.history_features(times, states, commands, k))


def test_layout_matches_the_frame_the_original_builds():
    assert FRAME_DIM == original.FRAME_DIM == sum(size for _, size in FRAME_LAYOUT)
    b = _buffer()
    s = np.zeros(10)
    s[3:6] = (1.0, 2.0, 3.0)
    s[6] = 1.0
    b.reset(s, 0.0)
    np.testing.assert_array_equal(b.features()[:FRAME_DIM],
                                  np.concatenate([[original.NOMINAL_DT], [1, 2, 3], [0, 0, 0], [1, 0, 0, 0],
                                                  original.HOVER_COMMAND]).astype(np.float32))


def test_bad_input():
    b = _buffer()
    with pytest.raises(RuntimeError, match="reset"):
        b.features()
    s = np.zeros(10)
    s[6] = 1.0
    b.reset(s, 1.0)
    with pytest.raises(PilotError, match="time must increase"):
        b.push(1.0, s, [0.4, 0, 0, 0])
    with pytest.raises(PilotError, match="shape"):
        b.push(1.1, s[:9], [0.4, 0, 0, 0])
    with pytest.raises(PilotError, match="NaN"):
        b.push(1.1, s, [np.nan, 0, 0, 0])
