"""Typed config: the generic validator, and the engine's `schema:` hook (on the toy project)."""

from __future__ import annotations  # the validator must resolve string annotations

import sys
from dataclasses import dataclass, field
from typing import Any, Literal

import pytest

from singer.pipeline.errors import PipelineError
from singer.pipeline.schema import load_schema, validate_config
from singer.pipeline.spec import load_spec


@dataclass
class Inner:
    rate: float = field(metadata={"gt": 0.0})
    fraction: float = field(metadata={"ge": 0.0, "le": 1.0})


@dataclass
class Scalars:
    count: int = field(metadata={"ge": 1})
    ratio: float = field()
    flag: bool = field()
    name: str = field()
    maybe: int | None = field(metadata={"ge": 0})
    mode: Literal["full", "head"] = field()
    anything: Any = field()
    inner: Inner = field()
    items: list[str] = field()
    band: tuple[float, float] = field(metadata={"ge": 0.0})
    many: tuple[int, ...] = field()
    table: dict[str, int] = field()
    either: int | str = field()
    optional_key: str | None = None  # a default: the key may be absent


def good(**changes) -> dict:
    data = {
        "count": 3, "ratio": 0.5, "flag": True, "name": "x", "maybe": None, "mode": "full", "anything": [1, {"a": 2}],
        "inner": {"rate": 1e-3, "fraction": 0.25}, "items": ["a", "b"], "band": [1.0, 1.4], "many": [1, 2, 3],
        "table": {"a": 1}, "either": 1,
    }
    data.update(changes)
    return data


def problems(data: dict, schema=Scalars) -> str:
    with pytest.raises(PipelineError) as info:
        validate_config(data, schema)
    assert info.value.exit_code == 2
    return str(info.value)


def test_a_matching_config_passes():
    validate_config(good(), Scalars)
    validate_config(good(maybe=0, ratio=2, either="s", band=(0, 3), optional_key="k", anything=None), Scalars)


@pytest.mark.parametrize(
    "key, value, expected",
    [
        ("count", "abc", "config: count = 'abc': expected an integer >= 1"),
        ("count", 0, "config: count = 0: expected an integer >= 1"),
        ("count", 2.0, "config: count = 2.0: expected an integer >= 1"),  # no floats for ints
        ("count", True, "config: count = true: expected an integer >= 1"),  # bool is not an int
        ("ratio", "1", "config: ratio = '1': expected a number"),
        ("ratio", False, "config: ratio = false: expected a number"),
        ("flag", 1, "config: flag = 1: expected a boolean (true or false)"),
        ("flag", "true", "config: flag = 'true': expected a boolean"),
        ("name", 5, "config: name = 5: expected a string"),
        ("name", None, "config: name = null: expected a string"),
        ("maybe", -1, "config: maybe = -1: expected an integer >= 0 or null"),
        ("maybe", "x", "config: maybe = 'x': expected an integer >= 0 or null"),
        ("mode", "half", "config: mode = 'half': expected one of 'full', 'head'"),
        ("items", "a", "config: items = 'a': expected a list"),
        ("items", ["a", 3], "config: items[1] = 3: expected a string"),
        ("band", [1.0], "config: band = [1.0]: expected a list of 2 items"),
        ("band", [1.0, -2.0], "config: band[1] = -2.0: expected a number >= 0"),
        ("many", [1, "2"], "config: many[1] = '2': expected an integer"),
        ("table", {"a": "b"}, "config: table.a = 'b': expected an integer"),
        ("table", [1], "config: table = [1]: expected a mapping"),
        ("either", 1.5, "config: either = 1.5: expected an integer or a string"),
        ("inner", 3, "config: inner = 3: expected a mapping"),
        ("optional_key", 3, "config: optional_key = 3: expected a string or null"),
    ],
)
def test_a_wrong_value_names_the_key_the_value_and_what_was_expected(key, value, expected):
    assert expected in problems(good(**{key: value}))


@pytest.mark.parametrize(
    "inner, expected",
    [
        ({"rate": 0.0, "fraction": 0.5}, "config: inner.rate = 0.0: expected a number > 0"),
        ({"rate": -1, "fraction": 0.5}, "config: inner.rate = -1: expected a number > 0"),
        ({"rate": 1, "fraction": 1.5}, "config: inner.fraction = 1.5: expected a number in [0, 1]"),
        ({"rate": 1, "fraction": -0.1}, "config: inner.fraction = -0.1: expected a number in [0, 1]"),
        ({"rate": float("nan"), "fraction": 0.5}, "config: inner.rate = nan: expected a number > 0"),
    ],
)
def test_ranges_hold_in_nested_groups(inner, expected):
    assert expected in problems(good(inner=inner))


def test_bounds_are_inclusive_or_exclusive_as_declared():
    validate_config(good(inner={"rate": 1e-9, "fraction": 0}), Scalars)
    validate_config(good(inner={"rate": 1, "fraction": 1}), Scalars)

    @dataclass
    class Open:
        x: float = field(metadata={"gt": 0, "lt": 1})
        y: int = field(metadata={"le": 3})

    validate_config({"x": 0.5, "y": -10}, Open)
    assert "config: x = 1: expected a number in (0, 1)" in problems({"x": 1, "y": 3}, Open)
    assert "config: y = 4: expected an integer <= 3" in problems({"x": 0.5, "y": 4}, Open)


def test_an_unknown_key_is_named_with_the_allowed_ones():
    message = problems(good(inner={"rate": 1, "fraction": 0.5, "nosuch": 1}))
    assert "config: inner.nosuch = 1: unknown key (inner has: fraction, rate)" in message
    message = problems(good(extra="x"))
    assert "config: extra = 'x': unknown key" in message and "count" in message


def test_a_missing_key_is_named_and_a_defaulted_one_may_be_absent():
    data = good()
    del data["count"]
    del data["inner"]["fraction"]
    message = problems(data)
    assert "config: count: missing (expected an integer >= 1)" in message
    assert "config: inner.fraction: missing" in message
    assert "optional_key" not in message


def test_every_problem_gets_its_own_line():
    message = problems(good(count=0, mode="x", inner={"rate": 1}))
    lines = message.splitlines()
    assert len(lines) == 3 and all(line.startswith("config: ") for line in lines)
    assert any("count" in line for line in lines) and any("mode" in line for line in lines)
    assert any("inner.fraction" in line for line in lines)


def test_the_top_level_must_be_a_mapping_and_the_schema_a_dataclass():
    assert "expected a mapping" in problems([1, 2])
    with pytest.raises(PipelineError, match="not a dataclass"):
        validate_config({}, dict)


def test_an_unsupported_annotation_is_a_schema_error():
    @dataclass
    class Weird:
        x: complex

    with pytest.raises(PipelineError, match="unsupported annotation"):
        validate_config({"x": 1}, Weird)


def test_load_schema_resolves_module_attribute():
    assert load_schema(f"{__name__}:Scalars") is Scalars
    with pytest.raises(PipelineError, match="does not import"):
        load_schema("no_such_module_xyz:Config")
    with pytest.raises(PipelineError, match="is missing"):
        load_schema(f"{__name__}:Nothing")
    with pytest.raises(PipelineError, match="not a dataclass"):
        load_schema(f"{__name__}:good")


# ---- the engine's hook, on the toy project ---------------------------------------------------
TOY_SCHEMA = '''
from dataclasses import dataclass, field
from typing import Literal


@dataclass
class Numbers:
    count: int = field(metadata={"ge": 1})
    note: str = field()


@dataclass
class Square:
    power: int = field()
    fail: Literal["none", "error", "bad_input"] = field()


@dataclass
class Model:
    width: int = field(metadata={"ge": 1, "le": 64})
    depth: int = field(metadata={"ge": 1})


@dataclass
class Evaluate:
    threshold: float = field(metadata={"ge": 0, "le": 1})


@dataclass
class Rounds:
    count: int = field(metadata={"ge": 0})
    sleep_s: float = field(metadata={"ge": 0})


@dataclass
class Executor:
    kind: Literal["local", "ray"] = field()
    workers: int | None = field(metadata={"ge": 1})
    address: str | None = None


@dataclass
class Config:
    seed: int = field()
    numbers: Numbers = field()
    square: Square = field()
    model: Model = field()
    evaluate: Evaluate = field()
    rounds: Rounds = field()
    executor: Executor = field()
'''


@pytest.fixture
def typed_toy(toy):
    """The toy project with `schema: toyschema:Config` (a fresh import each test)."""
    (toy / "toyschema.py").write_text(TOY_SCHEMA)
    (toy / "pipeline.yaml").write_text("schema: toyschema:Config\n" + (toy / "pipeline.yaml").read_text())
    sys.modules.pop("toyschema", None)
    yield toy
    sys.modules.pop("toyschema", None)


def test_the_spec_reads_the_schema_key(typed_toy):
    assert load_spec(typed_toy, check_imports=False).schema == "toyschema:Config"


def test_without_a_schema_key_nothing_is_checked(toy):
    from singer.pipeline.engine import Project

    assert load_spec(toy, check_imports=False).schema is None
    Project(toy, ["+model.extra=1"])  # unchecked: the toy project has no schema


@pytest.mark.parametrize("value", [["a", "b"], 3, {"module": "x"}, "no_colon", "a:b:c"])
def test_a_malformed_schema_key_is_an_error(toy, value):
    import yaml

    (toy / "pipeline.yaml").write_text(yaml.safe_dump({"schema": value}) + (toy / "pipeline.yaml").read_text())
    with pytest.raises(PipelineError, match="`schema` must be 'module:attribute'"):
        load_spec(toy, check_imports=False)


def test_a_valid_config_passes_and_bad_overrides_fail_before_anything_runs(typed_toy, run_statuses, calls):
    from singer.pipeline.engine import Project

    Project(typed_toy, ["model.width=8"])
    for override, needle in [
        ("numbers.count=abc", "config: numbers.count = 'abc': expected an integer >= 1"),
        ("evaluate.threshold=1.5", "config: evaluate.threshold = 1.5: expected a number in [0, 1]"),
        ("+square.nosuch=1", "config: square.nosuch = 1: unknown key"),
        ("square.fail=sometimes", "config: square.fail = 'sometimes': expected one of"),
    ]:
        with pytest.raises(PipelineError) as info:
            run_statuses(typed_toy, override)
        assert needle in str(info.value)
    assert calls(typed_toy) == []  # no stage ran
    assert not list((typed_toy / "artifacts" / "actions").glob("*.json"))


def test_a_foreach_variant_config_is_checked_too(typed_toy):
    from singer.pipeline.engine import Project

    spec = typed_toy / "pipeline.yaml"
    spec.write_text(spec.read_text().replace("large: {model.width: 64}", "large: {model.width: 640}"))
    with pytest.raises(PipelineError) as info:
        Project(typed_toy)
    message = str(info.value)
    assert "stage 'train@large'" in message and "model.width = 640: expected an integer in [1, 64]" in message


def test_a_schema_module_that_fails_to_import_is_bad_input(typed_toy, singer):
    (typed_toy / "toyschema.py").write_text("import no_such_dependency_xyz\n")
    proc = singer(typed_toy, "run")
    assert proc.returncode == 2, proc.stderr
    assert "schema 'toyschema:Config' does not import" in proc.stderr and "no_such_dependency_xyz" in proc.stderr


def test_the_cli_exits_2_naming_the_key(typed_toy, singer, calls):
    proc = singer(typed_toy, "run", "model.depth=0")
    assert proc.returncode == 2, proc.stderr
    assert "model.depth = 0: expected an integer >= 1" in proc.stderr
    assert calls(typed_toy) == []


@dataclass
class Spelled:
    name: str = field()
    rate: float = field(metadata={"gt": 0.0})


@dataclass
class Named:
    entries: list[Literal["a", "b"] | Spelled] = field()


def test_a_mapping_against_a_name_or_schema_union_gets_the_schemas_own_messages():
    validate_config({"entries": ["a", {"name": "x", "rate": 1.0}]}, Named)
    text = problems({"entries": ["c", {"name": "x", "rate": 0.0, "extra": 1}]}, Named)
    assert "entries[0] = 'c': expected one of 'a', 'b' or a mapping" in text
    assert "entries[1].rate = 0.0: expected a number > 0" in text
    assert "entries[1].extra = 1: unknown key" in text
