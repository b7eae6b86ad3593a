"""Training precision of behavioral cloning: resolving "auto" / "fp32" / "bf16", bf16 determinism,
learning in both precisions, and a contiguous (safetensors-saveable) model afterwards."""

import math

import numpy as np
import pytest
import torch

import singer.learn.bc as bc
import singer.precision as precision_module
from singer.learn.bc import PRECISIONS, bf16_supported, evaluate_command_loss, resolve_precision, train_command
from singer.policy.io import load_policy, save_policy
from singer.policy.svnet import SVNet, SVNetConfig
from singer.sim.frames import INPUT_DIM

SIZE = (24, 18)  # (W, H); SqueezeNet needs >= 17 px a side

needs_bf16 = pytest.mark.skipif(not bf16_supported(), reason="no bf16 support on this CPU")


def _rows(n: int, seed: int, first_id: int) -> dict[str, torch.Tensor]:
    """n rows whose target is a fixed function of the image (a bright blob's column) and the state."""
    g = torch.Generator().manual_seed(seed)
    w, h = SIZE
    u = torch.rand(n, generator=g)  # blob column in [0, 1)
    xx = torch.arange(w).float().view(1, 1, w)
    yy = torch.arange(h).float().view(1, h, 1)
    blob = torch.exp(-((xx - u.view(n, 1, 1) * (w - 1)) ** 2 + (yy - h / 2) ** 2) / (2 * 2.0 ** 2))
    image = torch.stack([blob, 0.5 * blob, 1.0 - blob], dim=1)  # (n, 3, H, W) in [0, 1]
    command_state = torch.randn(n, 8, generator=g) * 0.3
    target = torch.stack([0.7 + 0.5 * command_state[:, 0], 0.5 + u, -0.5 - 2.0 * command_state[:, 1], 1.0 - u], dim=1)
    assert target.shape[1] == INPUT_DIM
    return {
        "sample_id": torch.arange(first_id, first_id + n, dtype=torch.int64),
        "image": image.contiguous(),
        "vision_state": torch.randn(n, 5, generator=g) * 0.3,
        "command_state": command_state,
        "history": torch.randn(n, 75, generator=g) * 0.1,
        "centroid": torch.stack([u, torch.full((n,), 0.5), torch.full((n,), 0.1)], dim=1),
        "target": target,
    }


def _factory(rows: dict[str, torch.Tensor], batch_size: int, shuffle: bool):
    """An in-memory stream factory f(epoch): a per-epoch deterministic shuffle, like ParquetSampleStream's."""
    n = rows["target"].shape[0]

    def make(epoch: int):
        order = np.random.default_rng([0, epoch]).permutation(n) if shuffle else np.arange(n)
        for s in range(0, n, batch_size):
            idx = torch.from_numpy(order[s:s + batch_size].copy())
            yield {k: v[idx].clone() for k, v in rows.items()}
    return make


@pytest.fixture(scope="module")
def streams():
    return _factory(_rows(192, seed=1, first_id=0), 16, True), _factory(_rows(48, seed=2, first_id=1000), 24, False)


def _model(seed: int = 0) -> SVNet:
    torch.manual_seed(seed)
    model = SVNet(SVNetConfig(image_size=SIZE))
    model.freeze_history()
    return model


# -- resolve_precision ----------------------------------------------------------------------

def test_fp32_always_resolves_to_fp32(monkeypatch):
    assert resolve_precision("fp32") == "fp32"
    monkeypatch.setattr(precision_module, "bf16_supported", lambda device="cpu": False)
    assert resolve_precision("fp32") == "fp32"


def test_auto_is_bf16_exactly_where_supported(monkeypatch):
    assert resolve_precision("auto") == ("bf16" if bf16_supported() else "fp32")
    monkeypatch.setattr(precision_module, "bf16_supported", lambda device="cpu": True)
    assert resolve_precision("auto") == "bf16"
    monkeypatch.setattr(precision_module, "bf16_supported", lambda device="cpu": False)
    assert resolve_precision("auto") == "fp32"


def test_bf16_where_unsupported_raises(monkeypatch, streams):
    monkeypatch.setattr(precision_module, "bf16_supported", lambda device="cpu": False)
    with pytest.raises(ValueError, match="bf16"):
        resolve_precision("bf16")
    train, val = streams
    with pytest.raises(ValueError, match="bf16"):
        train_command(_model(), train, val, epochs=1, precision="bf16")
    with pytest.raises(ValueError, match="bf16"):
        evaluate_command_loss(_model(), val(0), precision="bf16")
    assert resolve_precision("auto") == "fp32"


@pytest.mark.parametrize("bad", ["fp16", "BF16", "", "float32", None])
def test_unknown_precision_raises(bad, streams):
    with pytest.raises(ValueError, match="precision must be one of"):
        resolve_precision(bad)
    train, val = streams
    with pytest.raises(ValueError, match="precision must be one of"):
        train_command(_model(), train, val, epochs=1, precision=bad)


def test_every_supported_precision_resolves_to_fp32_or_bf16():
    assert PRECISIONS == ("auto", "fp32", "bf16")
    for p in PRECISIONS:
        if p != "bf16" or bf16_supported():
            assert resolve_precision(p) in ("fp32", "bf16")


# -- training ---------------------------------------------------------------------------------

@needs_bf16
def test_bf16_training_is_deterministic_and_differs_from_fp32(streams):
    train, val = streams
    runs = []
    for _ in range(2):
        model = _model(3)
        best, curves = train_command(model, train, val, epochs=1, lr=1e-3, seed=7, precision="bf16")
        runs.append((best, curves, model))
    (a, ca, ma), (b, cb, mb) = runs
    assert ca == cb
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape
        assert a[k].numpy().tobytes() == b[k].numpy().tobytes(), k
    assert all(v.dtype == ma.state_dict()[k].dtype for k, v in a.items())
    assert all(v.dtype in (torch.float32, torch.int64) for v in a.values())  # weights stay fp32

    fp32_best, _ = train_command(_model(3), train, val, epochs=1, lr=1e-3, seed=7, precision="fp32")
    assert any(not torch.equal(a[k], fp32_best[k]) for k in a), "bf16 gave the fp32 weights: autocast had no effect"


@pytest.mark.parametrize("precision", ["fp32", pytest.param("bf16", marks=needs_bf16)])
def test_both_precisions_lower_the_validation_loss(precision, streams):
    train, val = streams
    model = _model(0)
    before = evaluate_command_loss(model, val(0))
    best, curves = train_command(model, train, val, epochs=2, lr=1e-3, seed=1, precision=precision)
    vals = [c["val_loss"] for c in curves]
    assert all(math.isfinite(v) for v in vals)
    assert min(vals) < 0.5 * before, (before, vals)
    # The fp32 evaluation of the trained model agrees: bf16 training did not just fit bf16 forwards.
    after = evaluate_command_loss(model, val(0), precision="fp32")
    assert after < 0.5 * before
    assert evaluate_command_loss(model, val(0), precision=precision) == pytest.approx(min(vals), rel=1e-5)


@pytest.mark.parametrize("precision", ["auto", "fp32", pytest.param("bf16", marks=needs_bf16)])
def test_trained_model_is_contiguous_and_saveable(precision, streams, tmp_path):
    train, val = streams
    model = _model(0)
    layouts = []

    def progress(row):  # called inside training: the encoder's layout while it trains
        conv = model.vision.encoder.features[0].weight
        layouts.append(conv.is_contiguous(memory_format=torch.channels_last) and not conv.is_contiguous())

    best, _ = train_command(model, train, val, epochs=1, lr=1e-3, seed=0, precision=precision, progress=progress)
    assert layouts == [True]  # channels_last while training, whatever the precision
    assert all(v.is_contiguous() for v in best.values())
    assert all(v.is_contiguous() for v in model.state_dict().values())
    assert all(p.is_contiguous() for p in model.parameters())
    assert all(torch.equal(best[k], v) for k, v in model.state_dict().items())

    weights, config = tmp_path / "policy.safetensors", tmp_path / "policy.json"
    save_policy(model, weights, config)
    loaded = load_policy(weights, config)
    assert loaded.state_dict().keys() == best.keys()
    assert all(torch.equal(best[k], v) for k, v in loaded.state_dict().items())
    # safetensors itself refuses non-contiguous tensors: the returned state dict saves as is.
    from safetensors.torch import save_file
    save_file(best, str(tmp_path / "best.safetensors"))
    assert evaluate_command_loss(loaded, val(0)) == pytest.approx(evaluate_command_loss(model, val(0)), rel=1e-6)
