"""SV-Net: the onboard policy (SOUS VIDE / SINGER), with optional centroid conditioning.

    vision  : SqueezeNet 1.1 (image -> 1000) ++ [pz, q] (5) -> 512 -> 256 -> 128
    history : 75 -> 64 -> 32 -> 8 latent (+ a head 8 -> 2 regressing mass / thrust factor)
    command : [pz, v, q] (8) ++ latent (8) ++ vision (128) [++ centroid b, e, s (3)]
              = 147 (144 without centroid) -> 100 -> 100 -> 4 raw command

`command` is a plain `nn.Sequential`, so it can be copied out as the IQL actor and put back.
A part that is frozen (`freeze("history")`, `freeze("vision")`) has no gradients and stays in
eval mode even under `model.train()`, so its dropout does not perturb the features that the
trainable parts learn from.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from singer.policy.history import FRAME_DIM, HISTORY_DIM, HISTORY_FRAMES
from singer.policy.squeezenet import MIN_INPUT_SIZE, SqueezeNet11
from singer.sim.frames import CONTROL_HZ, HOVER_THRUST, INPUT_DIM, RATE_BOUND

IMAGE_KINDS = ("heatmap", "rgb")
PARTS = ("history", "vision", "command")
VISION_STATE_INDEX = (2, 6, 7, 8, 9)            # pz, qw, qx, qy, qz
COMMAND_STATE_INDEX = (2, 3, 4, 5, 6, 7, 8, 9)  # pz, vx, vy, vz, qw, qx, qy, qz
CENTROID_DIM = 3


def vision_state_from(state):
    """(..., 10) state -> (..., 5) [pz, q]; numpy or torch."""
    return state[..., list(VISION_STATE_INDEX)]


def command_state_from(state):
    """(..., 10) state -> (..., 8) [pz, v, q]; numpy or torch."""
    return state[..., list(COMMAND_STATE_INDEX)]


def images_to_tensor(images: np.ndarray) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> float32 (B, 3, H, W) in [0, 1]: the one conversion used online and offline."""
    images = np.asarray(images)
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"images must be uint8 (B, H, W, 3), got {images.dtype} {images.shape}")
    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float().div_(255.0)


@dataclass
class SVNetConfig:
    image_size: tuple[int, int] = (128, 72)     # (W, H) of the image the policy sees
    image_kind: str = "heatmap"                  # "heatmap" (turbo colormap, SINGER) or "rgb"
    centroid: bool = True                        # centroid features (b, e, s) in the command input
    dropout: float = 0.2
    history_hidden: tuple[int, ...] = (64, 32)
    history_latent: int = 8
    vision_features: int = 1000
    vision_hidden: tuple[int, ...] = (512, 256, 128)
    command_hidden: tuple[int, ...] = (100, 100)
    squeezenet_dropout: float = 0.5              # SqueezeNet's own classifier dropout
    arrival: bool = False                        # an arrival logit beside the command (declared arrival)
    arrival_hidden: int = 64

    def __post_init__(self) -> None:
        self.image_size = tuple(int(v) for v in self.image_size)
        self.history_hidden = tuple(int(v) for v in self.history_hidden)
        self.vision_hidden = tuple(int(v) for v in self.vision_hidden)
        self.command_hidden = tuple(int(v) for v in self.command_hidden)
        if len(self.image_size) != 2 or min(self.image_size) < MIN_INPUT_SIZE:
            raise ValueError(f"image_size must be (W, H) with both >= {MIN_INPUT_SIZE}, got {self.image_size}")
        if self.image_kind not in IMAGE_KINDS:
            raise ValueError(f"image_kind must be one of {IMAGE_KINDS}, got {self.image_kind!r}")
        if not isinstance(self.centroid, bool):
            raise ValueError(f"centroid must be a bool, got {self.centroid!r}")
        if not isinstance(self.arrival, bool):
            raise ValueError(f"arrival must be a bool, got {self.arrival!r}")
        self.arrival_hidden = int(self.arrival_hidden)
        if self.arrival_hidden < 1:
            raise ValueError(f"arrival_hidden must be >= 1, got {self.arrival_hidden}")
        if not 0.0 <= self.dropout < 1.0 or not 0.0 <= self.squeezenet_dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1): {self.dropout}, {self.squeezenet_dropout}")
        if not self.vision_hidden or not self.command_hidden or self.history_latent < 1:
            raise ValueError("vision_hidden, command_hidden and history_latent must be non-empty / positive")

    @property
    def command_input_dim(self) -> int:
        return len(COMMAND_STATE_INDEX) + self.history_latent + self.vision_hidden[-1] + (CENTROID_DIM if self.centroid else 0)

    def to_dict(self) -> dict:
        d = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}
        if not self.arrival:
            # The paper's policies are written as before the arrival output existed.
            d.pop("arrival"), d.pop("arrival_hidden")
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "SVNetConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown SVNetConfig keys: {sorted(unknown)}")
        return cls(**d)


def _mlp(dims: list[int], dropout: float, final_activation: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        last = i == len(dims) - 2
        if not last or final_activation:
            layers.append(nn.ReLU())
            if not last and dropout > 0:
                layers.append(nn.Dropout(dropout))
    return nn.Sequential(*layers)


def _history_input_scale() -> torch.Tensor:
    # Fixed (not learned) scaling so all 15 values per frame are O(1): dt and delta v are
    # ~1/20 of their natural units, body rates reach 5 rad/s.
    frame = np.ones(FRAME_DIM, dtype=np.float32)
    frame[0] = CONTROL_HZ
    frame[4:7] = CONTROL_HZ
    frame[12:15] = 1.0 / RATE_BOUND
    return torch.from_numpy(np.tile(frame, HISTORY_FRAMES))


class HistoryNet(nn.Module):
    def __init__(self, hidden: tuple[int, ...], latent: int) -> None:
        super().__init__()
        self.register_buffer("input_scale", _history_input_scale(), persistent=False)
        self.encoder = _mlp([HISTORY_DIM, *hidden, latent], dropout=0.0, final_activation=False)
        self.head = nn.Linear(latent, 2)
        nn.init.constant_(self.head.bias, 1.0)  # the factors are ~1 (nominal mass and thrust)

    def forward(self, history: torch.Tensor) -> torch.Tensor:
        return self.encoder(history * self.input_scale)

    def predict_factors(self, history: torch.Tensor) -> torch.Tensor:
        """(B, 75) -> (B, 2): mass factor, thrust factor."""
        return self.head(self(history))


class VisionNet(nn.Module):
    def __init__(self, cfg: SVNetConfig) -> None:
        super().__init__()
        self.encoder = SqueezeNet11(num_classes=cfg.vision_features, dropout=cfg.squeezenet_dropout)
        self.mlp = _mlp([cfg.vision_features + len(VISION_STATE_INDEX), *cfg.vision_hidden], cfg.dropout, final_activation=True)

    def forward(self, image: torch.Tensor, vision_state: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([self.encoder(image), vision_state], dim=1))


class SVNet(nn.Module):
    def __init__(self, config: SVNetConfig | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else SVNetConfig()
        cfg = self.config
        self.history = HistoryNet(cfg.history_hidden, cfg.history_latent)
        self.vision = VisionNet(cfg)
        self.command = _mlp([cfg.command_input_dim, *cfg.command_hidden, INPUT_DIM], cfg.dropout, final_activation=False)
        out = self.command[-1]
        nn.init.zeros_(out.bias)
        with torch.no_grad():
            out.bias[0] = HOVER_THRUST  # start from hover rather than free fall
        # Declared arrival: a logit from the command head's input, trained beside the command.
        self.arrival = (_mlp([cfg.command_input_dim, cfg.arrival_hidden, 1], cfg.dropout, final_activation=False)
                        if cfg.arrival else None)
        self._frozen: set[str] = set()

    @property
    def command_input_dim(self) -> int:
        return self.config.command_input_dim

    # -- freezing ---------------------------------------------------------------------------
    @property
    def frozen_parts(self) -> tuple[str, ...]:
        return tuple(p for p in PARTS if p in self._frozen)

    def freeze(self, *parts: str) -> None:
        for part in parts:
            module = self._part(part)
            for p in module.parameters():
                p.requires_grad_(False)
            module.eval()
            self._frozen.add(part)

    def unfreeze(self, *parts: str) -> None:
        for part in parts:
            module = self._part(part)
            for p in module.parameters():
                p.requires_grad_(True)
            module.train(self.training)
            self._frozen.discard(part)

    def freeze_history(self) -> None:
        self.freeze("history")

    def freeze_vision(self) -> None:
        self.freeze("vision")

    def is_frozen(self, part: str) -> bool:
        self._part(part)
        return part in self._frozen

    def _part(self, part: str) -> nn.Module:
        if part not in PARTS:
            raise ValueError(f"unknown SVNet part {part!r}; parts are {PARTS}")
        return getattr(self, part)

    def train(self, mode: bool = True) -> "SVNet":
        super().train(mode)
        for part in self._frozen:
            getattr(self, part).eval()
        return self

    # -- forward ----------------------------------------------------------------------------
    def command_features(self, image, vision_state, command_state, history, centroid=None, vision_features=None) -> torch.Tensor:
        """The command head's input (B, 147 / 144): [command_state, latent, vision, (centroid)].

        `vision_features` (B, 128), if given, replaces running the vision part on (image,
        vision_state): training with a frozen encoder computes them once per sample."""
        cfg = self.config
        b = command_state.shape[0]
        if vision_features is None:
            w, h = cfg.image_size
            if image is None or image.ndim != 4 or tuple(image.shape[1:]) != (3, h, w):
                shape = None if image is None else tuple(image.shape)
                raise ValueError(f"image must be (B, 3, {h}, {w}) for image_size (W, H) = {cfg.image_size}, got {shape}")
            if tuple(vision_state.shape) != (b, len(VISION_STATE_INDEX)):
                raise ValueError(f"vision_state must be ({b}, {len(VISION_STATE_INDEX)}), got {tuple(vision_state.shape)}")
            vision_features = self._run(self.vision, image, vision_state)
        elif tuple(vision_features.shape) != (b, cfg.vision_hidden[-1]):
            raise ValueError(f"vision_features must be ({b}, {cfg.vision_hidden[-1]}), got {tuple(vision_features.shape)}")
        for name, x, d in (("command_state", command_state, len(COMMAND_STATE_INDEX)), ("history", history, HISTORY_DIM)):
            if tuple(x.shape) != (b, d):
                raise ValueError(f"{name} must be ({b}, {d}), got {tuple(x.shape)}")
        parts = [command_state, self._run(self.history, history), vision_features]
        if cfg.centroid:
            if centroid is None:
                raise ValueError("this policy is centroid-conditioned (config.centroid=True) but no centroid was given")
            if tuple(centroid.shape) != (b, CENTROID_DIM):
                raise ValueError(f"centroid must be ({b}, {CENTROID_DIM}), got {tuple(centroid.shape)}")
            parts.append(centroid)
        return torch.cat(parts, dim=1)

    def _run(self, module: nn.Module, *args) -> torch.Tensor:
        # A frozen part needs no graph: skipping it saves the backward memory and time.
        if any(p in self._frozen and getattr(self, p) is module for p in PARTS):
            with torch.no_grad():
                return module(*args)
        return module(*args)

    def forward(self, image, vision_state, command_state, history, centroid=None, vision_features=None) -> torch.Tensor:
        return self.command(self.command_features(image, vision_state, command_state, history, centroid, vision_features))

    def forward_with_arrival(self, image, vision_state, command_state, history, centroid=None,
                             vision_features=None) -> tuple[torch.Tensor, torch.Tensor]:
        """(command (B, 4), arrival logit (B,)) from one pass of the shared features."""
        if self.arrival is None:
            raise ValueError("this policy has no arrival output (config.arrival=False)")
        features = self.command_features(image, vision_state, command_state, history, centroid, vision_features)
        return self.command(features), self.arrival(features).squeeze(-1)
