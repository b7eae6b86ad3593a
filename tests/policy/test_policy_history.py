import numpy as np
import pytest

from singer.policy.history import (
    FRAME_DIM, HISTORY_DIM, HISTORY_FRAMES, HOVER_COMMAND, NOMINAL_DT, HistoryBuffer, history_features,
    history_features_all,
)
from singer.sim.frames import quat_mul, quat_normalize, yaw_to_quat


def _trajectory(n=12, seed=0):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.04, 0.06, n)) - 0.05
    states = np.zeros((n, 10))
    states[:, 0:3] = rng.normal(size=(n, 3))
    states[:, 3:6] = rng.normal(size=(n, 3))
    states[:, 6:10] = quat_normalize(rng.normal(size=(n, 4)))
    cmds = np.column_stack([rng.uniform(0, 1, n), rng.uniform(-5, 5, (n, 3))])
    return t, states, cmds


def test_dimensions():
    assert HISTORY_FRAMES == 5 and HISTORY_DIM == 75 and FRAME_DIM == 15


def test_online_buffer_and_offline_function_agree_exactly():
    t, states, cmds = _trajectory()
    buf = HistoryBuffer()
    buf.reset(states[0], t[0])
    np.testing.assert_array_equal(buf.features(), history_features(t, states, cmds, 0))
    for i in range(1, len(t)):
        buf.push(t[i], states[i], cmds[i - 1])
        f = buf.features()
        assert f.dtype == np.float32 and f.shape == (75,)
        np.testing.assert_array_equal(f, history_features(t, states, cmds, i))
    np.testing.assert_array_equal(history_features_all(t, states, cmds)[-1], buf.features())


def test_frame_contents():
    t, states, cmds = _trajectory()
    i = 7
    f = history_features(t, states, cmds, i).reshape(5, 15)
    newest = f[-1]
    assert newest[0] == pytest.approx(t[i] - t[i - 1], rel=1e-6)
    np.testing.assert_allclose(newest[1:4], states[i, 3:6], rtol=1e-6)
    np.testing.assert_allclose(newest[4:7], states[i, 3:6] - states[i - 1, 3:6], rtol=1e-5, atol=1e-6)
    # relative rotation composes back: q_prev * rel = q (up to sign)
    back = quat_mul(states[i - 1, 6:10], newest[7:11].astype(np.float64))
    assert abs(abs(np.dot(back, states[i, 6:10])) - 1) < 1e-6
    assert newest[7] >= 0
    np.testing.assert_allclose(newest[11:15], cmds[i - 1], rtol=1e-6)
    # oldest frame is step i - 4
    np.testing.assert_allclose(f[0, 11:15], cmds[i - 5], rtol=1e-6)


def test_start_is_steady_flight_and_current_command_never_leaks():
    t, states, cmds = _trajectory()
    f0 = history_features(t, states, cmds, 0).reshape(5, 15)
    for row in f0:
        assert row[0] == pytest.approx(NOMINAL_DT)
        np.testing.assert_allclose(row[1:4], states[0, 3:6], rtol=1e-6)
        np.testing.assert_array_equal(row[4:7], 0)
        np.testing.assert_array_equal(row[7:11], [1, 0, 0, 0])
        np.testing.assert_allclose(row[11:15], HOVER_COMMAND, rtol=1e-6)
    f2 = history_features(t, states, cmds, 2).reshape(5, 15)
    np.testing.assert_array_equal(f2[:2], f0[:2])  # still padded before the start
    changed = cmds.copy()
    changed[5:] += 1.0
    np.testing.assert_array_equal(history_features(t, states, cmds, 5), history_features(t, states, changed, 5))


def test_relative_quaternion_of_a_known_yaw_step():
    t = np.array([0.0, 0.05])
    states = np.zeros((2, 10))
    states[0, 6:10] = yaw_to_quat(0.3)
    states[1, 6:10] = -yaw_to_quat(0.5)  # the same rotation, flipped sign
    f = history_features(t, states, np.zeros((1, 4)), 1).reshape(5, 15)
    np.testing.assert_allclose(f[-1, 7:11], yaw_to_quat(0.2), atol=1e-7)


def test_bad_input_is_named():
    t, states, cmds = _trajectory()
    with pytest.raises(ValueError, match="index"):
        history_features(t, states, cmds, len(t))
    buf = HistoryBuffer()
    with pytest.raises(RuntimeError, match="reset"):
        buf.push(0.1, states[1], cmds[0])
    buf.reset(states[0], t[0])
    with pytest.raises(ValueError, match="time must increase"):
        buf.push(t[0], states[1], cmds[0])
    with pytest.raises(ValueError, match="shape"):
        buf.push(t[1], states[1][:9], cmds[0])
