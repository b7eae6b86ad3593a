"""The expert and augment stages at profile=tiny: expert flights succeed, and augmentation
is deterministic for a seed and independent of the number of workers; a DAgger round on Ray
gives the bytes of the local run. All start from the shared tiny run (`tiny_bc`, built once per test run)."""

import hashlib
import json
import shutil
from pathlib import Path

from conftest_stages import run_project

TINY = ["profile=tiny"]


def exported_digest(project: Path, store: Path, artifact: str, out: Path) -> str:
    run_project(project, store, "export", *TINY, artifact, str(out))
    return hashlib.sha256(out.read_bytes()).hexdigest()


def copied(store: Path, dest: Path) -> Path:
    shutil.copytree(store, dest, symlinks=True)
    return dest


def test_augment_is_identical_with_one_and_two_workers(tiny_bc, tmp_path):
    project, store = tiny_bc
    one = exported_digest(project, store, "augment.samples", tmp_path / "samples-1.parquet")
    two_store = copied(store, tmp_path / "store2")
    # Forget augment's cached rollout sub-steps, so two workers really fly them again.
    for record in (two_store / "substeps").glob("*.json"):
        if json.loads(record.read_text()).get("stage") == "augment":
            shutil.rmtree(two_store / "substeps" / record.stem)
            record.unlink()
    rerun = run_project(project, two_store, "run", "augment", *TINY, "executor.workers=2", "--force", "augment")
    assert "sub-step rollouts" in rerun.stderr and ": done" in rerun.stderr and ": cached" not in rerun.stderr
    assert exported_digest(project, two_store, "augment.samples", tmp_path / "samples-2.parquet") == one


def test_expert_flights_on_tiny_succeed_without_collision(tiny_bc):
    project, store = tiny_bc
    record = json.loads(run_project(project, store, "show", "expert", *TINY, "--json").stdout)
    summary = record.get("summary") or {}
    assert summary, f"no summary in {json.dumps(record)[:400]}"
    assert "branches_failed" in summary
    assert summary["branches_failed"] == 0 and summary["expert_collisions"] == 0
    assert summary["branches_kept"] >= 3


def test_a_tiny_dagger_round_on_ray_matches_the_local_run(tiny_bc, tmp_path):
    project, store = tiny_bc
    digests = {}
    for executor, workers in (("ray", 2), ("local", 1)):
        run_store = copied(store, tmp_path / executor)
        run_project(project, run_store, "run", "dagger@plain", *TINY, f"executor={executor}", f"executor.workers={workers}")
        digests[executor] = exported_digest(project, run_store, "dagger@plain.rounds", tmp_path / f"rounds-{executor}.parquet")
    assert digests["ray"] == digests["local"]
