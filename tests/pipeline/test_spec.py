"""Every bad pipeline.yaml case is a PipelineError naming the stage and the problem (exit 2)."""

from __future__ import annotations

import re

import pytest

from singer.pipeline.engine import Project
from singer.pipeline.errors import PipelineError

GOOD_A = "  a:\n    run: stages.toy:make_numbers\n    params: [numbers]\n    outs: {table: n.parquet}\n"

CASES = {
    "unknown stage key": (
        "stages:\n  a:\n    run: stages.toy:make_numbers\n    outz: {table: n.parquet}\n",
        ["'a'", "unknown key", "outz"],
    ),
    "unknown top-level key": ("stagez: {}\nstages:\n" + GOOD_A, ["unknown top-level key", "stagez"]),
    "unknown stage in deps": (
        "stages:\n" + GOOD_A + "  b:\n    run: stages.toy:square\n    deps: [nope.table]\n    outs: {t: t.parquet}\n",
        ["'b'", "unknown stage 'nope'"],
    ),
    "unknown output in deps": (
        "stages:\n" + GOOD_A + "  b:\n    run: stages.toy:square\n    deps: [a.rows]\n    outs: {t: t.parquet}\n",
        ["'b'", "no output 'rows'"],
    ),
    "cycle": (
        "stages:\n"
        "  a:\n    run: stages.toy:square\n    deps: [b.t]\n    outs: {t: a.parquet}\n"
        "  b:\n    run: stages.toy:square\n    deps: [a.t]\n    outs: {t: b.parquet}\n",
        ["cycle", "a -> b -> a"],
    ),
    "two outputs with one name": (
        "stages:\n  a:\n    run: stages.toy:make_numbers\n    outs:\n      table: n.parquet\n      table: m.parquet\n",
        ["'a'", "duplicate key 'table'"],
    ),
    "two outputs with one file": (
        "stages:\n  a:\n    run: stages.toy:make_numbers\n    outs: {table: n.parquet, other: n.parquet}\n",
        ["'a'", "one file name"],
    ),
    "run target does not import": (
        "stages:\n  a:\n    run: stages.missing:make_numbers\n    outs: {table: n.parquet}\n",
        ["'a'", "does not import", "stages.missing"],
    ),
    "run target malformed": ("stages:\n  a:\n    run: stages.toy.make_numbers\n    outs: {t: n.json}\n", ["'a'", "module:function"]),
    "params path missing from config": (
        "stages:\n  a:\n    run: stages.toy:make_numbers\n    params: [numbers.nothing]\n    outs: {table: n.parquet}\n",
        ["'a'", "numbers.nothing", "missing from the composed config"],
    ),
    "code path does not exist": (
        "stages:\n  a:\n    run: stages.toy:make_numbers\n    code: [stages/gone.py]\n    outs: {table: n.parquet}\n",
        ["'a'", "stages/gone.py", "does not exist"],
    ),
    "variant dep without a variant": (
        "stages:\n  t:\n    foreach: {x: {}, y: {}}\n    run: stages.toy:train\n    outs: {w: w.json}\n"
        "  e:\n    run: stages.toy:evaluate\n    deps: [t.w]\n    outs: {s: s.json}\n",
        ["'e'", "has variants"],
    ),
    "variant placeholder outside foreach": (
        "stages:\n" + GOOD_A + "  e:\n    run: stages.toy:evaluate\n    deps:\n      - a@${variant}.table\n    outs: {s: s.json}\n",
        ["'e'", "${variant}"],
    ),
    "foreach override of an unknown key": (
        "stages:\n  t:\n    foreach: {x: {model.nope: 1}}\n    run: stages.toy:train\n    params: [model]\n    outs: {w: w.json}\n",
        ["'t@x'", "model.nope"],
    ),
    "foreach override outside params": (
        "stages:\n  t:\n    foreach: {x: {numbers.count: 1}}\n    run: stages.toy:train\n    params: [model]\n    outs: {w: w.json}\n",
        ["'t@x'", "numbers.count", "outside the stage's params"],
    ),
    "publish outside the project": (
        "stages:\n  a:\n    run: stages.toy:make_numbers\n    publish: ../elsewhere\n    outs: {table: n.parquet}\n",
        ["'a'", "`publish`", "inside the project"],
    ),
    "publish an absolute path": (
        "stages:\n  a:\n    run: stages.toy:make_numbers\n    publish: /tmp/x\n    outs: {table: n.parquet}\n",
        ["'a'", "`publish`", "relative"],
    ),
    "publish not a string": (
        "stages:\n  a:\n    run: stages.toy:make_numbers\n    publish: [a, b]\n    outs: {table: n.parquet}\n",
        ["'a'", "`publish` must be a folder path"],
    ),
    "publish with foreach": (
        "stages:\n  t:\n    foreach: {x: {}, y: {}}\n    run: stages.toy:train\n    publish: out\n    outs: {w: w.json}\n",
        ["'t'", "`publish` cannot be used with `foreach`"],
    ),
    "not yaml": ("stages: [a, b\n", ["not valid YAML"]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_pipeline_yaml(toy, case):
    text, fragments = CASES[case]
    (toy / "pipeline.yaml").write_text(text)
    with pytest.raises(PipelineError) as caught:
        Project(toy)
    message = str(caught.value)
    for fragment in fragments:
        assert fragment in message, f"{case}: {fragment!r} not in {message!r}"


def test_missing_function_in_an_importable_module_fails_before_any_stage(toy):
    """Found statically (the module's top-level names, parsed not imported) before the run
    starts, so no upstream stage runs first and no run record is written."""
    from singer.pipeline.engine import run_pipeline

    (toy / "pipeline.yaml").write_text("stages:\n  a:\n    run: stages.toy:no_such_function\n    outs: {t: t.json}\n")
    with pytest.raises(PipelineError, match="module has no function 'no_such_function'"):
        run_pipeline(toy)


def test_bad_pipeline_yaml_exits_2_from_the_cli(toy, singer):
    (toy / "pipeline.yaml").write_text(CASES["cycle"][0])
    proc = singer(toy, "run", check=2)
    assert "cycle" in proc.stderr


def test_a_variant_may_add_deps_of_its_own(toy, run_statuses):
    """{set: overrides, deps: [...]}: the extra input is that variant's alone, so a change to
    it leaves the other variants cached."""
    text = (toy / "pipeline.yaml").read_text().replace(
        "      large: {model.width: 64}\n",
        "      large:\n        set: {model.width: 64}\n        deps: [rounds.final]\n")
    (toy / "pipeline.yaml").write_text(text)
    spec = Project(toy).spec
    assert "rounds.final" in spec.stages["train@large"].deps
    assert "rounds.final" not in spec.stages["train@small"].deps
    assert spec.stages["train@large"].overrides == {"model.width": 64}
    run_statuses(toy, "train@small", "train@large")
    again = run_statuses(toy, "train@small", "train@large", "rounds.count=2")
    assert again["rounds"] == "ran" and again["train@large"] == "ran" and again["train@small"] == "cached"


def test_a_variants_deps_must_be_a_list(toy):
    text = (toy / "pipeline.yaml").read_text().replace(
        "      large: {model.width: 64}\n", "      large: {set: {model.width: 64}, deps: rounds.final}\n")
    (toy / "pipeline.yaml").write_text(text)
    with pytest.raises(PipelineError, match="train@large.*deps"):
        Project(toy)


def test_a_variant_may_add_params_of_its_own(toy, run_statuses):
    text = (toy / "pipeline.yaml").read_text().replace(
        "      large: {model.width: 64}\n",
        "      large:\n        set: {model.width: 64}\n        params: [evaluate]\n")
    (toy / "pipeline.yaml").write_text(text)
    spec = Project(toy).spec
    assert spec.stages["train@large"].params == ["model", "evaluate"]
    assert spec.stages["train@small"].params == ["model"]
    run_statuses(toy, "train@small", "train@large")
    again = run_statuses(toy, "train@small", "train@large", "evaluate.threshold=0.9")
    assert again["train@large"] == "ran" and again["train@small"] == "cached"


def _large_with_a_log(toy, outs="{log: train.log}"):
    text = (toy / "pipeline.yaml").read_text().replace(
        "      large: {model.width: 64}\n", f"      large:\n        set: {{model.width: 64}}\n        outs: {outs}\n")
    (toy / "pipeline.yaml").write_text(text)


def test_a_variant_may_add_outputs_of_its_own(toy, run_statuses):
    """Only the variant that declares the output writes it; the other variant stays cached, and
    a dep may name the output on the variant that has it."""
    from singer.pipeline.engine import run_pipeline

    run_statuses(toy, "train@small", "train@large")
    _large_with_a_log(toy)
    text = (toy / "pipeline.yaml").read_text() + (
        "  logged:\n    run: stages.toy:compare\n    deps: [train@large.log]\n    outs: {table: logged.json}\n")
    (toy / "pipeline.yaml").write_text(text)
    spec = Project(toy).spec
    assert spec.stages["train@large"].outs == {"weights": "weights.json", "log": "train.log"}
    assert spec.stages["train@small"].outs == {"weights": "weights.json"}
    assert spec.stages["logged"].deps == ["train@large.log"]
    results = {r.stage: r for r in run_pipeline(toy, ["train@small", "train@large"])}
    assert results["train@small"].status == "cached" and results["train@large"].status == "ran"
    assert set(results["train@small"].outputs) == {"weights"}
    assert set(results["train@large"].outputs) == {"weights", "log"}


@pytest.mark.parametrize("dep, fragment", [
    ("train@small.log", "'train@small' has no output 'log'"),
    ("train@*.log", "no output 'log' in variant(s) small"),
])
def test_a_dep_on_a_variants_own_output_must_name_a_variant_that_has_it(toy, dep, fragment):
    _large_with_a_log(toy)
    text = (toy / "pipeline.yaml").read_text() + (
        f"  logged:\n    run: stages.toy:compare\n    deps: [{dep}]\n    outs: {{table: logged.json}}\n")
    (toy / "pipeline.yaml").write_text(text)
    with pytest.raises(PipelineError, match=re.escape(fragment)):
        Project(toy)


@pytest.mark.parametrize("outs, fragment", [
    ("{weights: other.json}", "output(s) weights already in the stage's `outs`"),
    ("{log: weights.json}", "one file name 'weights.json'"),
    ("[train.log]", "`outs` must map output names to file names"),
])
def test_a_variants_outputs_are_checked(toy, outs, fragment):
    _large_with_a_log(toy, outs)
    with pytest.raises(PipelineError, match=re.escape(fragment)) as caught:
        Project(toy)
    assert "train@large" in str(caught.value)
