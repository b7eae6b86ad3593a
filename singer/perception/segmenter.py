"""A small text-conditioned segmentation CNN: the embedded, offline stand-in for CLIPSeg.

Input: an RGB frame and the 384-d MiniLM embedding of the query. A four-stage strided conv
encoder (GroupNorm, so outputs never depend on what else is in the batch) whose features are
modulated by the query through FiLM (per-channel scale and shift predicted from the
embedding, `x * (1 + gamma) + beta`, initialized to identity), a U-Net decoder with skip
connections, and a sigmoid map at the input resolution. It works at any frame size: decoder
features are resized to their skip's size.

Training targets are the privileged `similarity` heatmaps, including frames whose queried
object is out of view (all-zero targets), so the network learns both where and whether.
It keeps real detector failure modes: a distractor that looks and reads like the query can
light up, and a partly occluded target can be missed; `evaluate_segmenter` measures both.

Weights are saved as safetensors with a JSON config (never pickle).
"""

from __future__ import annotations

import json
import math
import os
import time
import contextlib
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from singer.perception.errors import PerceptionConfigError
from singer.perception.text import EMBED_DIM

FORMAT = "singer.text_segmenter.v1"

# A frame counts as a confident detection when at least DETECTION_MIN_AREA of its pixels
# reach DETECTION_THRESHOLD (0.5 % of 128x72 is 46 pixels: a small but real blob, not noise).
DETECTION_THRESHOLD = 0.5
DETECTION_MIN_AREA = 0.005


@dataclass(frozen=True)
class SegmenterConfig:
    embed_dim: int = EMBED_DIM
    widths: tuple[int, ...] = (16, 32, 64, 96)   # encoder channels per stage (each stride 2)
    film_hidden: int = 128
    groups: int = 4                              # GroupNorm groups
    # RGB in [0, 1] is standardized with these before the first conv.
    pixel_mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    pixel_std: tuple[float, float, float] = (0.25, 0.25, 0.25)
    format: str = field(default=FORMAT)

    def to_json_dict(self) -> dict:
        data = asdict(self)
        data["widths"] = list(self.widths)
        data["pixel_mean"] = list(self.pixel_mean)
        data["pixel_std"] = list(self.pixel_std)
        return data

    @classmethod
    def from_json_dict(cls, data: dict, source: str = "config") -> "SegmenterConfig":
        if data.get("format") != FORMAT:
            raise PerceptionConfigError(
                f"{source} is not a text-segmenter config (format {data.get('format')!r}, "
                f"expected {FORMAT!r})"
            )
        known = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(data) - known)
        if unknown:
            raise PerceptionConfigError(f"{source} has unknown segmenter config keys {unknown}")
        values = dict(data)
        for key in ("widths", "pixel_mean", "pixel_std"):
            if key in values:
                values[key] = tuple(values[key])
        config = cls(**values)
        config.validate()
        return config

    def validate(self) -> None:
        if self.embed_dim <= 0 or self.film_hidden <= 0:
            raise PerceptionConfigError("segmenter embed_dim and film_hidden must be positive")
        if len(self.widths) < 2 or any(w <= 0 or w % self.groups for w in self.widths):
            raise PerceptionConfigError(
                f"segmenter widths {self.widths} need >= 2 stages, each divisible by groups "
                f"{self.groups}"
            )
        if len(self.pixel_mean) != 3 or len(self.pixel_std) != 3 or min(self.pixel_std) <= 0:
            raise PerceptionConfigError("segmenter pixel_mean/pixel_std need 3 values, std > 0")


def _torch():
    import torch

    return torch


def build_segmenter(config: SegmenterConfig | None = None):
    """A freshly initialized `TextSegmenter` (uses torch's global RNG for the weights)."""
    config = config or SegmenterConfig()
    config.validate()
    return _segmenter_class()(config)


_CLASS = None


def _segmenter_class():
    """The torch module class, defined on first use so importing this module stays cheap."""
    global _CLASS
    if _CLASS is not None:
        return _CLASS
    torch = _torch()
    from torch import nn
    from torch.nn import functional as F

    def conv_block(cin: int, cout: int, stride: int, groups: int) -> nn.Sequential:
        return nn.Sequential(
            nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
            nn.GroupNorm(groups, cout),
            nn.SiLU(inplace=True),
        )

    class TextSegmenter(nn.Module):
        def __init__(self, config: SegmenterConfig):
            super().__init__()
            self.config = config
            widths = list(config.widths)
            g = config.groups
            stages = []
            cin = 3
            for w in widths:
                stages.append(nn.Sequential(conv_block(cin, w, 2, g), conv_block(w, w, 1, g)))
                cin = w
            self.encoder = nn.ModuleList(stages)
            self.film = nn.Sequential(
                nn.Linear(config.embed_dim, config.film_hidden),
                nn.SiLU(inplace=True),
                nn.Linear(config.film_hidden, 2 * sum(widths)),
            )
            # Identity FiLM at the start: the image path trains from a sane point and the
            # query's influence grows from zero.
            nn.init.zeros_(self.film[-1].weight)
            nn.init.zeros_(self.film[-1].bias)
            decoders = []
            for deep, skip in zip(widths[::-1][:-1], widths[::-1][1:]):
                decoders.append(conv_block(deep + skip, skip, 1, g))
            self.decoder = nn.ModuleList(decoders)
            self.head = nn.Conv2d(widths[0], 1, 1)
            self.register_buffer(
                "pixel_mean", torch.tensor(config.pixel_mean).view(1, 3, 1, 1), persistent=False
            )
            self.register_buffer(
                "pixel_std", torch.tensor(config.pixel_std).view(1, 3, 1, 1), persistent=False
            )

        def forward(self, rgb01, query_embed):
            """Logits (B, H, W) for RGB (B, 3, H, W) in [0, 1] and embeddings (B, D)."""
            height, width = rgb01.shape[-2:]
            x = (rgb01 - self.pixel_mean) / self.pixel_std
            film = self.film(query_embed)
            offset = 0
            skips = []
            for stage in self.encoder:
                x = stage(x)
                c = x.shape[1]
                gamma = film[:, offset:offset + c, None, None]
                beta = film[:, offset + c:offset + 2 * c, None, None]
                offset += 2 * c
                x = x * (1.0 + gamma) + beta
                skips.append(x)
            x = skips[-1]
            for block, skip in zip(self.decoder, skips[::-1][1:]):
                x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
                x = block(torch.cat([x, skip], dim=1))
            logits = self.head(x)
            logits = F.interpolate(logits, size=(height, width), mode="bilinear", align_corners=False)
            return logits[:, 0]

    _CLASS = TextSegmenter
    return _CLASS


def count_parameters(model) -> int:
    return int(sum(p.numel() for p in model.parameters()))


@contextmanager
def _torch_threads(num_threads: int | None):
    torch = _torch()
    if num_threads is None:
        yield
        return
    previous = torch.get_num_threads()
    torch.set_num_threads(int(num_threads))
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _check_frames(rgb: np.ndarray, name: str = "rgb") -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise PerceptionConfigError(
            f"{name} must be uint8 (N, H, W, 3), got {rgb.dtype} {rgb.shape}"
        )
    return rgb


def _check_embeds(query_embeds: np.ndarray, dim: int) -> np.ndarray:
    query_embeds = np.asarray(query_embeds, dtype=np.float32)
    if query_embeds.ndim != 2 or query_embeds.shape[1] != dim:
        raise PerceptionConfigError(
            f"query embeddings must be (Q, {dim}), got {query_embeds.shape}"
        )
    return query_embeds


def _check_query_ids(query_ids: np.ndarray, n: int, num_queries: int) -> np.ndarray:
    query_ids = np.asarray(query_ids)
    if query_ids.shape != (n,) or not np.issubdtype(query_ids.dtype, np.integer):
        raise PerceptionConfigError(f"query_ids must be integer ({n},), got {query_ids.dtype} {query_ids.shape}")
    if n and (query_ids.min() < 0 or query_ids.max() >= num_queries):
        raise PerceptionConfigError(
            f"query_ids must index the {num_queries} query embeddings, got range "
            f"[{query_ids.min()}, {query_ids.max()}]"
        )
    return query_ids.astype(np.int64)


def _to_tensor_rgb(rgb: np.ndarray):
    torch = _torch()
    return torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2).float().div_(255.0)


def segment(model, rgb: np.ndarray, query_embeds: np.ndarray, *, batch_size: int = 64) -> np.ndarray:
    """Heatmaps (B, H, W) float32 in [0, 1] for frames (B, H, W, 3) uint8.

    `query_embeds` is one embedding (D,) for every frame or one per frame (B, D).
    """
    torch = _torch()
    rgb = _check_frames(rgb)
    dim = model.config.embed_dim
    query_embeds = np.asarray(query_embeds, dtype=np.float32)
    if query_embeds.shape == (dim,):
        query_embeds = np.broadcast_to(query_embeds, (rgb.shape[0], dim))
    if query_embeds.shape != (rgb.shape[0], dim):
        raise PerceptionConfigError(
            f"query embeddings must be ({dim},) or ({rgb.shape[0]}, {dim}), got {query_embeds.shape}"
        )
    if batch_size <= 0:
        raise PerceptionConfigError(f"batch_size must be positive, got {batch_size}")
    out = np.empty(rgb.shape[:3], dtype=np.float32)
    was_training = model.training
    model.eval()
    # Frames arrive channels_last (an NHWC array permuted); weights in the same layout spare
    # oneDNN a reorder per call. In place and value-preserving; saving writes contiguous tensors.
    first = next((m.weight for m in model.modules() if isinstance(m, torch.nn.Conv2d)), None)
    if first is not None and not first.is_contiguous(memory_format=torch.channels_last):
        model.to(memory_format=torch.channels_last)
    try:
        with torch.no_grad():
            for start in range(0, rgb.shape[0], batch_size):
                stop = min(start + batch_size, rgb.shape[0])
                x = _to_tensor_rgb(rgb[start:stop])
                q = torch.from_numpy(np.array(query_embeds[start:stop], dtype=np.float32))
                out[start:stop] = torch.sigmoid(model(x, q)).numpy()
    finally:
        model.train(was_training)
    return out


def _split(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    if not 0.0 <= val_fraction < 1.0:
        raise PerceptionConfigError(f"val_fraction must lie in [0, 1), got {val_fraction}")
    order = np.random.default_rng([seed, 0x5E6]).permutation(n)
    n_val = int(round(n * val_fraction))
    if val_fraction > 0.0:
        n_val = min(max(n_val, 1), n - 1)
    return np.sort(order[n_val:]), np.sort(order[:n_val])


def _loss(torch, logits, target, dice_weight: float):
    from torch.nn import functional as F

    bce = F.binary_cross_entropy_with_logits(logits, target)
    if dice_weight == 0.0:
        return bce
    prob = torch.sigmoid(logits)
    # Batch-level soft dice: frames whose target is empty still penalize predicted mass.
    intersection = (prob * target).sum()
    dice = 1.0 - (2.0 * intersection + 1.0) / (prob.sum() + target.sum() + 1.0)
    return bce + dice_weight * dice


def train_segmenter(
    rgb: np.ndarray,
    query_ids: np.ndarray,
    targets: np.ndarray,
    query_embeds: np.ndarray,
    *,
    epochs: int = 10,
    batch_size: int = 32,
    lr: float = 3e-3,
    seed: int = 0,
    val_fraction: float = 0.1,
    distractor_mask: np.ndarray | None = None,
    config: SegmenterConfig | None = None,
    weight_decay: float = 1e-4,
    dice_weight: float = 1.0,
    hflip: bool = True,
    num_threads: int | None = None,
    progress: Callable[[dict], None] | None = None,
    precision: str = "fp32",
):
    """Train a `TextSegmenter` on frames with heatmap targets; returns (model, metrics).

    rgb (N, H, W, 3) uint8; query_ids (N,) index `query_embeds` (Q, 384); targets (N, H, W)
    float32 in [0, 1]. A seeded split holds out `val_fraction` of the frames; `metrics` has
    the per-epoch `train_loss` / `val_loss` lists and `evaluate_segmenter`'s held-out `iou`
    and `distractor_fpr` (None without a `distractor_mask` (N,) bool or distractor frames in
    the held-out split). Loss: BCE on soft targets + `dice_weight` x batch soft dice; AdamW
    with a cosine learning-rate decay. Random horizontal flips (image and target together)
    when `hflip`. Deterministic for a seed and thread count: weights from torch's RNG seeded
    with `seed` (the caller's RNG state is restored), batch order and flips from numpy.
    `progress`, when given, is called after every epoch with a dict: epoch, epochs,
    train_loss, val_loss, seconds. The model trains in channels_last (the frames' layout,
    about 1.3x in fp32 on this CPU); `precision="bf16"` adds bf16 autocast on the forward
    (about 1.25x more where the CPU has AVX-512 BF16 / AMX; weights and loss stay fp32).
    """
    if precision not in ("fp32", "bf16"):
        raise PerceptionConfigError(f"precision must be 'fp32' or 'bf16' (resolved), got {precision!r}")
    torch = _torch()
    rgb = _check_frames(rgb)
    n = rgb.shape[0]
    query_embeds = _check_embeds(query_embeds, (config or SegmenterConfig()).embed_dim)
    query_ids = _check_query_ids(query_ids, n, query_embeds.shape[0])
    targets = np.asarray(targets, dtype=np.float32)
    if targets.shape != rgb.shape[:3]:
        raise PerceptionConfigError(f"targets must be (N, H, W) = {rgb.shape[:3]}, got {targets.shape}")
    if not np.all(np.isfinite(targets)) or targets.min(initial=0.0) < 0.0 or targets.max(initial=0.0) > 1.0:
        raise PerceptionConfigError("targets must be finite and lie in [0, 1]")
    if distractor_mask is not None:
        distractor_mask = np.asarray(distractor_mask, dtype=bool)
        if distractor_mask.shape != (n,):
            raise PerceptionConfigError(f"distractor_mask must be ({n},), got {distractor_mask.shape}")
    if epochs < 1 or batch_size < 1 or lr <= 0.0:
        raise PerceptionConfigError("epochs and batch_size must be >= 1 and lr > 0")
    if n < 2:
        raise PerceptionConfigError(f"need at least 2 frames to train the segmenter, got {n}")

    train_idx, val_idx = _split(n, val_fraction, seed)
    rng = np.random.default_rng([seed, 0xB47C4])
    embeds_t = torch.from_numpy(query_embeds)
    started = time.perf_counter()
    history_train: list[float] = []
    history_val: list[float] = []

    with _torch_threads(num_threads), torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = build_segmenter(config).to(memory_format=torch.channels_last)
        autocast = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if precision == "bf16" else contextlib.nullcontext
        steps_per_epoch = math.ceil(len(train_idx) / batch_size)
        total_steps = epochs * steps_per_epoch
        optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda step: 0.5 * (1.0 + math.cos(math.pi * min(step, total_steps) / total_steps))
        )
        for epoch in range(epochs):
            model.train()
            order = train_idx[rng.permutation(len(train_idx))]
            flips = rng.random(len(order)) < 0.5 if hflip else np.zeros(len(order), bool)
            losses = []
            weights = []
            for start in range(0, len(order), batch_size):
                batch = order[start:start + batch_size]
                flip = flips[start:start + batch_size]
                frames = rgb[batch]
                target = targets[batch]
                if flip.any():
                    frames = frames.copy()
                    target = target.copy()
                    frames[flip] = frames[flip][:, :, ::-1]
                    target[flip] = target[flip][:, :, ::-1]
                x = _to_tensor_rgb(frames)
                y = torch.from_numpy(np.ascontiguousarray(target))
                q = embeds_t[torch.from_numpy(query_ids[batch])]
                with autocast():
                    logits = model(x, q)
                loss = _loss(torch, logits.float(), y, dice_weight)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                scheduler.step()
                losses.append(float(loss.detach()))
                weights.append(len(batch))
            history_train.append(float(np.average(losses, weights=weights)))
            val_loss = None
            if len(val_idx):
                val_loss = _eval_loss(model, rgb[val_idx], query_ids[val_idx], targets[val_idx],
                                      query_embeds, dice_weight, batch_size)
            history_val.append(val_loss)
            if progress is not None:
                progress({"epoch": epoch + 1, "epochs": epochs, "train_loss": history_train[-1],
                          "val_loss": val_loss, "seconds": time.perf_counter() - started})
        model.eval()
        train_seconds = time.perf_counter() - started
        metrics: dict = {
            "train_frames": int(len(train_idx)),
            "val_frames": int(len(val_idx)),
            "parameters": count_parameters(model),
            "epochs": int(epochs),
            "train_loss": history_train,
            "val_loss": history_val,
            "train_seconds": float(train_seconds),
        }
        if len(val_idx):
            held_out = evaluate_segmenter(
                model, rgb[val_idx], query_ids[val_idx], targets[val_idx], query_embeds,
                distractor_mask[val_idx] if distractor_mask is not None else None,
                batch_size=batch_size,
            )
            metrics.update(held_out)
        else:
            metrics.update({"iou": None, "distractor_fpr": None, "distractor_frames": 0})
    return model, metrics


def _eval_loss(model, rgb, query_ids, targets, query_embeds, dice_weight, batch_size) -> float:
    torch = _torch()
    model.eval()
    total = 0.0
    with torch.no_grad():
        embeds_t = torch.from_numpy(query_embeds)
        for start in range(0, rgb.shape[0], batch_size):
            stop = min(start + batch_size, rgb.shape[0])
            logits = model(_to_tensor_rgb(rgb[start:stop]), embeds_t[torch.from_numpy(query_ids[start:stop])])
            loss = _loss(torch, logits, torch.from_numpy(np.ascontiguousarray(targets[start:stop])), dice_weight)
            total += float(loss) * (stop - start)
    model.train()
    return total / rgb.shape[0]


def confident_detection(heatmaps: np.ndarray) -> np.ndarray:
    """Per frame (B,) bool: at least DETECTION_MIN_AREA of the pixels reach DETECTION_THRESHOLD."""
    heatmaps = np.asarray(heatmaps)
    if heatmaps.ndim != 3:
        raise PerceptionConfigError(f"heatmaps must be (B, H, W), got {heatmaps.shape}")
    share = (heatmaps >= DETECTION_THRESHOLD).reshape(heatmaps.shape[0], -1).mean(axis=1)
    return share >= DETECTION_MIN_AREA


def evaluate_segmenter(
    model,
    rgb: np.ndarray,
    query_ids: np.ndarray,
    targets: np.ndarray,
    query_embeds: np.ndarray,
    distractor_mask: np.ndarray | None = None,
    *,
    batch_size: int = 64,
) -> dict:
    """Quality of a segmenter on labelled frames.

    - `iou`: pixels with prediction >= 0.5 against pixels with target > 0.5, intersection and
      union summed over all frames (frames with neither contribute nothing); None when no
      pixel of either set exists.
    - `iou_all_positive`: the IoU of predicting every pixel as target: the chance baseline.
    - `distractor_fpr`: among frames where `distractor_mask` is True (only a distractor of
      the query in view, not the true object), the share with a confident detection: at least
      DETECTION_MIN_AREA (0.5 %) of pixels at >= DETECTION_THRESHOLD (0.5). None when there
      are no such frames. `distractor_frames` counts them.
    - `miss_rate`: among frames whose target has a confident region (same rule on the target),
      the share where the prediction has none. `target_frames` counts them.
    """
    rgb = _check_frames(rgb)
    n = rgb.shape[0]
    query_embeds = _check_embeds(query_embeds, model.config.embed_dim)
    query_ids = _check_query_ids(query_ids, n, query_embeds.shape[0])
    targets = np.asarray(targets, dtype=np.float32)
    if targets.shape != rgb.shape[:3]:
        raise PerceptionConfigError(f"targets must be (N, H, W) = {rgb.shape[:3]}, got {targets.shape}")
    pred = segment(model, rgb, query_embeds[query_ids], batch_size=batch_size)
    pred_on = pred >= DETECTION_THRESHOLD
    target_on = targets > 0.5
    intersection = int(np.logical_and(pred_on, target_on).sum())
    union = int(np.logical_or(pred_on, target_on).sum())
    positives = int(target_on.sum())
    detected = confident_detection(pred)
    result = {
        "frames": int(n),
        "iou": intersection / union if union else None,
        "iou_all_positive": positives / target_on.size if positives else None,
        "bce": float(np.mean(_bce(pred, targets))) if n else None,
    }
    has_target = confident_detection(targets) if n else np.zeros(0, bool)
    result["target_frames"] = int(has_target.sum())
    result["miss_rate"] = float(np.mean(~detected[has_target])) if has_target.any() else None
    if distractor_mask is not None:
        distractor_mask = np.asarray(distractor_mask, dtype=bool)
        if distractor_mask.shape != (n,):
            raise PerceptionConfigError(f"distractor_mask must be ({n},), got {distractor_mask.shape}")
        count = int(distractor_mask.sum())
        result["distractor_frames"] = count
        result["distractor_fpr"] = float(np.mean(detected[distractor_mask])) if count else None
    else:
        result["distractor_frames"] = 0
        result["distractor_fpr"] = None
    return result


def _bce(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    p = np.clip(pred.astype(np.float64), 1e-7, 1.0 - 1e-7)
    return -(target * np.log(p) + (1.0 - target) * np.log(1.0 - p))


def save_segmenter(model, path_safetensors: str | os.PathLike, path_json: str | os.PathLike) -> None:
    """Write the weights (safetensors) and the architecture config (JSON, sorted keys)."""
    from safetensors.torch import save_file

    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    save_file(state, str(path_safetensors), metadata={"format": FORMAT})
    text = json.dumps(model.config.to_json_dict(), sort_keys=True, indent=2) + "\n"
    Path(path_json).write_text(text)


def load_segmenter(path_safetensors: str | os.PathLike, path_json: str | os.PathLike):
    """Rebuild a segmenter saved by `save_segmenter` (eval mode)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path_safetensors, path_json = Path(path_safetensors), Path(path_json)
    for path in (path_safetensors, path_json):
        if not path.is_file():
            raise PerceptionConfigError(f"segmenter file {path} does not exist")
    try:
        data = json.loads(path_json.read_text())
    except json.JSONDecodeError as error:
        raise PerceptionConfigError(f"segmenter config {path_json} is not JSON: {error}") from error
    if not isinstance(data, dict):
        raise PerceptionConfigError(f"segmenter config {path_json} is not a JSON object")
    config = SegmenterConfig.from_json_dict(data, source=str(path_json))
    model = build_segmenter(config)
    try:
        state = load_file(str(path_safetensors))
    except (SafetensorError, OSError) as error:
        raise PerceptionConfigError(f"cannot read segmenter weights {path_safetensors}: {error}") from error
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as error:
        raise PerceptionConfigError(
            f"segmenter weights {path_safetensors} do not match config {path_json}: {error}"
        ) from error
    model.eval()
    return model
