"""ctx.cfg: the params-restricted, read-only config view; Hydra composition and sweeps."""

from __future__ import annotations

import pickle

import pytest

from singer.pipeline.config import ConfigView, declared_tree, expand_sweep, restrict
from singer.pipeline.errors import UndeclaredParamError

CONFIG = {
    "seed": 3,
    "bc": {"epochs": 10, "lr": 0.001, "layers": [4, 8]},
    "scene": {"objects": [{"name": "clock"}], "size": 5},
    "model": {"width": 4},
}


def view(params):
    paths = params + ["seed"]
    return ConfigView(restrict(CONFIG, paths), declared_tree(paths), "bc", params)


def test_declared_subtrees_read_by_attribute_and_item():
    cfg = view(["bc", "scene.objects"])
    assert cfg.bc.epochs == 10 and cfg["bc"]["lr"] == 0.001
    assert cfg.bc.layers == (4, 8)
    assert cfg.scene.objects[0]["name"] == "clock"
    assert cfg.seed == 3
    assert cfg.bc.get("missing", 7) == 7
    assert cfg.to_dict() == {"bc": CONFIG["bc"], "scene": {"objects": [{"name": "clock"}]}, "seed": 3}


def test_undeclared_keys_raise_naming_the_key():
    cfg = view(["bc", "scene.objects"])
    with pytest.raises(UndeclaredParamError, match="'model'.*params:"):
        cfg.model
    with pytest.raises(UndeclaredParamError, match="scene.size"):
        cfg["scene"]["size"]
    with pytest.raises(KeyError):
        cfg["model"]
    with pytest.raises(AttributeError):
        cfg.model
    with pytest.raises(UndeclaredParamError):
        cfg.get("model", None)  # a default does not make an undeclared read legal


def test_view_is_read_only_and_pickles_to_plain_data():
    cfg = view(["bc"])
    with pytest.raises(TypeError):
        cfg.bc = 1
    with pytest.raises(TypeError):
        cfg["bc"] = 1
    assert pickle.loads(pickle.dumps(cfg.bc)) == CONFIG["bc"]


def test_sweep_is_the_cartesian_product():
    members = expand_sweep(["a=1,2", "b=x,y", "c=3"])
    assert sorted(members) == sorted([
        ["a=1", "b=x", "c=3"], ["a=1", "b=y", "c=3"], ["a=2", "b=x", "c=3"], ["a=2", "b=y", "c=3"],
    ])
