"""A user's PLY and its metadata YAML enter the scene stage's key by content."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest_stages import run_project
from singer.pipeline.scratch import scratch_project

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def ply_project(tmp_path):
    from singer.sim.ply import write_scene
    from singer.sim.room import build_room

    project = scratch_project(REPO, tmp_path / "project", copy=("pipeline.yaml", "conf", "stages"), link=("singer",))
    (tmp_path / "user").mkdir()
    ply, meta = write_scene(build_room(seed=0, density=0.3), tmp_path / "user" / "room.ply")
    return project, tmp_path / "store", ply, meta


def _statuses(proc) -> dict[str, str]:
    return {row["stage"]: row["status"] for row in json.loads(proc.stdout)}


def _status(project, store, *overrides) -> dict[str, dict]:
    proc = run_project(project, store, "status", *overrides, "--json")
    return {row["stage"]: row for row in json.loads(proc.stdout)}


def test_editing_the_ply_or_its_yaml_in_place_reruns_what_it_must(ply_project, tmp_path):
    project, store, ply, meta = ply_project
    args = ("perception_train", "profile=tiny", "scene=ply", f"scene.path={ply}", "--json")
    first = _statuses(run_project(project, store, "run", *args))
    assert first == {"scene": "ran", "perception_train": "ran"}

    # A comment in the YAML: new content, same parsed metadata. scene re-runs, writes the
    # same bytes, and perception_train stays cached (early cutoff).
    meta.write_text(meta.read_text() + "# a note\n")
    rows = _status(project, store, "profile=tiny", "scene=ply", f"scene.path={ply}")
    assert rows["scene"]["state"] == "stale" and "scene.yaml: content changed" in rows["scene"]["reasons"]
    assert _statuses(run_project(project, store, "run", *args)) == {"scene": "ran", "perception_train": "cached"}

    # The same PLY bytes written again (new mtime): the key does not move.
    ply.write_bytes(ply.read_bytes())
    assert _statuses(run_project(project, store, "run", *args)) == {"scene": "cached", "perception_train": "cached"}

    # Colours edited in place: same path, same size, other bytes.
    from singer.sim.ply import read_scene, write_scene

    size = ply.stat().st_size
    scene = read_scene(ply, meta)
    scene.sh[:, 0, :] *= 0.9  # dimmer colours
    write_scene(scene, ply, tmp_path / "elsewhere.yaml")
    assert ply.stat().st_size == size
    rows = _status(project, store, "profile=tiny", "scene=ply", f"scene.path={ply}")
    assert rows["scene"]["state"] == "stale" and "scene.path: content changed" in rows["scene"]["reasons"]
    assert _statuses(run_project(project, store, "run", *args)) == {"scene": "ran", "perception_train": "ran"}


def test_a_missing_ply_is_bad_input_before_anything_runs(ply_project, tmp_path):
    import subprocess
    import sys

    from conftest_stages import singer_env

    project, store, _, _ = ply_project
    proc = subprocess.run([sys.executable, "-m", "singer", "--project", str(project), "run", "profile=tiny",
                           "scene=ply", f"scene.path={tmp_path / 'nope.ply'}"], capture_output=True, text=True,
                          env=singer_env(store), timeout=300)
    assert proc.returncode == 2
    assert "scene.path" in proc.stderr and "no such file" in proc.stderr
    assert not (store / "actions").exists() or not list((store / "actions").iterdir())
