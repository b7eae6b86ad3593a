import json

import pytest
import torch
from safetensors.torch import load_file

from singer.policy.io import load_policy, load_policy_meta, save_policy
from singer.policy.svnet import SVNet, SVNetConfig


def test_round_trip_gives_identical_outputs_and_bytes(tmp_path):
    torch.manual_seed(3)
    model = SVNet(SVNetConfig(image_size=(32, 20), image_kind="rgb", centroid=False))
    model.freeze_history()
    save_policy(model, tmp_path / "w.safetensors", tmp_path / "c.json", {"variant": "plain", "best_epoch": 4})
    loaded = load_policy(tmp_path / "w.safetensors", tmp_path / "c.json")
    assert loaded.config == model.config and loaded.frozen_parts == ("history",) and not loaded.training
    model.eval()
    g = torch.Generator().manual_seed(1)
    args = (torch.rand(2, 3, 20, 32, generator=g), torch.rand(2, 5, generator=g), torch.rand(2, 8, generator=g),
            torch.rand(2, 75, generator=g))
    with torch.no_grad():
        assert torch.equal(model(*args), loaded(*args))
    assert load_policy_meta(tmp_path / "c.json") == {"variant": "plain", "best_epoch": 4}
    assert set(load_file(str(tmp_path / "w.safetensors"))) == set(model.state_dict())
    # the same model writes the same bytes (content-addressed store, early cutoff)
    save_policy(loaded, tmp_path / "w2.safetensors", tmp_path / "c2.json", {"variant": "plain", "best_epoch": 4})
    assert (tmp_path / "w.safetensors").read_bytes() == (tmp_path / "w2.safetensors").read_bytes()
    assert (tmp_path / "c.json").read_text() == (tmp_path / "c2.json").read_text()


def test_bad_files_are_named(tmp_path):
    model = SVNet(SVNetConfig(image_size=(32, 20)))
    save_policy(model, tmp_path / "w.safetensors", tmp_path / "c.json", {})
    doc = json.loads((tmp_path / "c.json").read_text())
    doc["config"]["centroid"] = False  # command head width no longer matches the weights
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="do not fit"):
        load_policy(tmp_path / "w.safetensors", tmp_path / "bad.json")
    (tmp_path / "other.json").write_text(json.dumps({"format": "something"}))
    with pytest.raises(ValueError, match="format"):
        load_policy(tmp_path / "w.safetensors", tmp_path / "other.json")
    with pytest.raises(ValueError, match="JSON"):
        save_policy(model, tmp_path / "x.safetensors", tmp_path / "x.json", {"bad": object()})
