"""The wrapper rollouts call: observations in, a bounded command out, history kept inside."""

from __future__ import annotations

import numpy as np
import torch

from singer.policy.history import HistoryBuffer, _check_command, _check_state
from singer.policy.svnet import CENTROID_DIM, SVNet, command_state_from, images_to_tensor, vision_state_from
from singer.sim.frames import RATE_BOUND, THRUST_BOUNDS


def clamp_command(command) -> np.ndarray:
    """Clip to the input bounds of singer.sim.frames: thrust in [0, 1], rates in [-5, 5] rad/s."""
    c = np.asarray(command, dtype=np.float64).copy()
    c[..., 0] = np.clip(c[..., 0], *THRUST_BOUNDS)
    c[..., 1:] = np.clip(c[..., 1:], -RATE_BOUND, RATE_BOUND)
    return c


class PolicyRuntime:
    """One episode at a time: `reset(state, t)`, then `act(...)` once per control step.

    The model runs in eval mode (no dropout), so the same observations give the same
    commands. The history pushed at each step uses the command that was *executed*: the
    policy's own (clamped) command, unless `set_executed_command` replaced it (DAgger's beta
    mixing, where the expert flies some steps).
    """

    def __init__(self, model: SVNet, device: str = "cpu") -> None:
        if not isinstance(model, SVNet):
            raise TypeError(f"PolicyRuntime expects an SVNet, got {type(model).__name__}")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.config = model.config
        self._history = HistoryBuffer()
        self._last_command: np.ndarray | None = None
        self._reset_t: float | None = None
        self._started = False
        # The command head's input at the last act() (147 / 144 floats): what the failures
        # stage logs as IQL observations, so IQL trains without re-rendering.
        self.last_features: np.ndarray | None = None

    def reset(self, state, t: float = 0.0) -> None:
        self._history.reset(state, t)
        self._reset_t = float(t)
        self._last_command = None
        self._started = False
        self.last_features = None

    def set_executed_command(self, command) -> None:
        """Record that `command` (not the policy's) was executed since the last `act`."""
        if not self._started:
            raise RuntimeError("set_executed_command called before the first act() of the episode")
        self._last_command = _check_command(command, "executed command")

    def history_features(self) -> np.ndarray:
        return self._history.features()

    def act(self, image: np.ndarray, state, centroid=None, t: float | None = None) -> np.ndarray:
        """image (H, W, 3) uint8 (turbo heatmap or RGB, per config), state (10,), centroid (3,)
        or None, t the time of this state (s). Returns the clamped command (4,) float64."""
        if self._reset_t is None:
            raise RuntimeError("PolicyRuntime.act called before reset(state)")
        if t is None:
            raise ValueError("act needs the time t of the observation, for the history's dt")
        state = _check_state(state)
        w, h = self.config.image_size
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.shape != (h, w, 3):
            raise ValueError(f"image must be uint8 ({h}, {w}, 3) for image_size (W, H) = {(w, h)}, got {image.dtype} {image.shape}")
        if self.config.centroid:
            if centroid is None:
                raise ValueError("this policy is centroid-conditioned; act() needs centroid (b, e, s)")
            centroid = np.asarray(centroid, dtype=np.float64)
            if centroid.shape != (CENTROID_DIM,) or not np.all(np.isfinite(centroid)):
                raise ValueError(f"centroid must be a finite ({CENTROID_DIM},) array, got {centroid}")
        if not self._started:
            # The first observation is the state the episode was reset to (re-reset with it
            # in case the caller passes a refined copy at the same time).
            if float(t) != self._reset_t:
                raise ValueError(f"first act() of an episode must be at the reset time {self._reset_t}, got t={t}")
            self._history.reset(state, t)
            self._started = True
        else:
            self._history.push(t, state, self._last_command)

        def tensor(x):
            return torch.as_tensor(np.asarray(x, dtype=np.float32)[None], device=self.device)

        with torch.no_grad():
            features = self.model.command_features(
                images_to_tensor(image[None]).to(self.device),
                tensor(vision_state_from(state)),
                tensor(command_state_from(state)),
                tensor(self._history.features()),
                tensor(centroid) if self.config.centroid else None,
            )
            out = self.model.command(features)
        self.last_features = features[0].to("cpu").numpy().copy()
        out = out[0].to("cpu").double().numpy()
        if not np.all(np.isfinite(out)):
            raise FloatingPointError(f"policy produced a non-finite command {out} at t={t}")
        command = clamp_command(out)
        self._last_command = command
        return command
