"""The expert and augment stages at profile=tiny: expert flights succeed, and augmentation
is deterministic for a seed and independent of the number of workers."""

import hashlib
import json
from pathlib import Path

from conftest_stages import run_project


def samples_digest(project: Path, store: Path, workers: int) -> tuple[str, dict]:
    run_project(project, store, "run", "augment", "profile=tiny", f"executor.workers={workers}")
    out = store.parent / f"samples-{workers}.parquet"
    run_project(project, store, "export", "profile=tiny", "augment.samples", str(out))
    shown = json.loads(run_project(project, store, "show", "expert", "profile=tiny", "--json").stdout)
    return hashlib.sha256(out.read_bytes()).hexdigest(), shown


def test_augment_is_identical_with_one_and_two_workers(project, tmp_path):
    one, shown = samples_digest(project, tmp_path / "store1", 1)
    two, _ = samples_digest(project, tmp_path / "store2", 2)
    assert one == two
    summary = json.dumps(shown)
    assert "branches_failed" in summary


def test_expert_flights_on_tiny_succeed_without_collision(project, tmp_path):
    store = tmp_path / "store"
    run_project(project, store, "run", "expert", "profile=tiny", "executor.workers=1")
    record = json.loads(run_project(project, store, "show", "expert", "profile=tiny", "--json").stdout)
    text = json.dumps(record)
    summary = record.get("summary") or {}
    assert summary, f"no summary in {text[:400]}"
    assert summary["branches_failed"] == 0 and summary["expert_collisions"] == 0
    assert summary["branches_kept"] >= 3


def test_a_tiny_dagger_round_on_ray_matches_the_local_run(project, tmp_path):
    digests = {}
    for executor in ("executor=ray", "executor=local"):
        store = tmp_path / executor.split("=")[1]
        extra = ["executor.workers=2"] if executor == "executor=ray" else ["executor.workers=1"]
        run_project(project, store, "run", "dagger@plain", "profile=tiny", executor, *extra)
        out = tmp_path / f"rounds-{executor}.parquet"
        run_project(project, store, "export", "profile=tiny", "dagger@plain.rounds", str(out))
        digests[executor] = hashlib.sha256(out.read_bytes()).hexdigest()
    assert digests["executor=ray"] == digests["executor=local"]
