"""DAgger rounds are cached sub-steps: a run killed (SIGKILL) after round 1 resumes at round 2,
ends exactly where an uninterrupted run ends, and keeps the round the rollback rule picks."""

import json
import shutil
import signal
import subprocess
import sys
import time

import pyarrow.parquet as pq

from conftest_stages import run_project, singer_env


def round_records(store) -> dict[int, dict]:
    records = {}
    for record in (store / "substeps").glob("*.json"):
        doc = json.loads(record.read_text())
        if doc.get("name") == "round" and doc.get("stage") == "dagger@plain":
            records[int(doc["identity"]["round"])] = doc
    return records


def substep_files(store) -> dict[str, dict]:
    """Every dagger@plain sub-step's files, by name and identity."""
    out = {}
    for record in (store / "substeps").glob("*.json"):
        doc = json.loads(record.read_text())
        if doc.get("stage") == "dagger@plain":
            out[f"{doc['name']} {json.dumps(doc['identity'], sort_keys=True)}"] = doc["files"]
    return out


def finished_rounds(store) -> set[int]:
    return set(round_records(store))


def output_hashes(project, store, stage, args) -> dict[str, str]:
    shown = json.loads(run_project(project, store, "show", stage, *args, "--json").stdout)
    return {o["name"]: o["hash"] for o in shown["outputs"]}


def test_dagger_resumes_after_a_kill(tiny_bc, tmp_path):
    project, bc_store = tiny_bc
    store = tmp_path / "store"
    args = ["profile=tiny", "dagger.rounds=2", "executor.workers=1"]
    shutil.copytree(bc_store, store, symlinks=True)
    clean_store = tmp_path / "clean-store"  # for an uninterrupted run from the same BC policy
    shutil.copytree(bc_store, clean_store, symlinks=True)
    cmd = [sys.executable, "-m", "singer", "--project", str(project), "run", "dagger@plain", *args]
    proc = subprocess.Popen(cmd, cwd=project, env=singer_env(store), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 600
    while 1 not in finished_rounds(store) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    assert proc.poll() is None, "the run finished before it could be killed; the test needs a slower round"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert finished_rounds(store) == {1}
    rerun = run_project(project, store, "run", "dagger@plain", *args)
    assert 'sub-step round {"round":1}: cached' in rerun.stderr
    assert 'sub-step round {"round":2}: done' in rerun.stderr

    # The rounds table: BC (round 0) and both rounds, the latter as their sub-steps recorded them.
    exported = tmp_path / "rounds.parquet"
    run_project(project, store, "export", "dagger@plain.rounds", *args, str(exported))
    table = pq.read_table(exported).to_pylist()
    assert [row["round"] for row in table] == [0, 1, 2]
    records = round_records(store)
    for row in table[1:]:
        step = store / "substeps" / records[row["round"]]["key"] / "round.json"
        recorded = json.loads(step.read_text())
        assert (row["val_success"], row["val_collision"], row["samples"]) == (
            recorded["val_success"], recorded["val_collision"], recorded["samples"])
    assert table[0]["samples"] < table[1]["samples"] < table[2]["samples"]  # aggregation adds data

    # Rollback: the highest validation success; ties -> lower collision, then the earlier round.
    best = min(table, key=lambda row: (-row["val_success"], row["val_collision"], row["round"]))["round"]
    assert [row["chosen"] for row in table] == [row["round"] == best for row in table]
    summary = json.loads(run_project(project, store, "show", "dagger@plain", *args, "--json").stdout)["summary"]
    assert summary["chosen_round"] == best
    assert summary["best_val_success"] == table[best]["val_success"]
    assert summary["bc_val_success"] == table[0]["val_success"]
    # ...and the stage's weights are that round's policy, byte for byte.
    outputs = output_hashes(project, store, "dagger@plain", args)
    chosen_weights = (output_hashes(project, store, "bc@plain", args)["weights"] if best == 0
                      else records[best]["files"]["policy.safetensors"])
    assert outputs["weights"] == chosen_weights

    # An uninterrupted run from the same BC policy ends with the same bytes.
    straight = run_project(project, clean_store, "run", "dagger@plain", *args)
    assert 'sub-step round {"round":1}: done' in straight.stderr
    # Sub-step by sub-step first, so a mismatch names the step and the files that differ.
    resumed_steps, straight_steps = substep_files(store), substep_files(clean_store)
    assert sorted(resumed_steps) == sorted(straight_steps)
    differing = {step: sorted(name for name, digest in files.items() if straight_steps[step].get(name) != digest)
                 for step, files in resumed_steps.items()}
    differing = {step: names for step, names in differing.items() if names}
    straight_records = round_records(clean_store)
    assert not differing, (f"sub-step files differ between the resumed and the uninterrupted run: {differing}; "
                           + "; ".join(f"round {r}: {(store / 'substeps' / records[r]['key'] / 'round.json').read_text()} vs "
                                       f"{(clean_store / 'substeps' / straight_records[r]['key'] / 'round.json').read_text()}"
                                       for r in (1, 2)))
    assert output_hashes(project, clean_store, "dagger@plain", args) == outputs
