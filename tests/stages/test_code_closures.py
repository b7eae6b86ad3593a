"""The repository's own pipeline: a code edit makes exactly the stages whose traced closure
holds the file stale, with the file named in the reason."""

from __future__ import annotations

from pathlib import Path

import pytest

from singer.pipeline.engine import Project, diff_reasons
from singer.pipeline.scratch import scratch_project

REPO = Path(__file__).resolve().parents[2]
EDITED = ["singer/learn/jobs.py", "stages/augment.py", "singer/sim/dynamics.py", "singer/sim/frames.py"]


@pytest.fixture
def copy(tmp_path) -> Path:
    # singer/ is copied, not linked: the test edits library files.
    return scratch_project(REPO, tmp_path / "project", copy=("pipeline.yaml", "conf", "stages", "singer"))


def _materials(root: Path) -> dict[str, dict]:
    project = Project(root, ["profile=tiny"])
    out = {}
    for name, stage in project.spec.stages.items():
        out[name] = project.material(stage, {dep: "0" * 64 for dep in stage.deps})
        out[name]["closure"] = project.closure(stage).files
    project.close()
    return out


@pytest.mark.parametrize("rel", EDITED)
def test_an_edit_makes_exactly_the_stages_whose_closure_holds_the_file_stale(copy, rel):
    before = _materials(copy)
    holders = {name for name, m in before.items() if rel in m["closure"]}
    assert holders, f"no stage's closure holds {rel}"
    path = copy / rel
    path.write_text(path.read_text() + "\n# an edit that changes no behaviour\n")
    after = _materials(copy)
    changed = {name for name in before if before[name]["code"] != after[name]["code"]}
    assert changed == holders
    for name in holders:
        previous = {k: v for k, v in before[name].items() if k != "inputs"}
        previous["inputs"] = {dep: {"hash": h} for dep, h in before[name]["inputs"].items()}
        assert f"code {rel} changed" in diff_reasons(after[name], previous, {})


def test_the_rollout_glue_is_in_the_closure_of_every_stage_that_flies_a_policy(copy):
    closures = {name: m["closure"] for name, m in _materials(copy).items()}
    for name in ("dagger@plain", "dagger@centroid", "failures", "eval_bc@plain", "eval_dagger@centroid", "eval_verify",
                 "eval_oracle", "eval_iql@full", "eval_iql@head"):
        assert "singer/learn/jobs.py" in closures[name], name
    assert "singer/learn/jobs.py" not in closures["scene"]
    for name, files in closures.items():
        assert "singer/pipeline/engine.py" not in files, name  # stages do not import the engine


def test_a_comment_edit_outside_every_closure_makes_nothing_stale(copy):
    before = _materials(copy)
    inside = set().union(*(m["closure"] for m in before.values()))
    outside = sorted(p.relative_to(copy).as_posix() for p in (copy / "singer").rglob("*.py")
                     if p.relative_to(copy).as_posix() not in inside)
    assert "singer/cli.py" in outside
    for rel in outside:
        path = copy / rel
        path.write_text(path.read_text() + "\n# a comment\n")
    after = _materials(copy)
    assert all(before[name]["code"] == after[name]["code"] for name in before)


def test_the_stages_that_fly_do_not_depend_on_the_vehicle_runtime():
    """rollout.runtime=onnx exports graphs in the flight workers (singer.policy.graphs), but the
    pilot's export and the torch-free runtime are for vehicles: editing them must leave every
    training and evaluation stage's cache valid."""
    project = Project(REPO, ["profile=tiny"])
    try:
        closures = {name: project.closure(stage).files for name, stage in project.spec.stages.items()}
    finally:
        project.close()
    flying = {name: files for name, files in closures.items() if "singer/policy/onnx_loop.py" in files}
    assert {"dagger@centroid", "failures", "eval_dagger@centroid"} <= set(flying)
    for name, files in flying.items():
        vehicle = [f for f in files if f.startswith("singer/deploy/") or f in ("singer/policy/export.py",
                                                                             "singer/policy/quantize.py")]
        assert vehicle == [], f"{name}'s key covers {vehicle}"
        assert "singer/policy/graphs.py" in files
