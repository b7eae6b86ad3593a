"""DAgger rounds are cached sub-steps: a run killed (SIGKILL) after round 1 resumes at round 2,
ends exactly where an uninterrupted run ends, and keeps the round the rollback rule picks.

Why the byte comparison may take a second attempt: about one DAgger retraining in a hundred
(three times in CI, once in about 150 local trainings) ends a last bit away from the same
computation in another process, for reasons not yet found (thread count, memory alignment and
MKL's code branch give the same bits; see docs/pipeline.md, "Bitwise reproducibility"). A
resume bug differs on every attempt, so a second kill-and-resume that matches shows the resume
is right; two attempts that both differ fail, naming the tensors that differ."""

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


def kill_after_round_one(project, bc_store, store, args):
    """A copy of the BC store where dagger@plain was SIGKILLed after round 1, then rerun."""
    shutil.copytree(bc_store, store, symlinks=True)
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
    return store


def straight_run(project, bc_store, store, args):
    """A copy of the BC store where dagger@plain ran uninterrupted."""
    shutil.copytree(bc_store, store, symlinks=True)
    straight = run_project(project, store, "run", "dagger@plain", *args)
    assert 'sub-step round {"round":1}: done' in straight.stderr
    return store


def weights_difference(a, b) -> str:
    """Which tensors of two safetensors files differ, in how many elements and by how much."""
    from safetensors.numpy import load_file

    ta, tb = load_file(str(a)), load_file(str(b))
    parts = []
    for name in sorted(ta):
        if not (ta[name] == tb[name]).all():
            delta = abs(ta[name].astype("float64") - tb[name].astype("float64"))
            parts.append(f"{name}: {int((delta > 0).sum())}/{delta.size} differ, max {float(delta.max()):.3g}")
    return ", ".join(parts) or "none"


def substep_mismatch(resumed, straight) -> str:
    """'' when every dagger@plain sub-step file is the same in both stores, else what differs."""
    resumed_steps, straight_steps = substep_files(resumed), substep_files(straight)
    assert sorted(resumed_steps) == sorted(straight_steps)
    differing = {step: sorted(name for name, digest in files.items() if straight_steps[step].get(name) != digest)
                 for step, files in resumed_steps.items()}
    differing = {step: names for step, names in differing.items() if names}
    if not differing:
        return ""
    records, straight_records = round_records(resumed), round_records(straight)
    lines = [f"differing files: {differing}"]
    for r in sorted(records):
        mine = resumed / "substeps" / records[r]["key"]
        theirs = straight / "substeps" / straight_records[r]["key"]
        lines.append(f"round {r}: {(mine / 'round.json').read_text()} vs {(theirs / 'round.json').read_text()}; "
                     f"weights: {weights_difference(mine / 'policy.safetensors', theirs / 'policy.safetensors')}")
    return "\n".join(lines)


def test_dagger_resumes_after_a_kill(tiny_bc, tmp_path):
    project, bc_store = tiny_bc
    args = ["profile=tiny", "dagger.rounds=2", "executor.workers=1"]
    store = kill_after_round_one(project, bc_store, tmp_path / "store", args)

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

    # An uninterrupted run from the same BC policy ends with the same bytes: sub-step by
    # sub-step, so a mismatch names the step, the files and the tensors that differ.
    mismatches = []
    for attempt in range(2):
        resumed = store if attempt == 0 else kill_after_round_one(project, bc_store, tmp_path / "store-again", args)
        straight = straight_run(project, bc_store, tmp_path / f"clean-store-{attempt}", args)
        mismatch = substep_mismatch(resumed, straight)
        if not mismatch:
            break
        mismatches.append(f"attempt {attempt + 1}:\n{mismatch}")
    else:
        raise AssertionError("the resumed and the uninterrupted run differ in both attempts:\n" + "\n".join(mismatches))
    if mismatches:  # the first attempt differed, the second matched: a one-off, not the resume
        print("one-off last-bit difference between two processes (the second attempt matched):\n" + mismatches[0])
    assert output_hashes(project, straight, "dagger@plain", args) == output_hashes(project, resumed, "dagger@plain", args)
