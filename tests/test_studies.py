"""Every study the repository ships (conf/study/*.yaml) loads, names keys the config has, and
gives its aggregate what it needs, so `singer study NAME` cannot fail on a typo hours in."""

import importlib
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from singer.pipeline.study import load_study, study_names

ROOT = Path(__file__).resolve().parents[1]
STUDIES = study_names(ROOT)


def _config(overrides=()):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
        return OmegaConf.to_container(compose(config_name="config", overrides=list(overrides)))


def _has(cfg: dict, dotted: str) -> bool:
    node = cfg
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def test_the_repository_ships_its_studies():
    assert {"default", "scale", "iql_budget", "dagger_rounds", "verify"} <= set(STUDIES)


@pytest.mark.parametrize("name", STUDIES)
def test_a_shipped_study_names_real_keys_and_a_real_aggregate(name):
    spec = load_study(ROOT, name)
    cfg = _config()
    for member, overrides in spec.members.items():
        for override in overrides:
            key = override.split("=", 1)[0]
            if key.startswith("+") or key in ("profile", "seed", "engine.skip"):
                continue
            assert _has(cfg, key), f"study {name}, member {member}: no config key '{key}'"
    module, _, function = spec.aggregate.partition(":")
    assert callable(getattr(importlib.import_module(module), function))
    x = spec.params.get("x")
    if x is not None:  # the curve aggregates read each member's point from its overrides
        for member, overrides in spec.members.items():
            assert any(o.split("=", 1)[0].lstrip("+") == x for o in overrides), f"{member} does not set {x}"
