import numpy as np
import pytest
import torch

from singer.policy.history import history_features
from singer.policy.runtime import PolicyRuntime, clamp_command
from singer.policy.svnet import SVNet, SVNetConfig
from singer.sim.frames import hover_state

W, H = 32, 20


def _model(centroid=True):
    torch.manual_seed(0)
    return SVNet(SVNetConfig(image_size=(W, H), centroid=centroid))


def _episode(runtime, n=8, seed=0):
    rng = np.random.default_rng(seed)
    state = hover_state([0.0, 0.0, 1.0], yaw=0.2)
    runtime.reset(state, 0.0)
    times, states, cmds, feats = [], [], [], []
    for k in range(n):
        t = 0.05 * k
        image = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        cmd = runtime.act(image, state, np.array([0.1, -0.2, 0.05]), t)
        times.append(t); states.append(state.copy()); cmds.append(cmd); feats.append(runtime.history_features())
        state = state + np.concatenate([rng.normal(0, 0.05, 6), np.zeros(4)])
    return np.array(times), np.array(states), np.array(cmds), feats


def test_deterministic_bounded_and_history_matches_offline():
    rt = PolicyRuntime(_model())
    times, states, cmds, feats = _episode(rt)
    assert cmds.dtype == np.float64 and cmds.shape == (8, 4)
    assert np.all((cmds[:, 0] >= 0) & (cmds[:, 0] <= 1)) and np.all(np.abs(cmds[:, 1:]) <= 5)
    for i in range(len(times)):
        np.testing.assert_array_equal(feats[i], history_features(times, states, cmds, i))
    _, _, cmds2, _ = _episode(rt)
    np.testing.assert_array_equal(cmds, cmds2)
    assert rt.last_features.shape == (147,)


def test_executed_command_override_enters_the_history():
    rt = PolicyRuntime(_model(centroid=False))
    s = hover_state([0, 0, 1])
    rt.reset(s, 0.0)
    img = np.zeros((H, W, 3), np.uint8)
    rt.act(img, s, None, 0.0)
    rt.set_executed_command([0.5, 1.0, 0.0, -1.0])
    rt.act(img, s, None, 0.05)
    np.testing.assert_allclose(rt.history_features()[-4:], [0.5, 1.0, 0.0, -1.0])


def test_clamp_and_bad_input():
    np.testing.assert_array_equal(clamp_command([1.5, -7, 7, 0.3]), [1.0, -5, 5, 0.3])
    rt = PolicyRuntime(_model())
    s = hover_state([0, 0, 1])
    with pytest.raises(RuntimeError, match="reset"):
        rt.act(np.zeros((H, W, 3), np.uint8), s, np.zeros(3), 0.0)
    rt.reset(s, 0.0)
    with pytest.raises(ValueError, match="image must be"):
        rt.act(np.zeros((W, H, 3), np.uint8), s, np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="centroid"):
        rt.act(np.zeros((H, W, 3), np.uint8), s, None, 0.0)
    with pytest.raises(ValueError, match="reset time"):
        rt.act(np.zeros((H, W, 3), np.uint8), s, np.zeros(3), 0.3)


def test_the_batch_runtime_forwards_only_the_rows_it_is_given():
    from singer.policy.runtime import PolicyBatchRuntime

    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (4, H, W, 3), dtype=np.uint8)
    states = np.tile(hover_state([0.0, 0.0, 1.0], yaw=0.2), (4, 1))
    runtime = PolicyBatchRuntime(_model(centroid=False).eval(), 4)
    for row in range(4):
        runtime.reset(row, states[row], 0.0)
    active = np.array([True, False, True, False])
    with pytest.raises(ValueError, match="every active row"):
        runtime.act(images, states, None, np.zeros(4), active, rows=np.array([0, 1]))
    with pytest.raises(ValueError, match="sorted, distinct"):
        runtime.act(images, states, None, np.zeros(4), active, rows=np.array([2, 0]))
    commands, head = runtime.act(images, states, None, np.zeros(4), active, rows=np.array([0, 2]))
    assert np.all(head[[1, 3]] == 0.0) and np.any(head[[0, 2]] != 0.0)
    alone = PolicyBatchRuntime(_model(centroid=False).eval(), 4)
    for row in range(4):
        alone.reset(row, states[row], 0.0)
    _, every_head = alone.act(images, states, None, np.zeros(4), active)  # all four rows
    assert every_head.shape == head.shape and np.any(every_head[[1, 3]] != 0.0)
