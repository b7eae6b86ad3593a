"""Behavioral cloning of SV-Net: the history net on mass / thrust factors, then the command.

Streams are given as factories `f(epoch) -> iterable of batches` (epoch is 1-based), so
each epoch gets its own deterministic shuffle (see `singer.learn.data.ParquetSampleStream`).

Determinism: training seeds torch's global RNG from `seed` (dropout masks) and runs with
`torch.use_deterministic_algorithms(True, warn_only=True)`; on the CPU that makes a run
repeatable for a given seed *and thread count*: fixing `torch.set_num_threads` is the
caller's job, because float reductions split differently over threads.

Layout and precision: the vision encoder and the images train in channels_last (oneDNN's fast
layout, about 1.2x in fp32). `precision="bf16"` adds bf16 autocast, where oneDNN runs
SqueezeNet's convolutions on AMX / AVX-512 BF16 (1.3-1.5x the fp32 samples/s on the 2-core
machine, see `python -m bench policy`); weights, Adam state and losses stay fp32. `"auto"` picks bf16 where the CPU (or GPU) supports it, else fp32.
Both are deterministic run to run for a seed and thread count.
"""

from __future__ import annotations

import contextlib
import math
import resource
import sys
from collections.abc import Callable, Iterable

import numpy as np
import torch
from torch import nn

from singer.policy.svnet import SVNet
from singer.precision import PRECISIONS, bf16_supported, resolve_precision  # noqa: F401 (re-exported)

StreamFactory = Callable[[int], Iterable[dict[str, torch.Tensor]]]
Progress = Callable[[dict], None] | None


class TrainingDivergedError(ValueError):
    """A loss became NaN or inf; the CLI maps it to exit code 2 (bad input / settings)."""

    exit_code = 2


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, MiB."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024.0 * 1024.0) if sys.platform == "darwin" else peak / 1024.0


@contextlib.contextmanager
def deterministic(seed: int):
    """Seed torch and turn on deterministic kernels for the duration; restores the flag after."""
    previous = torch.are_deterministic_algorithms_enabled()
    previous_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    torch.manual_seed(int(seed))
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(previous, warn_only=previous_warn)


def _autocast(precision: str, device: torch.device):
    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def _set_memory_format(model: SVNet, training: bool) -> None:
    """channels_last for the vision encoder while it trains (oneDNN's fast layout: about 1.2x
    in fp32 and what bf16 needs), the default layout after."""
    model.vision.encoder.to(memory_format=torch.channels_last if training else torch.contiguous_format)


def _to(batch: dict[str, torch.Tensor], device: torch.device, precision: str = "fp32") -> dict[str, torch.Tensor]:
    out = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
    if "image" in out:
        out["image"] = out["image"].contiguous(memory_format=torch.channels_last)
    return out


def state_dict_copy(module: nn.Module) -> dict[str, torch.Tensor]:
    """A CPU copy in the default (contiguous) layout, whatever layout training used."""
    return {k: v.detach().to("cpu").clone(memory_format=torch.contiguous_format) for k, v in module.state_dict().items()}


def _check_finite(loss: torch.Tensor, phase: str, epoch: int, where: str) -> None:
    value = float(loss.detach())
    if not math.isfinite(value):
        raise TrainingDivergedError(f"{phase} training diverged: {where} loss is {value} at epoch {epoch} "
                                    "(lower the learning rate or check the data for NaN/inf)")


class FrozenVisionCache:
    """Vision features of a frozen encoder, by sample_id, computed once per sample.

    Valid only while the vision part stays frozen and sample ids are unique across the data
    (DAgger's aggregated rows must get new ids). 128 floats a sample: ~80 MB for 158K."""

    def __init__(self, model: SVNet) -> None:
        if not model.is_frozen("vision"):
            raise ValueError("FrozenVisionCache needs the vision part frozen")
        self.model = model
        self._features: dict[int, torch.Tensor] = {}

    def __len__(self) -> int:
        return len(self._features)

    def preload(self, sample_ids, features) -> None:
        """Take features computed earlier (`vision_features`) for these sample ids."""
        features = torch.as_tensor(np.asarray(features, dtype=np.float32))
        ids = np.asarray(sample_ids, dtype=np.int64).reshape(-1)
        if features.ndim != 2 or features.shape[0] != ids.size:
            raise ValueError(f"preload needs (N, F) features for N ids, got {tuple(features.shape)} for {ids.size}")
        for i, sample_id in enumerate(ids.tolist()):
            self._features[sample_id] = features[i]

    def features(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        ids = batch["sample_id"].tolist()
        missing = [i for i, s in enumerate(ids) if s not in self._features]
        if missing:
            if "image" not in batch:
                raise ValueError("batches need images (stream load_images=True) for samples not yet cached")
            sel = torch.tensor(missing, device=batch["image"].device)
            with torch.no_grad():
                feats = self.model.vision(batch["image"][sel], batch["vision_state"][sel])
            for j, i in enumerate(missing):
                self._features[ids[i]] = feats[j].to(torch.float32, copy=True)  # one dtype whatever the autocast
        return torch.stack([self._features[s] for s in ids])


def vision_features(model: SVNet, stream: Iterable[dict[str, torch.Tensor]], precision: str = "fp32"
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(sample ids (N,), features (N, F) float32) of the vision part in eval mode, batch by
    batch in the stream's order. For a frozen encoder: with a fixed stream (no shuffle, fixed
    batch size) the features are a pure function of the weights and the data, so they can be
    computed once, stored, and preloaded into a `FrozenVisionCache` by later trainings."""
    precision = resolve_precision(precision, _device_of(model))
    was_training = model.training
    model.eval()
    device = _device_of(model)
    ids, feats = [], []
    encoder = model.vision.encoder
    encoder.to(memory_format=torch.channels_last)
    try:
        with torch.no_grad():
            for batch in stream:
                batch = _to(batch, device, precision)
                with _autocast(precision, device):
                    out = model.vision(batch["image"], batch["vision_state"])
                ids.append(batch["sample_id"].cpu().numpy())
                feats.append(out.float().cpu().numpy())
    finally:
        model.train(was_training)
    if not ids:
        return np.zeros(0, np.int64), np.zeros((0, model.config.vision_hidden[-1]), np.float32)
    return np.concatenate(ids).astype(np.int64), np.concatenate(feats).astype(np.float32)


def _command_output(model: SVNet, batch: dict[str, torch.Tensor], cache: FrozenVisionCache | None = None) -> torch.Tensor:
    if cache is not None:
        return model(None, batch["vision_state"], batch["command_state"], batch["history"], batch.get("centroid"),
                     vision_features=cache.features(batch))
    if "image" not in batch:
        raise ValueError("command training needs batches with images (stream load_images=True)")
    return model(batch["image"], batch["vision_state"], batch["command_state"], batch["history"], batch.get("centroid"))


def _command_and_arrival(model: SVNet, batch: dict[str, torch.Tensor], cache: FrozenVisionCache | None = None):
    if cache is not None:
        return model.forward_with_arrival(None, batch["vision_state"], batch["command_state"], batch["history"],
                                          batch.get("centroid"), vision_features=cache.features(batch))
    if "image" not in batch:
        raise ValueError("command training needs batches with images (stream load_images=True)")
    return model.forward_with_arrival(batch["image"], batch["vision_state"], batch["command_state"], batch["history"],
                                      batch.get("centroid"))


def _arrival_bce(logit: torch.Tensor, batch: dict[str, torch.Tensor], reduction: str = "mean") -> torch.Tensor:
    if "arrival" not in batch:
        raise ValueError("this policy has an arrival output: its training batches need arrival labels "
                         "(samples with an 'arrival' column, streams with load_arrival=True)")
    return nn.functional.binary_cross_entropy_with_logits(logit.float(), batch["arrival"].float(), reduction=reduction)


def evaluate_arrival_losses(model: SVNet, stream: Iterable[dict[str, torch.Tensor]], cache: FrozenVisionCache | None = None,
                            precision: str = "fp32", arrival_weight: float = 1.0) -> dict:
    """{val_loss: command MSE + arrival_weight * arrival BCE, val_command_loss, val_arrival_loss}
    over the stream (per element / per row), eval mode, under `precision`."""
    precision = resolve_precision(precision, _device_of(model))
    was_training = model.training
    model.eval()
    device = _device_of(model)
    squared, elements, bce, rows = 0.0, 0, 0.0, 0
    with torch.no_grad():
        for batch in stream:
            batch = _to(batch, device, precision)
            with _autocast(precision, device):
                out, logit = _command_and_arrival(model, batch, cache)
            squared += float(nn.functional.mse_loss(out.float(), batch["target"].float(), reduction="sum"))
            elements += batch["target"].numel()
            bce += float(_arrival_bce(logit, batch, reduction="sum"))
            rows += logit.shape[0]
    model.train(was_training)
    if rows == 0:
        raise ValueError("validation stream yielded no rows (empty validation split?)")
    command, arrival = squared / elements, bce / rows
    return {"val_loss": command + arrival_weight * arrival, "val_command_loss": command, "val_arrival_loss": arrival}


def _device_of(model: nn.Module) -> torch.device:
    return next(model.parameters()).device


def _mean_squared_error(model: SVNet, stream: Iterable[dict[str, torch.Tensor]],
                        predict: Callable[[dict[str, torch.Tensor]], tuple[torch.Tensor, torch.Tensor]],
                        precision: str = "fp32") -> float:
    """Per-element MSE of `predict(batch) -> (prediction, target)` over the stream, eval mode,
    on the model's device, forwards under `precision` ("fp32" | "bf16", resolved); the
    model's train/eval mode is restored after."""
    was_training = model.training
    model.eval()
    device = _device_of(model)
    total, count = 0.0, 0
    with torch.no_grad():
        for batch in stream:
            with _autocast(precision, device):
                pred, target = predict(_to(batch, device, precision))
            total += float(nn.functional.mse_loss(pred.float(), target.float(), reduction="sum"))
            count += target.numel()
    model.train(was_training)
    if count == 0:
        raise ValueError("validation stream yielded no rows (empty validation split?)")
    return total / count


def evaluate_command_loss(model: SVNet, stream: Iterable[dict[str, torch.Tensor]], cache: FrozenVisionCache | None = None,
                          precision: str = "fp32") -> float:
    """Mean squared error (per element) of the commands against the expert's, eval mode,
    on the model's device, under `precision` (one of PRECISIONS)."""
    precision = resolve_precision(precision, _device_of(model))
    return _mean_squared_error(model, stream, lambda batch: (_command_output(model, batch, cache), batch["target"]),
                               precision)


def evaluate_history_loss(model: SVNet, stream: Iterable[dict[str, torch.Tensor]]) -> float:
    """Mean squared error (per element) of the predicted mass / thrust factors."""
    return _mean_squared_error(
        model, stream, lambda batch: (model.history.predict_factors(batch["history"]), batch["mass_thrust"]))


def _fit_best_epoch(
    trained: nn.Module,
    params: Iterable[nn.Parameter],
    train_stream_factory: StreamFactory,
    val_stream_factory: StreamFactory,
    training_loss: Callable[[dict[str, torch.Tensor]], tuple[torch.Tensor, int]],
    validation_loss: Callable[[Iterable[dict[str, torch.Tensor]]], float],
    *,
    epochs: int,
    lr: float,
    progress: Progress,
    seed: int,
    phase: str,
    device: torch.device | str,
    precision: str = "fp32",
) -> tuple[dict[str, torch.Tensor], list[dict]]:
    """Adam over `params` for `epochs`; `training_loss(batch) -> (loss, rows)` per batch,
    `validation_loss(stream)` per epoch. Loads the best-validation weights into `trained` and
    returns them (on the CPU) with the curve rows {phase, epoch, train_loss, val_loss}.
    `precision` ("fp32" | "bf16", resolved) sets the autocast of the training forwards."""
    device = torch.device(device)
    curves: list[dict] = []
    with deterministic(seed):
        opt = torch.optim.Adam(params, lr=lr)
        best_val, best_state = math.inf, state_dict_copy(trained)
        for epoch in range(1, epochs + 1):
            trained.train()
            total, count = 0.0, 0
            for batch in train_stream_factory(epoch):
                with _autocast(precision, device):
                    loss, n = training_loss(_to(batch, device, precision))
                _check_finite(loss, phase, epoch, "training")
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                total += loss.item() * n
                count += n
            if count == 0:
                raise ValueError("training stream yielded no batches (empty training split?)")
            val = validation_loss(val_stream_factory(epoch))
            extra = {}
            if isinstance(val, dict):  # the total plus its parts, logged beside it
                extra = {k: float(v) for k, v in val.items() if k != "val_loss"}
                val = float(val["val_loss"])
            _check_finite(torch.tensor(val), phase, epoch, "validation")
            row = {"phase": phase, "epoch": epoch, "train_loss": total / count, "val_loss": val, **extra}
            curves.append(row)
            if progress is not None:
                progress(dict(row))
            if val < best_val:
                best_val, best_state = val, state_dict_copy(trained)
        trained.load_state_dict(best_state)
    return best_state, curves


def train_history_net(
    model: SVNet,
    train_stream_factory: StreamFactory,
    val_stream_factory: StreamFactory,
    epochs: int,
    lr: float = 1e-3,
    progress: Progress = None,
    *,
    seed: int = 0,
    device: str | torch.device = "cpu",
) -> list[dict]:
    """MSE on the (mass factor, thrust factor) labels with Adam over the history net only;
    keep the best-validation epoch, then freeze the history net. Returns the curve rows
    {phase: "history", epoch, train_loss, val_loss}. Batches need no images."""
    if epochs < 1:
        raise ValueError(f"epochs must be >= 1, got {epochs}")
    if model.is_frozen("history"):
        model.unfreeze("history")

    def training_loss(batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, int]:
        pred = model.history.predict_factors(batch["history"])
        return nn.functional.mse_loss(pred, batch["mass_thrust"]), batch["mass_thrust"].shape[0]

    _, curves = _fit_best_epoch(
        model.history, model.history.parameters(), train_stream_factory, val_stream_factory, training_loss,
        lambda stream: evaluate_history_loss(model, stream),
        epochs=epochs, lr=lr, progress=progress, seed=seed, phase="history", device=device)
    model.freeze_history()
    return curves


def train_command(
    model: SVNet,
    train_stream_factory: StreamFactory,
    val_stream_factory: StreamFactory,
    *,
    epochs: int,
    lr: float = 1e-4,
    freeze_vision: bool = False,
    progress: Progress = None,
    seed: int = 0,
    phase: str = "command",
    cache_frozen_vision: bool = True,
    device: str | torch.device = "cpu",
    precision: str = "fp32",
    vision_cache: FrozenVisionCache | None = None,
    arrival_weight: float = 1.0,
) -> tuple[dict[str, torch.Tensor], list[dict]]:
    """MSE to the expert command with Adam over the vision and command parts (the history net
    is never updated here: it is frozen first). With freeze_vision the vision encoder is
    frozen too (and stays frozen, as DAgger wants). The best-validation epoch's weights are
    loaded into `model` and returned as a state dict, with the curve rows
    {phase, epoch, train_loss, val_loss}.

    With the vision part frozen and cache_frozen_vision, its features are computed once per
    sample_id for the whole call (see FrozenVisionCache): a DAgger retrain of 10 epochs then
    costs about one vision pass. Sample ids must be unique across the streams' rows.
    The model is moved to `device`; the returned state dict is on the CPU. `precision`: one
    of PRECISIONS (see the module docstring); the model is left in the default layout.

    A model with an arrival output (config.arrival) also learns it: the loss is the command
    MSE plus `arrival_weight` times the binary cross-entropy of the arrival logit against
    the batches' `arrival` labels (streams with load_arrival=True). Validation rows then log
    val_command_loss and val_arrival_loss beside their sum, val_loss, which picks the epoch."""
    if epochs < 1:
        raise ValueError(f"epochs must be >= 1, got {epochs}")
    if not (math.isfinite(arrival_weight) and arrival_weight >= 0):
        raise ValueError(f"arrival_weight must be a finite number >= 0, got {arrival_weight!r}")
    device = torch.device(device)
    precision = resolve_precision(precision, device)
    model.to(device)
    model.freeze_history()
    if freeze_vision:
        model.freeze_vision()
    cache = FrozenVisionCache(model) if cache_frozen_vision and model.is_frozen("vision") else None
    if vision_cache is not None:
        if not model.is_frozen("vision"):
            raise ValueError("vision_cache needs the vision part frozen (freeze_vision=True)")
        if vision_cache.model is not model:
            raise ValueError("vision_cache was built for another model")
        cache = vision_cache
    # Only the command MLP trains on cached features: bf16 autocast there is overhead, not speed.
    head_precision = "fp32" if cache is not None else precision
    params = [p for name, p in model.named_parameters() if p.requires_grad and not name.startswith("history.")]
    if not params:
        raise ValueError("nothing to train: every part of the model is frozen")

    with_arrival = model.arrival is not None

    def training_loss(batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, int]:
        if with_arrival:
            out, logit = _command_and_arrival(model, batch, cache)
            loss = nn.functional.mse_loss(out, batch["target"]) + arrival_weight * _arrival_bce(logit, batch)
            return loss, batch["target"].shape[0]
        out = _command_output(model, batch, cache)
        return nn.functional.mse_loss(out, batch["target"]), batch["target"].shape[0]

    def validation_loss(stream):
        if with_arrival:
            return evaluate_arrival_losses(model, stream, cache, head_precision, arrival_weight)
        return evaluate_command_loss(model, stream, cache, head_precision)

    _set_memory_format(model, True)
    try:
        best_state, curves = _fit_best_epoch(
            model, params, train_stream_factory, val_stream_factory, training_loss,
            validation_loss,
            epochs=epochs, lr=lr, progress=progress, seed=seed, phase=phase, device=device, precision=head_precision)
    finally:
        _set_memory_format(model, False)
    model.eval()
    return best_state, curves
