"""Choosing a run for the read verbs (`--key`, `--latest`): pick_run on a hand-made store."""

from __future__ import annotations

import pytest

from singer.pipeline.errors import PipelineError
from singer.pipeline.targets import pick_run
from singer.store import Store


def _record(store: Store, key: str, stage: str = "square", status: str = "ok", payload: bytes | None = b"x") -> None:
    outputs = {}
    if payload is not None:
        digest = store.put_bytes(payload)
        outputs = {"table": {"hash": digest, "size": len(payload), "file": "t.bin"}}
    store.write_record(key, {"key": key, "stage": stage, "variant": None, "status": status, "outputs": outputs,
                             "error": {"type": "RuntimeError", "message": "told to fail"} if status != "ok" else None})


def test_key_is_a_unique_prefix_of_that_stage_s_complete_runs(tmp_path):
    store = Store(tmp_path / "store")
    _record(store, "aa11" + "0" * 60)
    _record(store, "aa22" + "0" * 60)
    _record(store, "bb11" + "0" * 60, stage="make_numbers")
    _record(store, "cc11" + "0" * 60, status="failed", payload=None)
    _record(store, "dd11" + "0" * 60, payload=b"gone")
    store.object_path(store.read_record("dd11" + "0" * 60)["outputs"]["table"]["hash"]).unlink()
    assert pick_run(store, "square", key="aa1")["key"] == "aa11" + "0" * 60
    with pytest.raises(PipelineError, match="ambiguous: 2 runs of square"):
        pick_run(store, "square", key="aa")
    with pytest.raises(PipelineError, match="no run record of square has a key starting with it"):
        pick_run(store, "square", key="bb")  # make_numbers' run
    with pytest.raises(PipelineError, match="failed .RuntimeError: told to fail"):
        pick_run(store, "square", key="cc")
    with pytest.raises(PipelineError, match="outputs missing from the store"):
        pick_run(store, "square", key="dd")


def test_latest_is_the_newest_complete_run_in_the_ref_s_history(tmp_path):
    store = Store(tmp_path / "store")
    with pytest.raises(PipelineError, match="no complete run in the store, so --latest has nothing to use"):
        pick_run(store, "square", latest=True)
    older, newer = "aa" * 32, "bb" * 32
    _record(store, older, payload=b"old")
    _record(store, newer, payload=b"new")
    store.update_ref("square", older, "t1")
    store.update_ref("square", newer, "t2")
    assert pick_run(store, "square", latest=True)["key"] == newer
    store.object_path(store.read_record(newer)["outputs"]["table"]["hash"]).unlink()  # gc'd
    assert pick_run(store, "square", latest=True)["key"] == older


def test_stage_names_are_read_with_the_specs_parser():
    # The shipped pipeline.yaml has `${variant}` inside flow lists, which plain YAML cannot read:
    # a stage name that also looks like a hash must still be taken for the stage.
    from pathlib import Path

    from singer.pipeline.targets import _is_stage_name

    repo = Path(__file__).resolve().parents[2]
    assert _is_stage_name(repo, "bc@plain") and _is_stage_name(repo, "eval_dagger")
    assert not _is_stage_name(repo, "deadbeef")
