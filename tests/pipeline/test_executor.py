"""Stages that run at once share the cores: the engine splits them and writes each child's
share to a file, and the child's `ctx.map` runs inline on a share of one core and in a pool
as wide as its share otherwise, taking up cores that free while it runs."""

from __future__ import annotations

import json
import os
import textwrap
from pathlib import Path

import pytest

from singer.pipeline.executor import SharedCoresExecutor, core_shares, read_core_share, write_core_share

HELPER = textwrap.dedent("""
    import os, time
    from pathlib import Path

    def where(item):
        kind, arg = item
        if kind == "share":  # rewrite the share file, as the engine does when a stage ends
            path, value = arg
            Path(path).write_text(f"{value}\\n")
        elif kind == "sleep":
            time.sleep(arg)
        return os.getpid()
""")


@pytest.fixture
def helper(tmp_path, monkeypatch):
    folder = tmp_path / "helper"
    folder.mkdir()
    (folder / "shares_helper.py").write_text(HELPER)
    monkeypatch.syspath_prepend(str(folder))
    import importlib

    return importlib.import_module("shares_helper")


def test_core_shares_split_evenly_with_the_remainder_to_the_earliest():
    assert core_shares(2, ["a"]) == {"a": 2}
    assert core_shares(2, ["a", "b"]) == {"a": 1, "b": 1}
    assert core_shares(5, ["a", "b"]) == {"a": 3, "b": 2}
    assert core_shares(2, ["a", "b", "c"]) == {"a": 1, "b": 1, "c": 1}  # never less than one
    assert core_shares(2, []) == {}


def test_share_file_round_trip_and_unreadable_is_none(tmp_path):
    path = tmp_path / "share"
    assert read_core_share(path) is None
    write_core_share(path, 3)
    assert read_core_share(path) == 3 and not path.with_name("share.tmp").exists()
    path.write_text("half-")
    assert read_core_share(path) is None


def test_a_share_of_one_core_runs_inline_without_a_pool(tmp_path, helper):
    share = tmp_path / "share"
    write_core_share(share, 1)
    executor = SharedCoresExecutor(2, tmp_path, share)
    try:
        assert executor.map(helper.where, [("pid", None)] * 4) == [os.getpid()] * 4
        assert executor._pool is None
    finally:
        executor.close()


def test_a_freed_core_is_taken_from_the_next_item_on(tmp_path, helper):
    share = tmp_path / "share"
    write_core_share(share, 1)
    executor = SharedCoresExecutor(2, tmp_path, share)
    try:
        # Item 0 runs inline and frees a core (the other stage ended): the rest go to the pool.
        pids = executor.map(helper.where, [("share", (str(share), 2))] + [("sleep", 0.2)] * 4)
    finally:
        executor.close()
    assert pids[0] == os.getpid()
    assert all(pid != os.getpid() for pid in pids[1:])


def test_a_shrunk_share_drains_the_pool_then_runs_inline(tmp_path, helper):
    share = tmp_path / "share"
    write_core_share(share, 2)
    executor = SharedCoresExecutor(2, tmp_path, share)
    try:
        # Two items start in the pool; the first says another stage started (a share of one),
        # so the rest wait for the pool to drain and run here, one at a time.
        pids = executor.map(helper.where, [("share", (str(share), 1)), ("sleep", 0.5)] + [("pid", None)] * 3)
    finally:
        executor.close()
    assert all(pid != os.getpid() for pid in pids[:2])
    assert pids[2:] == [os.getpid()] * 3


def test_errors_name_the_item_inline_too(tmp_path):
    share = tmp_path / "share"
    write_core_share(share, 1)
    executor = SharedCoresExecutor(2, tmp_path, share)
    with pytest.raises(ZeroDivisionError) as raised:
        executor.map(lambda x: 1 // x, [1, 0])
    assert any("ctx.map item 1" in note for note in raised.value.__notes__)


PROJECT_STAGES = textwrap.dedent("""
    import json, os

    def where(item):
        return os.getpid()

    def fly(ctx):
        pids = ctx.map(where, list(range(4)))
        ctx.output("out").write_text(json.dumps({"stage": os.getpid(), "items": pids}))

    def both(ctx):
        pids = ctx.map(where, list(range(4)))
        ctx.output("out").write_text(json.dumps({"stage": os.getpid(), "items": pids}))
""")


def _project(root: Path, workers: str) -> Path:
    (root / "conf" / "executor").mkdir(parents=True)
    (root / "stages").mkdir()
    (root / "stages" / "__init__.py").write_text("")
    (root / "stages" / "shares.py").write_text(PROJECT_STAGES)
    (root / "conf" / "config.yaml").write_text("defaults:\n  - _self_\n  - executor: local\nseed: 0\nengine: {jobs: 2}\n")
    (root / "conf" / "executor" / "local.yaml").write_text(f"kind: local\nworkers: {workers}\n")
    (root / "pipeline.yaml").write_text(textwrap.dedent("""
        stages:
          left: {run: "stages.shares:fly", outs: {out: out.json}}
          right: {run: "stages.shares:fly", outs: {out: out.json}}
          after: {run: "stages.shares:both", deps: [left.out, right.out], outs: {out: out.json}}
    """))
    return root


def _where_items_ran(root: Path, results) -> dict[str, bool]:
    """stage -> whether its items ran in the stage's own process."""
    from singer.store import Store

    store = Store.for_project(root)
    out = {}
    for result in results:
        record = store.read_record(result.key)
        seen = json.loads(store.object_path(record["outputs"]["out"]["hash"]).read_text())
        out[result.stage] = all(pid == seen["stage"] for pid in seen["items"])
    return out


def test_stages_at_once_split_the_cores_and_a_lone_stage_takes_them_all(tmp_path, monkeypatch):
    from singer.pipeline import host
    from singer.pipeline.engine import run_pipeline

    import tempfile

    monkeypatch.delenv("SINGER_STORE", raising=False)
    monkeypatch.setattr(host, "available_cores", lambda: 2)
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    root = _project(tmp_path / "shared", "null")
    results = run_pipeline(root, None, [])
    assert {r.status for r in results} == {"ran"}
    # left and right start together: a core each, so inline; `after` runs alone: a pool of 2.
    assert _where_items_ran(root, results) == {"left": True, "right": True, "after": False}
    assert list(scratch.iterdir()) == []  # the share files went with the run


def test_a_fixed_worker_count_is_left_alone(tmp_path, monkeypatch):
    from singer.pipeline import host
    from singer.pipeline.engine import run_pipeline

    monkeypatch.delenv("SINGER_STORE", raising=False)
    monkeypatch.setattr(host, "available_cores", lambda: 2)
    root = _project(tmp_path / "fixed", "2")
    results = run_pipeline(root, None, [])
    # Every stage has the pool the user asked for, beside each other or not.
    assert _where_items_ran(root, results) == {"left": False, "right": False, "after": False}


def test_the_default_pool_is_as_wide_as_the_cores_this_process_may_use(tmp_path, monkeypatch):
    from singer.pipeline import host
    from singer.pipeline.executor import InlineExecutor, ProcessExecutor, make_executor

    monkeypatch.delenv("SINGER_CORE_SHARE", raising=False)
    monkeypatch.setattr(host, "available_cores", lambda: 3)  # e.g. `taskset -c 0-2` on a bigger machine
    wide = make_executor({}, tmp_path)
    assert isinstance(wide, ProcessExecutor) and wide.workers == 3
    monkeypatch.setattr(host, "available_cores", lambda: 1)
    assert isinstance(make_executor({}, tmp_path), InlineExecutor)
    assert make_executor({"workers": 2}, tmp_path).workers == 2  # a fixed count is the user's
