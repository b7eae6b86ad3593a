"""ctx.map through a local Ray runtime gives the bytes the inline executor gives."""

from __future__ import annotations

import shutil

import pytest

from singer.pipeline.engine import run_pipeline

pytest.importorskip("ray")


@pytest.mark.timeout(180)
def test_ray_executor_map_matches_inline(tmp_path, toy):
    twin = tmp_path / "twin"
    shutil.copytree(toy, twin)
    inline = run_pipeline(toy, ["square"])
    on_ray = run_pipeline(twin, ["square"], ["executor=ray", "executor.workers=2"])
    assert [r.status for r in on_ray] == ["ran", "ran"]
    assert on_ray[-1].outputs == inline[-1].outputs
    assert on_ray[-1].key == inline[-1].key  # the executor is not part of the key
