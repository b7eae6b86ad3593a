import numpy as np
import pytest
import torch
from torch import nn

from singer.learn.iql import IQLConfig, expectile_loss, train_iql


def test_expectile_loss_hand_computed():
    diff = torch.tensor([2.0, -1.0, 0.5, -3.0])
    # 0.9 * 4 + 0.1 * 1 + 0.9 * 0.25 + 0.1 * 9 = 3.6 + 0.1 + 0.225 + 0.9 = 4.825; mean over 4
    assert expectile_loss(diff, 0.9).item() == pytest.approx(4.825 / 4)
    assert expectile_loss(diff, 0.5).item() == pytest.approx(0.5 * (4 + 1 + 0.25 + 9) / 4)


def _head(obs_dim):
    torch.manual_seed(0)
    head = nn.Sequential(nn.Linear(obs_dim, 32), nn.ReLU(), nn.Dropout(0.2), nn.Linear(32, 4))
    with torch.no_grad():
        head[-1].weight.zero_()
        head[-1].bias.copy_(torch.tensor([0.4, 0.0, 0.0, 0.0]))  # halfway between the two actions
    return head


def _two_action_data(n_states=64, obs_dim=6, seed=0):
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(n_states, obs_dim)).astype(np.float32)
    good = np.array([0.6, 1.0, 0.0, 0.0], np.float32)
    bad = np.array([0.2, -1.0, 0.0, 0.0], np.float32)
    obs = np.concatenate([states, states])
    actions = np.concatenate([np.tile(good, (n_states, 1)), np.tile(bad, (n_states, 1))])
    # one-step episodes: the paper's terminal rewards, success for `good`, collision for `bad`
    rewards = np.concatenate([np.full(n_states, 1000.0), np.full(n_states, -1000.0)]).astype(np.float32)
    data = {"obs": obs, "actions": actions, "rewards": rewards, "next_obs": obs.copy(),
            "terminals": np.ones(2 * n_states, np.float32)}
    return data, good, bad


def _mean_action(head, obs):
    head.eval()
    with torch.no_grad():
        return head(torch.from_numpy(obs)).mean(0).numpy()


@pytest.mark.parametrize("mode", ["full", "head"])
def test_actor_moves_toward_the_higher_return_action(mode):
    data, good, bad = _two_action_data()
    head = _head(6)
    start = _mean_action(head, data["obs"])
    # The paper's expectile, temperature, gamma and reward scale; a faster lr / target rate so
    # Q reaches +-1000 in a few hundred steps instead of thousands.
    cfg = IQLConfig(steps=300, batch_size=64, hidden=(64, 64), lr=3e-3, tau=0.05, mode=mode)
    frozen_before = [p.clone() for p in head[0].parameters()]
    head, losses = train_iql(head, data, cfg, seed=0)
    end = _mean_action(head, data["obs"])
    assert np.linalg.norm(end - good) < 0.5 * np.linalg.norm(start - good)
    assert np.linalg.norm(end - good) < np.linalg.norm(end - bad)
    assert losses[-1]["step"] == 300 and all(np.isfinite(r["q_loss"]) for r in losses)
    # V tends to the 0.9-expectile of {+1000, -1000} = 800, so the mean advantage to -800
    assert -950 < losses[-1]["mean_advantage"] < -600
    changed = [not torch.equal(a, b) for a, b in zip(frozen_before, head[0].parameters())]
    assert all(changed) if mode == "full" else not any(changed)
    assert all(p.requires_grad for p in head.parameters())  # flags restored


def test_bad_data_is_named():
    data, _, _ = _two_action_data(n_states=4)
    with pytest.raises(ValueError, match="actor head takes"):
        train_iql(_head(5), data, IQLConfig(steps=1))
    bad = dict(data, rewards=data["rewards"][:-1])
    with pytest.raises(ValueError, match="rewards"):
        train_iql(_head(6), bad, IQLConfig(steps=1))
    with pytest.raises(ValueError, match="mode"):
        IQLConfig(mode="last")
