"""The repository's config fits singer.schema for every group choice, and a bad override
exits 2 naming its key before any stage runs."""

from __future__ import annotations

import dataclasses
import itertools
import re
import typing
from pathlib import Path

import pytest

from singer.pipeline.config import compose_config
from singer.pipeline.schema import validate_config
from singer.pipeline.spec import load_spec
from singer.schema import Config

ROOT = Path(__file__).resolve().parents[1]

PROFILES = ("tiny", "small", "paper")
SCENES = (["scene=room"], ["scene=ply", "scene.path=/nowhere/scene.ply"])
PERCEPTIONS = (["perception=learned"], ["perception=similarity"],
               ["perception=clipseg", "perception.clipseg.path=/nowhere/clipseg"])
EXECUTORS = ("local", "ray")


@pytest.mark.parametrize("profile", PROFILES)
def test_every_group_combination_validates(profile):
    for scene, perception, executor in itertools.product(SCENES, PERCEPTIONS, EXECUTORS):
        overrides = [f"profile={profile}", *scene, *perception, f"executor={executor}"]
        config = compose_config(ROOT / "conf", overrides)
        validate_config(config, Config)
        assert config["profile_name"] == profile and config["executor"]["kind"] == executor


def test_the_pipeline_names_the_schema_and_the_engine_group_exists():
    assert load_spec(ROOT, check_imports=False).schema == "singer.schema:Config"
    config = compose_config(ROOT / "conf", [])
    # The default (small) runs two stages at once and leaves the verify variant out (15-minute budget).
    assert config["engine"] == {"strict_env": False, "jobs": 2, "skip": ["search"]}


@pytest.mark.parametrize("profile", PROFILES)
def test_no_profile_oversubscribes_a_two_core_machine(profile):
    """Stages at once x torch threads each <= 2 cores: an oversubscribed OpenMP pool spins."""
    config = compose_config(ROOT / "conf", [f"profile={profile}"])
    assert config["engine"]["jobs"] * config["torch_threads"] <= 2


def test_foreach_variants_validate():
    """Each foreach variant's overrides compose into a config the schema accepts."""
    from singer.pipeline.engine import _override_text

    spec = load_spec(ROOT, check_imports=False)
    for stage in spec.stages.values():
        if stage.overrides:
            extra = [_override_text(k, v) for k, v in stage.overrides.items()]
            validate_config(compose_config(ROOT / "conf", ["profile=tiny", *extra]), Config)


def test_the_schema_covers_every_composed_key():
    """No schema field goes unused: the schema is the config's shape, not a superset of it. A
    field may come from one config group's option only (scene.labels from scene=ply)."""
    configs = [compose_config(ROOT / "conf", ["executor=ray"]),
               compose_config(ROOT / "conf", ["scene=ply", "scene.path=/scan.ply"]),
               compose_config(ROOT / "conf", ["scene=family"])]

    def walk(datas: list[dict], cls: type, path: str) -> None:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            having = [d[f.name] for d in datas if f.name in d]
            assert having, f"{path}{f.name} is in the schema but not in conf/"
            if dataclasses.is_dataclass(hints[f.name]):
                walk(having, hints[f.name], f"{path}{f.name}.")

    walk(configs, Config, "")


STAGE_LINE = re.compile(r"^\S+\s+(ran|cached|failed|skipped)\b", re.M)


@pytest.mark.parametrize(
    "override, key",
    [
        ("bc.epochs=abc", "bc.epochs"),
        ("camera.width=4", "camera.width"),
        ("augment.reps=-1", "augment.reps"),
        ("bc.nosuch=1", "bc.nosuch"),  # Hydra's struct mode rejects it
        ("+bc.nosuch=1", "bc.nosuch"),  # Hydra adds it; the schema rejects it
        ("perception.train.val_fraction=1.5", "perception.train.val_fraction"),
        ("executor.workers=0", "executor.workers"),
        ("iql.mode=half", "iql.mode"),
    ],
)
def test_a_bad_override_exits_2_before_any_stage_runs(project_copy, singer, tmp_path, monkeypatch, override, key):
    store = tmp_path / "store"
    monkeypatch.setenv("SINGER_STORE", str(store))
    proc = singer(project_copy, "run", "profile=tiny", override)
    assert proc.returncode == 2, f"stdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    assert key in proc.stderr
    assert not STAGE_LINE.search(proc.stdout + proc.stderr)
    assert not list((store / "actions").glob("*.json"))


def test_a_schema_error_says_what_was_expected(project_copy, singer, tmp_path, monkeypatch):
    monkeypatch.setenv("SINGER_STORE", str(tmp_path / "store"))
    proc = singer(project_copy, "run", "profile=tiny", "bc.epochs=abc")
    assert "config: bc.epochs = 'abc': expected an integer >= 1" in proc.stderr
    proc = singer(project_copy, "status", "profile=tiny", "+bc.nosuch=1")
    assert proc.returncode == 2
    assert "config: bc.nosuch = 1: unknown key" in proc.stderr and "epochs" in proc.stderr


@pytest.mark.parametrize("overrides, message", [
    (["perception=clipseg"], "perception.clipseg.path = null: the clipseg backend needs"),
    (["perception.eval_backend=clipseg"], "perception.clipseg.path = null"),
    (["expert.altitude_band_m=[1.4,1.0]"], "expert.altitude_band_m = [1.4, 1.0]: expected low <= high"),
    (["evaluate.queries=[purple cow]"], "unknown query 'purple cow'; this scene's targets are 'green clock'"),
])
def test_rules_across_keys_are_checked_before_any_stage(overrides, message):
    """What only a stage would have found (minutes in), the config check names up front."""
    from singer.pipeline.errors import PipelineError

    config = compose_config(ROOT / "conf", ["profile=tiny", *overrides])
    with pytest.raises(PipelineError, match=re.escape(message)):
        validate_config(config, Config)


def test_queries_of_a_ply_scene_come_from_its_metadata(tmp_path):
    from singer.pipeline.errors import PipelineError

    meta = tmp_path / "scene.yaml"
    meta.write_text("targets:\n  - {query: red mug}\n")
    base = ["profile=tiny", "scene=ply", f"scene.path={tmp_path / 'scene.ply'}"]
    validate_config(compose_config(ROOT / "conf", base + ["evaluate.queries=[red mug]"]), Config)
    with pytest.raises(PipelineError, match="unknown query 'boxes'; this scene's targets are 'red mug'"):
        validate_config(compose_config(ROOT / "conf", base + ["evaluate.queries=[boxes]"]), Config)
    # No readable metadata: the scene stage reports that, so the check stays silent.
    validate_config(compose_config(ROOT / "conf", ["profile=tiny", "scene=ply", "scene.path=/nowhere/s.ply",
                                                   "evaluate.queries=[boxes]"]), Config)


@pytest.mark.parametrize("override, message", [
    ("evaluate.protocol=[paper_text,refrence]",
     "evaluate.protocol[1] = 'refrence': expected one of 'paper_text', 'reference' or a mapping"),
    ("evaluate.protocol=[{name:wide,horizon:reference,success:first_entry,collision:before_success,fov:sideways,"
     "radius:goal_radius}]", "evaluate.protocol[0].fov = 'sideways': expected one of 'in_view', 'yaw', 'none'"),
    ("evaluate.protocol=[{name:wide,horizon:reference,success:first_entry,collision:before_success,fov:none}]",
     "evaluate.protocol[0].radius: missing"),
    ("evaluate.protocol=[{name:wide,horizon:reference,success:first_entry,collision:before_success,fov:none,"
     "radius:goal_radius,radius_plus:1}]", "evaluate.protocol[0].radius_plus = 1: unknown key"),
    ("evaluate.protocol=[reference,{name:reference,horizon:reference,success:first_entry,collision:any,fov:none,"
     "radius:goal_radius}]", "evaluate.protocol[1]: the name 'reference' is taken by evaluate.protocol[0]"),
    ("evaluate.protocol=[]", "evaluate.protocol = []: expected at least one protocol"),
])
def test_a_bad_protocol_is_named_by_its_key_before_any_stage(override, message):
    from singer.pipeline.errors import PipelineError

    config = compose_config(ROOT / "conf", ["profile=tiny", override])
    with pytest.raises(PipelineError, match=re.escape(message)) as error:
        validate_config(config, Config)
    assert error.value.exit_code == 2


def test_a_protocol_written_out_validates_and_resolves():
    from singer.learn.protocols import resolve

    config = compose_config(ROOT / "conf", ["profile=tiny", "evaluate.protocol=[reference,{name:facing,"
                                            "horizon:reference,success:first_entry,collision:before_success,fov:yaw,"
                                            "radius:goal_radius,radius_plus_m:0.3,yaw_limit_deg:42.5}]"])
    validate_config(config, Config)
    assert [p.name for p in resolve(config["evaluate"]["protocol"])] == ["reference", "facing"]
