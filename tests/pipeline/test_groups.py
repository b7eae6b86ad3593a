"""`groups:` in pipeline.yaml: lists named once and spliced in as `$name`, and the shipped
pipeline.yaml resolving to the very stages it had before it used them."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from singer.pipeline.engine import Project
from singer.pipeline.errors import PipelineError
from singer.pipeline.spec import load_spec

REPO = Path(__file__).resolve().parents[2]
# Every stage of the shipped pipeline.yaml as it resolved before it was rewritten with groups.
EXPANSION = Path(__file__).with_name("shipped_pipeline_expansion.json")

GROUPS = """groups:
  deps:
    numbers: [make_numbers.table]
    squares: [square.table]
    scored: [train@${variant}.weights, $squares]   # before its group: order of declaration is free
  params:
    model: [model]
"""


def _grouped(toy: Path) -> None:
    """The toy pipeline with its repeated lists written as groups (same stages, same keys)."""
    text = (toy / "pipeline.yaml").read_text()
    for old, new in [("deps: [make_numbers.table]", "deps: [$numbers]"),
                     ("params: [model]", "params: [$model]"),
                     ("deps: [square.table]  ", "deps: [$squares]    "),
                     ("deps: [train@${variant}.weights, square.table]", "deps: [$scored]")]:
        assert old in text, old
        text = text.replace(old, new)
    (toy / "pipeline.yaml").write_text(GROUPS + text)


def test_a_group_stands_for_its_list_in_place(toy):
    before = Project(toy).spec
    _grouped(toy)
    after = load_spec(toy)
    assert list(after.stages) == list(before.stages)
    for name, stage in before.stages.items():
        assert after.stages[name] == stage, name
    assert after.stages["evaluate@large"].deps == ["train@large.weights", "square.table"]
    assert after.stages["evaluate@large"].dep_templates["train@${variant}.weights"] == "train@large.weights"


def test_grouped_stages_keep_their_keys(toy, run_statuses):
    first = run_statuses(toy)
    assert set(first.values()) == {"ran"}
    _grouped(toy)
    again = run_statuses(toy)
    assert again == {name: "cached" for name in first}


def test_groups_in_variants_and_optional_deps_and_repeats(toy):
    text = (toy / "pipeline.yaml").read_text().replace(
        "      large: {model.width: 64}\n",
        "      large:\n        set: {model.width: 64}\n        deps: [$extra]\n        params: [$scoring]\n")
    text = text.replace("    deps: [evaluate@*.score]\n",
                        "    deps: [evaluate@*.score]\n    optional_deps: [$extra, rounds.final]\n")
    text = text.replace("    params: [evaluate]\n", "    params: [evaluate, $scoring]\n")
    (toy / "pipeline.yaml").write_text(
        "groups:\n  deps: {extra: [rounds.final, make_numbers.table]}\n  params: {scoring: [evaluate, rounds]}\n" + text)
    spec = load_spec(toy)
    assert spec.stages["train@large"].deps == ["square.table", "rounds.final", "make_numbers.table"]
    assert spec.stages["train@large"].params == ["model", "evaluate", "rounds"]
    assert spec.stages["train@small"].deps == ["square.table"] and spec.stages["train@small"].params == ["model"]
    assert spec.stages["compare"].optional == ["rounds.final", "make_numbers.table"]
    assert spec.stages["evaluate@small"].params == ["evaluate", "rounds"]  # a repeat keeps its first place


def test_a_files_group(toy):
    text = (toy / "pipeline.yaml").read_text().replace(
        "    params: [rounds]\n", "    params: [rounds]\n    files: [$inputs]\n")
    (toy / "pipeline.yaml").write_text("groups:\n  files: {inputs: [rounds.count]}\n" + text)
    assert load_spec(toy).stages["rounds"].files == ["rounds.count"]


STAGE = "  a:\n    run: stages.toy:make_numbers\n    params: [numbers]\n    outs: {table: n.parquet}\n"
USER = "  b:\n    run: stages.toy:square\n    params: [square]\n    deps: [a.table]\n    outs: {t: t.parquet}\n"

CASES = {
    "unknown group in deps": (
        "groups:\n  deps: {inputs: [a.table]}\nstages:\n" + STAGE + USER.replace("[a.table]", "[$input]"),
        ["stage 'b'", "`deps`", "unknown group '$input'", "deps groups: $inputs"]),
    "unknown group with none declared": (
        "stages:\n" + STAGE + USER.replace("params: [square]", "params: [$square]"),
        ["stage 'b'", "`params`", "unknown group '$square'", "no params groups declared"]),
    "unknown group in a variant's params": (
        "stages:\n" + STAGE + "  t:\n    foreach:\n      x: {set: {square.n: 1}, params: [$more]}\n"
        "    run: stages.toy:train\n    params: [square]\n    outs: {w: w.json}\n",
        ["stage 't@x'", "`params`", "unknown group '$more'"]),
    "params group in deps": (
        "groups:\n  params: {knobs: [square]}\nstages:\n" + STAGE + USER.replace("[a.table]", "[a.table, $knobs]"),
        ["stage 'b'", "`deps`", "'$knobs' is a params group", "`deps` takes deps groups"]),
    "deps group in files": (
        "groups:\n  deps: {inputs: [a.table]}\nstages:\n" + STAGE + USER.replace("    deps:", "    files: [$inputs]\n    deps:"),
        ["stage 'b'", "`files`", "'$inputs' is a deps group", "`files` takes files groups"]),
    "group of one kind splicing another": (
        "groups:\n  deps: {inputs: [a.table, $knobs]}\n  params: {knobs: [square]}\nstages:\n" + STAGE,
        ["groups.deps.inputs", "'$knobs' is a params group", "a deps group splices deps groups only"]),
    "unknown group inside a group": (
        "groups:\n  deps: {inputs: [$nothing]}\nstages:\n" + STAGE,
        ["groups.deps.inputs", "unknown group '$nothing'"]),
    "cycle": (
        "groups:\n  deps: {a: [$b], b: [x.y, $a]}\nstages:\n" + STAGE,
        ["groups.deps.a", "group cycle $a -> $b -> $a"]),
    "a group splicing itself": (
        "groups:\n  params: {knobs: [square, $knobs]}\nstages:\n" + STAGE,
        ["groups.params.knobs", "group cycle $knobs -> $knobs"]),
    "one name under two kinds": (
        "groups:\n  deps: {a: [a.table]}\n  params: {a: [numbers]}\nstages:\n" + STAGE,
        ["groups.params.a", "group '$a' is already declared in `groups.deps`"]),
    "one name twice in a kind": (
        "groups:\n  deps:\n    a: [a.table]\n    a: [a.table]\nstages:\n" + STAGE,
        ["duplicate key 'a' in groups.deps"]),
    "a group named variant": (
        "groups:\n  deps: {variant: [a.table]}\nstages:\n" + STAGE,
        ["groups.deps.variant", "not be 'variant'"]),
    "unknown kind": ("groups:\n  dep: {a: [a.table]}\nstages:\n" + STAGE, ["`groups`", "unknown kind(s) dep"]),
    "a group that is not a list": (
        "groups:\n  deps: {a: a.table}\nstages:\n" + STAGE, ["groups.deps.a", "must be a list of strings"]),
    "a wrong dep inside a group, used nowhere": (
        "groups:\n  deps: {a: [a.tabel]}\nstages:\n" + STAGE,
        ["groups.deps.a", "dep 'a.tabel'", "no output 'tabel'"]),
    "not a group reference": (
        "stages:\n" + STAGE + USER.replace("[a.table]", "[$a.table]"),
        ["stage 'b'", "`deps`", "'$a.table' is not a group reference"]),
    "a group's variant dep outside foreach": (
        "groups:\n  deps: {mine: ['a@${variant}.table']}\nstages:\n" + STAGE + USER.replace("[a.table]", "[$mine]"),
        ["stage 'b'", "${variant}"]),
    "a group in both deps and optional_deps": (
        "groups:\n  deps: {inputs: [a.table]}\nstages:\n" + STAGE
        + USER.replace("    deps: [a.table]\n", "    deps: [$inputs]\n    optional_deps: [a.table]\n"),
        ["stage 'b'", "a.table listed in both `deps` and `optional_deps`"]),
    "a files group outside the params": (
        "groups:\n  files: {data: [numbers.path]}\nstages:\n" + STAGE + USER.replace("    deps:", "    files: [$data]\n    deps:"),
        ["stage 'b'", "`files` entry 'numbers.path' is outside the stage's params"]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_groups(toy, case):
    text, fragments = CASES[case]
    (toy / "pipeline.yaml").write_text(text)
    with pytest.raises(PipelineError) as caught:
        load_spec(toy)
    message = str(caught.value)
    assert message.startswith("pipeline.yaml: "), message
    for fragment in fragments:
        assert fragment in message, f"{case}: {fragment!r} not in {message!r}"


def test_a_bad_group_exits_2_from_the_cli(toy, singer):
    (toy / "pipeline.yaml").write_text(CASES["cycle"][0])
    proc = singer(toy, "run", "--dry-run", check=2)
    assert "group cycle $a -> $b -> $a" in proc.stderr


def test_the_shipped_pipeline_resolves_as_before_groups():
    """Deps (and optional deps, outputs, overrides, the `ctx.input` templates and the stage order)
    as they were, in order. Params and files as sets: a key holds `restrict(config, params)`, which
    sorts the paths, and the file params as a mapping, so their order never reaches a key."""
    expected = json.loads(EXPANSION.read_text())
    spec = load_spec(REPO, check_imports=False)
    assert list(spec.stages) == list(expected)
    for name, want in expected.items():
        stage = spec.stages[name]
        got = {"run": stage.run, "params": stage.params, "files": stage.files, "deps": stage.deps,
               "optional_deps": stage.optional, "outs": stage.outs, "overrides": stage.overrides, "code": stage.code,
               "dep_templates": {t: r for t, r in stage.dep_templates.items() if t != r}}
        for key in ("params", "files"):
            assert len(set(got[key])) == len(got[key]), (name, key)
            got[key], want = sorted(got[key]), {**want, key: sorted(want[key])}
        assert got == want, name
        assert list(stage.outs) == list(want["outs"]), name  # output order, as the fixture has it
