"""Implicit Q-Learning (Kostrikov et al. 2022) for the policy's deterministic command head.

Following the paper's eqs. 4-5 and the reference code (ikostrikov/implicit_q_learning):
    V:     expectile regression, L2^tau(min(Q1', Q2')(s, a) - V(s)), tau = 0.9
    Q:     (r + gamma (1 - done) V(s') - Q_i(s, a))^2 for both heads
    Q':    soft target update, tau_target = 0.005
    actor: exp(beta [min(Q1', Q2')(s, a) - V(s)]) ||pi(o) - a||^2, weight clipped at 100
`IQLConfig.temperature` is that beta (the paper's "advantage temperature 0.1"; the
reference code's `temperature` multiplies the advantage the same way).

The actor is the command head itself (147 / 144 inputs -> 4), trained on the features the
failures stage logged, so nothing is re-rendered. The critics see the features
standardized by the dataset's mean / std (they are new networks; the actor keeps the raw
features it was trained on).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from singer.learn.bc import TrainingDivergedError, deterministic
from singer.sim.frames import INPUT_DIM

IQL_MODES = ("full", "head")


@dataclass
class IQLConfig:
    expectile: float = 0.9
    temperature: float = 0.1          # beta in exp(beta * advantage), eq. 5
    gamma: float = 0.99
    tau: float = 0.005                # soft target update rate
    lr: float = 3e-4
    batch_size: int = 256
    hidden: tuple[int, ...] = (256, 256)
    steps: int = 10_000
    mode: str = "full"                # "full": whole head; "head": its last Linear only
    max_weight: float = 100.0         # clip of the exponentiated advantage
    reward_scale: float = 1.0         # rewards are multiplied by this (1: the paper's +-1000)
    log_every: int = 0                # 0: about 100 log rows over the run

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)
        if not 0.0 < self.expectile < 1.0:
            raise ValueError(f"expectile must be in (0, 1), got {self.expectile}")
        if self.mode not in IQL_MODES:
            raise ValueError(f"mode must be one of {IQL_MODES}, got {self.mode!r}")
        if not 0.0 <= self.gamma <= 1.0 or not 0.0 < self.tau <= 1.0:
            raise ValueError(f"gamma must be in [0, 1] and tau in (0, 1]: {self.gamma}, {self.tau}")
        if self.steps < 1 or self.batch_size < 1 or self.lr <= 0 or self.max_weight <= 0 or self.temperature < 0:
            raise ValueError("steps, batch_size, lr and max_weight must be positive and temperature >= 0")


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """Mean of |expectile - 1(diff < 0)| * diff^2 (the asymmetric L2 of eq. 4)."""
    weight = torch.where(diff < 0, 1.0 - expectile, expectile)
    return (weight * diff.pow(2)).mean()


def _mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


class _Critics(nn.Module):
    def __init__(self, obs_dim: int, hidden: tuple[int, ...], obs_mean: torch.Tensor, obs_std: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("obs_mean", obs_mean)
        self.register_buffer("obs_std", obs_std)
        self.q1 = _mlp(obs_dim + INPUT_DIM, hidden, 1)
        self.q2 = _mlp(obs_dim + INPUT_DIM, hidden, 1)
        self.v = _mlp(obs_dim, hidden, 1)

    def norm(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.obs_mean) / self.obs_std

    def q_both(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([self.norm(obs), act], dim=1)
        return self.q1(x).squeeze(1), self.q2(x).squeeze(1)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.v(self.norm(obs)).squeeze(1)


def _as_tensors(data: Mapping[str, np.ndarray]) -> dict[str, torch.Tensor]:
    missing = {"obs", "actions", "rewards", "next_obs", "terminals"} - set(data)
    if missing:
        raise ValueError(f"offline data lacks {sorted(missing)}")
    obs = np.asarray(data["obs"], dtype=np.float32)
    if obs.ndim != 2 or obs.shape[0] == 0:
        raise ValueError(f"obs must be (N, D) with N > 0, got {obs.shape}")
    n, d = obs.shape
    shapes = {"actions": (n, INPUT_DIM), "rewards": (n,), "next_obs": (n, d), "terminals": (n,)}
    out = {"obs": obs}
    for k, shape in shapes.items():
        a = np.asarray(data[k], dtype=np.float32)
        if a.shape != shape:
            raise ValueError(f"{k} must have shape {shape}, got {a.shape}")
        out[k] = a
    for k, a in out.items():
        if not np.all(np.isfinite(a)):
            raise ValueError(f"offline data column {k!r} contains NaN or inf")
    if not np.all((out["terminals"] == 0) | (out["terminals"] == 1)):
        raise ValueError("terminals must be 0 or 1")
    return {k: torch.from_numpy(v) for k, v in out.items()}


def _first_in_features(module: nn.Module) -> int | None:
    for m in module.modules():
        if isinstance(m, nn.Linear):
            return m.in_features
    return None


def _last_linear(module: nn.Module) -> nn.Linear:
    last = None
    for m in module.modules():
        if isinstance(m, nn.Linear):
            last = m
    if last is None:
        raise ValueError("the actor head has no nn.Linear layer")
    return last


@torch.no_grad()
def _soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    # One fused call per op over all tensors: the same bits as a loop of mul_/add_, less Python.
    targets = list(target.parameters())
    torch._foreach_mul_(targets, 1.0 - tau)
    torch._foreach_add_(targets, list(source.parameters()), alpha=tau)


def train_iql(
    actor_head: nn.Module,
    data: Mapping[str, np.ndarray],
    cfg: IQLConfig,
    seed: int = 0,
    progress: Callable[[dict], None] | None = None,
    device: str | torch.device = "cpu",
) -> tuple[nn.Module, list[dict]]:
    """Train `actor_head` (in place; also returned) with IQL on the offline arrays:
    obs (N, D) = the command head's inputs, actions (N, 4) executed, rewards (N,),
    next_obs (N, D), terminals (N,) in {0, 1}. Returns the actor and loss rows
    {step, v_loss, q_loss, actor_loss, mean_weight, mean_advantage}. The actor trains in
    train mode (its dropout on, as in BC) and is returned in the mode it came in, on
    `device` (the data is moved there too)."""
    device = torch.device(device)
    tensors = {k: v.to(device) for k, v in _as_tensors(data).items()}
    actor_head.to(device)
    n, d = tensors["obs"].shape
    in_features = _first_in_features(actor_head)
    if in_features != d:
        raise ValueError(f"obs has {d} features but the actor head takes {in_features}")
    log_every = cfg.log_every if cfg.log_every > 0 else max(1, cfg.steps // 100)
    rewards = tensors["rewards"] * cfg.reward_scale
    not_done = 1.0 - tensors["terminals"]

    was_training = actor_head.training
    if cfg.mode == "head":
        trainable = list(_last_linear(actor_head).parameters())
    else:
        trainable = list(actor_head.parameters())
    trainable_ids = {id(p) for p in trainable}
    saved_flags = [(p, p.requires_grad) for p in actor_head.parameters()]
    for p in actor_head.parameters():
        p.requires_grad_(id(p) in trainable_ids)

    losses: list[dict] = []
    try:
        with deterministic(seed):
            mean = tensors["obs"].mean(0)
            std = tensors["obs"].std(0, unbiased=False).clamp_min(1e-3)
            critics = _Critics(d, cfg.hidden, mean, std).to(device)
            target = copy.deepcopy(critics)
            for p in target.parameters():
                p.requires_grad_(False)
            # foreach: Adam's multi-tensor path, bitwise equal to the per-tensor loop here and faster
            # (the step is a few small MLPs, where Python overhead is a fair share).
            v_opt = torch.optim.Adam(critics.v.parameters(), lr=cfg.lr, foreach=True)
            q_opt = torch.optim.Adam(list(critics.q1.parameters()) + list(critics.q2.parameters()), lr=cfg.lr,
                                     foreach=True)
            a_opt = torch.optim.Adam(trainable, lr=cfg.lr, foreach=True)
            gen = torch.Generator().manual_seed(int(seed))  # CPU: the same indices on any device
            actor_head.train()
            for step in range(1, cfg.steps + 1):
                idx = torch.randint(n, (cfg.batch_size,), generator=gen).to(device)  # with replacement, as the reference
                obs, act = tensors["obs"][idx], tensors["actions"][idx]
                nxt, r, nd = tensors["next_obs"][idx], rewards[idx], not_done[idx]

                with torch.no_grad():
                    q1_t, q2_t = target.q_both(obs, act)
                    q_t = torch.minimum(q1_t, q2_t)
                v = critics.value(obs)
                v_loss = expectile_loss(q_t - v, cfg.expectile)
                v_opt.zero_grad(set_to_none=True)
                v_loss.backward()
                v_opt.step()

                with torch.no_grad():
                    td_target = r + cfg.gamma * nd * critics.value(nxt)
                q1, q2 = critics.q_both(obs, act)
                q_loss = ((q1 - td_target).pow(2).mean() + (q2 - td_target).pow(2).mean()) / 2
                q_opt.zero_grad(set_to_none=True)
                q_loss.backward()
                q_opt.step()
                _soft_update(target, critics, cfg.tau)

                with torch.no_grad():
                    adv = q_t - critics.value(obs)
                    weight = torch.exp(cfg.temperature * adv).clamp(max=cfg.max_weight)
                pred = actor_head(obs)
                actor_loss = (weight * (pred - act).pow(2).sum(1)).mean()
                a_opt.zero_grad(set_to_none=True)
                actor_loss.backward()
                a_opt.step()

                values = (v_loss.item(), q_loss.item(), actor_loss.item())
                if not all(math.isfinite(x) for x in values):
                    raise TrainingDivergedError(f"IQL diverged at step {step}: v_loss {values[0]}, q_loss {values[1]}, "
                                                f"actor_loss {values[2]} (try a smaller reward_scale or lr)")
                if step % log_every == 0 or step == cfg.steps:
                    row = {"step": step, "v_loss": values[0], "q_loss": values[1], "actor_loss": values[2],
                           "mean_weight": float(weight.mean()), "mean_advantage": float(adv.mean())}
                    losses.append(row)
                    if progress is not None:
                        progress(dict(row))
    finally:
        for p, flag in saved_flags:
            p.requires_grad_(flag)
        actor_head.train(was_training)
    return actor_head, losses
