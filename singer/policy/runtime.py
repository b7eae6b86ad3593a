"""The wrapper rollouts call: observations in, a bounded command out, history kept inside."""

from __future__ import annotations

import numpy as np
import torch

from singer.policy.history import HISTORY_DIM, HistoryBuffer, _check_command, _check_state
from singer.policy.svnet import CENTROID_DIM, SVNet, command_state_from, images_to_tensor, vision_state_from
from singer.sim.frames import RATE_BOUND, THRUST_BOUNDS


def inference_layout(model: SVNet) -> SVNet:
    """Put the vision encoder's weights in channels_last, in place (values unchanged), and
    return the model. The frames arrive channels_last already (`images_to_tensor` permutes
    an NHWC array), and with weights in the same layout oneDNN skips a reorder per call:
    about 1.3-2x faster SqueezeNet forwards at 64x36 on this CPU. Saving is unaffected
    (`save_policy` writes contiguous tensors)."""
    model.vision.encoder.to(memory_format=torch.channels_last)
    return model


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
        self.model = inference_layout(model.to(self.device).eval())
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


class PolicyBatchRuntime:
    """B episodes in lockstep through one SV-Net forward per control step.

    `act` runs the network on the rows it is given (all B by default); finished rows among
    them repeat their last inputs and their outputs are ignored. Which rows go in is the
    caller's choice (`singer.learn.rollout.forward_rows`): a batched forward is not
    bit-identical across every batch size. Each row keeps its own history, as
    `PolicyRuntime` does.
    """

    def __init__(self, model, size: int, device: str = "cpu") -> None:
        """`model`: an SVNet (run in torch) or an engine with the same forward
        (`singer.policy.onnx_loop.OnnxPolicyNet`)."""
        if isinstance(model, SVNet):
            self.net = TorchPolicyNet(model, device)
        elif hasattr(model, "forward") and hasattr(model, "min_forward_rows"):
            self.net = model
        else:
            raise TypeError(f"PolicyBatchRuntime expects an SVNet or a policy engine, got {type(model).__name__}")
        if int(size) < 1:
            raise ValueError(f"batch size must be >= 1, got {size}")
        self.config = self.net.config
        self.size = int(size)
        self._histories = [HistoryBuffer() for _ in range(self.size)]
        self._last_command: list[np.ndarray | None] = [None] * self.size
        self._reset_t: list[float | None] = [None] * self.size
        self._started = [False] * self.size
        self._history_rows = np.zeros((self.size, HISTORY_DIM), np.float32)
        # The arrival probabilities of the last act() (B,), for policies with that output.
        self.last_arrival: np.ndarray | None = None

    @property
    def has_arrival(self) -> bool:
        return self.net.has_arrival

    @property
    def min_forward_rows(self) -> int:
        """The fewest rows a forward may run on without changing a row's bits
        (`singer.learn.rollout.forward_rows`)."""
        return self.net.min_forward_rows

    def reset(self, row: int, state, t: float = 0.0) -> None:
        self._histories[row].reset(state, t)
        self._reset_t[row] = float(t)
        self._last_command[row] = None
        self._started[row] = False
        self._history_rows[row] = self._histories[row].features()

    def set_executed_command(self, row: int, command) -> None:
        if not self._started[row]:
            raise RuntimeError(f"set_executed_command for row {row} before its first act()")
        self._last_command[row] = _check_command(command, "executed command")

    def history_features(self, row: int) -> np.ndarray:
        return self._history_rows[row].copy()

    def act(self, images: np.ndarray, states: np.ndarray, centroids: np.ndarray | None, ts: np.ndarray,
            active: np.ndarray, rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """images (B, H, W, 3) uint8, states (B, 10), centroids (B, 3) or None, ts (B,), active
        (B,) bool: rows whose episode is still running (only they advance their history).
        `rows`: the rows the network runs on (sorted indices, every active row among them;
        None: all B). Returns the clamped commands (B, 4) float64 and the command head's
        inputs (B, F); rows left out get zeros (and a zero arrival probability)."""
        b = self.size
        w, h = self.config.image_size
        images = np.asarray(images)
        if images.dtype != np.uint8 or images.shape != (b, h, w, 3):
            raise ValueError(f"images must be uint8 ({b}, {h}, {w}, 3), got {images.dtype} {images.shape}")
        states = np.asarray(states, dtype=np.float64)
        if states.shape != (b, 10):
            raise ValueError(f"states must be ({b}, 10), got {states.shape}")
        if self.config.centroid:
            if centroids is None:
                raise ValueError("this policy is centroid-conditioned; act() needs centroids (B, 3)")
            centroids = np.asarray(centroids, dtype=np.float64)
            if centroids.shape != (b, CENTROID_DIM) or not np.all(np.isfinite(centroids)):
                raise ValueError(f"centroids must be finite ({b}, {CENTROID_DIM}), got {centroids.shape}")
        live = np.asarray(active, bool)
        rows = np.arange(b) if rows is None else np.asarray(rows, np.int64)
        if rows.size == 0 or np.any(np.diff(rows) <= 0) or rows[0] < 0 or rows[-1] >= b:
            raise ValueError(f"rows must be sorted, distinct indices into the batch of {b}, got {rows}")
        if not np.all(np.isin(np.flatnonzero(live), rows)):
            raise ValueError("act: every active row must be among the rows forwarded")
        for row in np.flatnonzero(live):
            if self._reset_t[row] is None:
                raise RuntimeError(f"PolicyBatchRuntime.act: row {row} was never reset")
            state = _check_state(states[row])
            if not self._started[row]:
                if float(ts[row]) != self._reset_t[row]:
                    raise ValueError(f"row {row}: first act() must be at the reset time {self._reset_t[row]}, "
                                     f"got t={ts[row]}")
                self._histories[row].reset(state, float(ts[row]))
                self._started[row] = True
            else:
                self._histories[row].push(float(ts[row]), state, self._last_command[row])
            self._history_rows[row] = self._histories[row].features()

        every = rows.size == b
        pick = (lambda x: x) if every else (lambda x: x[rows])  # noqa: E731 (no copy for the full batch)
        out, features, arrival = self.net.forward(
            pick(images), vision_state_from(pick(states)), command_state_from(pick(states)), pick(self._history_rows),
            pick(centroids) if self.config.centroid else None)
        if not every:
            out, features, arrival = _scatter(out, rows, b), _scatter(features, rows, b), _scatter(arrival, rows, b)
        self.last_arrival = arrival
        if not np.all(np.isfinite(out[live])):
            raise FloatingPointError(f"policy produced a non-finite command at t={ts[live]}")
        commands = clamp_command(out)
        for row in np.flatnonzero(live):
            self._last_command[row] = commands[row].copy()
        return commands, features


class TorchPolicyNet:
    """SV-Net's batched forward in torch eager (the reference engine of the flights)."""

    engine = "torch"
    # PyTorch's CPU convolution hands a batch of 16 or more to oneDNN at any thread count
    # (below that, 1x1 kernels on one thread and tiny inputs take its own im2col path, whose
    # sums round differently), and oneDNN, as measured here, computes each row the same
    # whatever the batch size (docs/simulation.md, "Less work per frame").
    min_forward_rows = 16

    def __init__(self, model: SVNet, device: str = "cpu") -> None:
        self.device = torch.device(device)
        self.model = inference_layout(model.to(self.device).eval())
        self.config = model.config
        self.has_arrival = model.arrival is not None

    def forward(self, images, vision_state, command_state, history, centroid):
        """(raw commands (R, 4) float64, head inputs (R, F) float32, arrival probabilities (R,) or None)."""
        def tensor(x):
            return torch.as_tensor(np.asarray(x, dtype=np.float32), device=self.device)

        with torch.no_grad():
            features = self.model.command_features(
                images_to_tensor(images).to(self.device), tensor(vision_state), tensor(command_state), tensor(history),
                tensor(centroid) if self.config.centroid else None)
            out = self.model.command(features)
            arrival = None
            if self.model.arrival is not None:
                logit = self.model.arrival(features).squeeze(-1)
                arrival = torch.sigmoid(logit.double()).to("cpu").numpy()
        return out.to("cpu").double().numpy(), features.to("cpu").numpy(), arrival


def _scatter(values: np.ndarray | None, rows: np.ndarray, size: int) -> np.ndarray | None:
    """`values` of `rows` placed in a zero array of `size` rows."""
    if values is None:
        return None
    out = np.zeros((size, *values.shape[1:]), values.dtype)
    out[rows] = values
    return out
