"""Policy weights as safetensors plus a JSON config: loading never unpickles anything."""

from __future__ import annotations

import json
from pathlib import Path

from safetensors.torch import load_file, save_file

from singer.policy.svnet import SVNet, SVNetConfig

POLICY_FORMAT = "singer.svnet/1"


def save_policy(model: SVNet, weights_path, config_path, extra_meta: dict | None = None) -> None:
    """Write the weights (safetensors) and {format, config, frozen, meta} (JSON, sorted keys).

    `extra_meta` must be JSON-serializable (variant, epochs, best epoch, ...). The same model
    gives the same bytes, so the store's early cutoff works on policies too.
    """
    if not isinstance(model, SVNet):
        raise TypeError(f"save_policy expects an SVNet, got {type(model).__name__}")
    tensors = {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()}
    save_file(tensors, str(weights_path))
    doc = {
        "format": POLICY_FORMAT,
        "config": model.config.to_dict(),
        "frozen": list(model.frozen_parts),
        "meta": dict(extra_meta or {}),
    }
    try:
        text = json.dumps(doc, sort_keys=True, indent=2, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(f"extra_meta is not plain JSON: {e}") from e
    Path(config_path).write_text(text + "\n")


def load_policy_config(config_path) -> dict:
    path = Path(config_path)
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(doc, dict) or doc.get("format") != POLICY_FORMAT:
        raise ValueError(f"{path}: not a policy config of format {POLICY_FORMAT!r}")
    return doc


def load_policy(weights_path, config_path) -> SVNet:
    """Rebuild the SVNet from its JSON config and load the safetensors weights (strict); eval mode."""
    doc = load_policy_config(config_path)
    model = SVNet(SVNetConfig.from_dict(doc["config"]))
    tensors = load_file(str(weights_path), device="cpu")
    expected = set(model.state_dict())
    if set(tensors) != expected:
        missing, extra = sorted(expected - set(tensors)), sorted(set(tensors) - expected)
        raise ValueError(f"{weights_path}: weights do not match the config (missing {missing[:5]}, unexpected {extra[:5]})")
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as e:
        raise ValueError(f"{weights_path}: weights do not fit the config in {config_path}: {e}") from e
    frozen = doc.get("frozen", [])
    if frozen:
        model.freeze(*frozen)
    model.eval()
    return model


def load_policy_meta(config_path) -> dict:
    return load_policy_config(config_path).get("meta", {})

