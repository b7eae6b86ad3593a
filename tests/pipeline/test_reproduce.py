"""`singer reproduce STAGE`: recompute a cached stage from its cached inputs, sub-steps
included, in a scratch store, and compare the bytes; on the toy project."""

from __future__ import annotations

import json
import os

import pytest

from singer.pipeline.engine import Project, assess
from singer.pipeline.errors import PipelineError
from singer.pipeline.reproduce import reproduce
from singer.store import Store

DRIFT_STAGE = """
  drift:
    run: stages.toy_drift:drift
    code: [stages/toy_drift.py]
    deps: [make_numbers.table]
    outs: {value: value.json}
"""

# A stage with hidden state: it reads $TOY_DRIFT, which is in no key. A pure stage never does.
DRIFT_MODULE = '''
import json
import os


def drift(ctx):
    if os.environ.get("TOY_DRIFT") == "fail":
        raise RuntimeError("drift was told to fail")
    rows = len(ctx.input("make_numbers.table").read_bytes())

    def draw(folder):
        (folder / "draw.json").write_text(json.dumps({"rows": rows, "drift": os.environ.get("TOY_DRIFT", "")}))

    step = ctx.substep("draw", {"part": 1}, draw)
    (ctx.output("value")).write_text((step / "draw.json").read_text())
'''


@pytest.fixture
def drifting(toy):
    (toy / "pipeline.yaml").write_text((toy / "pipeline.yaml").read_text() + DRIFT_STAGE)
    (toy / "stages" / "toy_drift.py").write_text(DRIFT_MODULE)
    return toy


def _store_state(store: Store) -> dict[str, tuple[int, int]]:
    """Every file of the store's records, refs and sub-steps, by path: (inode, mtime_ns)."""
    state = {}
    for area in (store.actions, store.refs, store.substeps):
        for root, _, files in os.walk(area):
            for name in files:
                path = os.path.join(root, name)
                info = os.stat(path)
                state[path] = (info.st_ino, info.st_mtime_ns)
    return state


def _reproduce(project_dir, stage, *overrides, **kwargs):
    project = Project(project_dir, list(overrides))
    try:
        return reproduce(project, stage, **kwargs), project.store
    finally:
        project.close()


def test_a_pure_stage_reproduces_with_its_substeps_and_the_cache_is_untouched(toy, run_statuses, calls):
    run_statuses(toy, "rounds")
    before = calls(toy)
    store = Store.for_project(toy)
    state = _store_state(store)
    result, _ = _reproduce(toy, "rounds")
    assert result.identical and result.stage == "rounds"
    assert [o.name for o in result.outputs] == ["final"] and result.outputs[0].identical
    # Every sub-step was computed again, not taken from the cache; upstream was not.
    assert result.substeps_compared == 3 and result.substeps == []
    assert calls(toy)[len(before):] == ["rounds", "rounds:0", "rounds:1", "rounds:2"]
    assert _store_state(store) == state
    assert not any(store.staging.iterdir())
    assert run_statuses(toy, "rounds")["rounds"] == "cached"


def test_hidden_state_is_caught_by_output_and_substep(drifting, run_statuses, monkeypatch):
    monkeypatch.setenv("TOY_DRIFT", "a")
    assert run_statuses(drifting, "drift")["drift"] == "ran"
    same, _ = _reproduce(drifting, "drift")
    assert same.identical
    monkeypatch.setenv("TOY_DRIFT", "b")  # the same key, different bytes
    changed, store = _reproduce(drifting, "drift")
    assert not changed.identical
    (value,) = changed.outputs
    assert value.name == "value" and not value.identical and value.recomputed
    assert [(s.name, s.identity, s.differing) for s in changed.substeps] == [("draw", {"part": 1}, ["draw.json"])]
    # The cached run is still the one the store serves.
    row = [a for a in assess(Project(drifting), ["drift"]) if a.stage == "drift"][0]
    assert row.state == "fresh" and row.record["outputs"]["value"]["hash"] == value.cached
    assert json.loads(store.object_path(value.cached).read_text())["drift"] == "a"


def test_the_cli_exits_1_on_different_bytes_and_names_them(drifting, singer, monkeypatch):
    monkeypatch.setenv("TOY_DRIFT", "a")
    singer(drifting, "run", "drift", check=0)
    ok = singer(drifting, "reproduce", "drift", check=0)
    assert "value  identical" in ok.stdout and "reproduced: byte-identical" in ok.stdout
    monkeypatch.setenv("TOY_DRIFT", "b")
    bad = singer(drifting, "reproduce", "drift", "--json", check=1)
    doc = json.loads(bad.stdout)
    assert doc["identical"] is False and doc["outputs"][0]["identical"] is False
    assert doc["substeps_differing"] == [{"name": "draw", "identity": {"part": 1}, "differing": ["draw.json"]}]
    text = singer(drifting, "reproduce", "drift", check=1).stdout
    assert "value  DIFFERS" in text and 'sub-step draw {"part": 1}: draw.json differ' in text


def test_a_recomputation_that_fails_is_not_a_reproduction(drifting, run_statuses, singer, monkeypatch):
    monkeypatch.setenv("TOY_DRIFT", "a")
    run_statuses(drifting, "drift")
    monkeypatch.setenv("TOY_DRIFT", "fail")
    result, store = _reproduce(drifting, "drift")
    assert not result.identical and "drift was told to fail" in result.error
    assert result.outputs[0].recomputed is None
    assert not any(store.staging.iterdir())
    cli = singer(drifting, "reproduce", "drift", check=1)
    assert "the recomputation failed" in cli.stdout and "drift was told to fail" in cli.stdout
    monkeypatch.setenv("TOY_DRIFT", "a")
    assert run_statuses(drifting, "drift")["drift"] == "cached"  # the cached run is still the one


def test_publish_folders_keep_the_cached_run(toy, run_statuses):
    run_statuses(toy, "square")
    published = toy / "reports" / "square" / "squares.parquet"
    inode = published.stat().st_ino
    result, _ = _reproduce(toy, "square")
    assert result.identical
    assert published.stat().st_ino == inode  # not copied again


def test_keep_leaves_a_store_with_the_recomputation(toy, run_statuses):
    run_statuses(toy, "train@small")
    result, store = _reproduce(toy, "train@small", keep=True)
    assert result.identical and result.kept is not None
    assert result.kept.parent == store.root / "reproduced" and result.kept.is_dir()
    kept = Store(result.kept)
    assert kept.record_complete(kept.read_record(result.key))
    # ...and outside staging, so the next run does not clean it away.
    run_statuses(toy, "train@small")
    assert result.kept.is_dir()


def test_what_is_not_cached_or_not_one_stage_is_bad_input(toy, run_statuses, singer):
    with pytest.raises(PipelineError, match="square was not computed for this config.*`singer run square` first"):
        _reproduce(toy, "square")
    run_statuses(toy, "square")
    with pytest.raises(PipelineError, match="not computed for this config.*`singer run square square.power=3` first.*--latest"):
        _reproduce(toy, "square", "square.power=3")
    with pytest.raises(PipelineError, match="names 2: train@small, train@large"):
        _reproduce(toy, "train")
    bad = singer(toy, "reproduce", "square", "make_numbers", check=2)
    assert "reproduce takes one stage" in bad.stderr
    assert "unknown stage 'nonesuch'" in singer(toy, "reproduce", "nonesuch", check=2).stderr


def test_latest_and_key_reproduce_another_run_under_its_own_overrides(toy, run_statuses, singer):
    run_statuses(toy, "square", "square.power=3")
    key = json.loads(singer(toy, "show", "square", "square.power=3", "--json", check=0).stdout)["key"]
    for choice in (["--latest"], ["--key", key[:10]]):
        proc = singer(toy, "reproduce", "square", *choice, "--json", check=0)
        doc = json.loads(proc.stdout)
        assert doc["identical"] and doc["key"] == key
        assert f"picks a run other than this config's, recomputed under the overrides it was made with: key {key[:12]}" in proc.stderr
        assert "with: square.power=3; differs from this config: param square.power changed: 3 -> 2" in proc.stderr
    # The config's own run: nothing more is said.
    assert singer(toy, "reproduce", "square", "square.power=3", "--latest", check=0).stderr == ""


def test_a_run_the_code_has_moved_on_from_cannot_be_reproduced(toy, run_statuses, singer):
    run_statuses(toy, "square")
    module = toy / "stages" / "toy.py"
    module.write_text(module.read_text() + "\nEDITED = True\n")
    err = singer(toy, "reproduce", "square", "--latest", check=2).stderr
    assert "cannot be recomputed from this checkout" in err and "code stages/toy.py changed" in err
