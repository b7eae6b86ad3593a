"""Crashes, concurrency, corruption and garbage collection, through the real CLI."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

from pathlib import Path

from singer.store import Store

REPO = Path(__file__).resolve().parents[2]


def _popen(project, *args):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.Popen(
        [sys.executable, "-m", "singer", "--project", str(project), *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )


def test_substeps_resume_after_sigkill(toy, calls, singer):
    overrides = ["rounds", "rounds.count=5", "rounds.sleep_s=0.4"]
    proc = _popen(toy, "run", *overrides)
    substeps = toy / "artifacts" / "substeps"
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        if substeps.is_dir() and len([n for n in os.listdir(substeps) if n.endswith(".json")]) >= 2:
            break
        if proc.poll() is not None:
            raise AssertionError(f"run ended before it could be killed: {proc.communicate()}")
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = len([n for n in os.listdir(substeps) if n.endswith(".json")])
    assert 2 <= done_before < 5
    assert not Store(toy / "artifacts").read_ref("rounds")  # the stage never finished

    singer(toy, "run", *overrides, check=0)
    rounds = [c for c in calls(toy) if c.startswith("rounds:")]
    for index in range(done_before):
        assert rounds.count(f"rounds:{index}") == 1, rounds  # finished pieces were reused
    assert {f"rounds:{i}" for i in range(5)} <= set(rounds)
    staging = toy / "artifacts" / "staging"
    assert not staging.exists() or not os.listdir(staging)  # the killed run's leftovers are gone


def test_two_concurrent_runs_compute_each_stage_once(toy, calls, singer):
    args = ["run", "--json", "rounds.sleep_s=0.3"]
    first, second = _popen(toy, *args), _popen(toy, *args)
    out_a, err_a = first.communicate(timeout=120)
    out_b, err_b = second.communicate(timeout=120)
    assert first.returncode == 0, err_a
    assert second.returncode == 0, err_b
    a = {r["stage"]: r for r in json.loads(out_a)}
    b = {r["stage"]: r for r in json.loads(out_b)}
    for stage in a:
        assert a[stage]["key"] == b[stage]["key"]
        assert sorted([a[stage]["status"], b[stage]["status"]]) == ["cached", "ran"], stage
    stage_calls = [c for c in calls(toy) if ":" not in c]
    assert sorted(stage_calls) == sorted(set(stage_calls))  # nothing computed twice
    assert len(set(stage_calls)) == len(a)
    singer(toy, "verify", check=0)


def test_flipped_byte_is_found_by_verify_and_recomputed(toy, singer):
    singer(toy, "run", check=0)
    store = Store(toy / "artifacts")
    record = store.read_record(store.read_ref("square")["key"])
    digest = record["outputs"]["table"]["hash"]
    path = store.object_path(digest)
    os.chmod(path, 0o644)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))

    proc = singer(toy, "verify", check=1)
    assert digest in proc.stdout and "square.table" in proc.stdout
    assert not path.exists() and (store.quarantine / digest).exists()
    status = json.loads(singer(toy, "status", "--json", check=0).stdout)
    square = next(s for s in status if s["stage"] == "square")
    assert square["state"] == "stale" and any("missing" in r for r in square["reasons"])

    results = {r["stage"]: r["status"] for r in json.loads(singer(toy, "run", "--json", check=0).stdout)}
    assert results["square"] == "ran"
    assert all(v == "cached" for s, v in results.items() if s != "square")  # same bytes: early cutoff
    assert store.object_path(digest).exists()
    singer(toy, "verify", check=0)


def test_gc_keeps_current_runs_and_deletes_the_rest(toy, singer, calls):
    singer(toy, "run", check=0)
    singer(toy, "run", "square.power=3", check=0)
    singer(toy, "run", check=0)
    store = Store(toy / "artifacts")
    objects_before = {d for d, _ in store.iter_objects()}
    records_before = {r["key"] for r in store.iter_records()}

    dry = json.loads(singer(toy, "gc", "--dry-run", "--keep", "1", "--json", check=0).stdout)
    assert dry["records"] and dry["objects"]
    assert {d for d, _ in store.iter_objects()} == objects_before  # dry run deletes nothing

    two = json.loads(singer(toy, "gc", "--keep", "2", "--json", check=0).stdout)
    assert two["records"] == []  # both configurations are among the newest two

    done = json.loads(singer(toy, "gc", "--keep", "1", "--json", check=0).stdout)
    assert set(done["records"]) == set(dry["records"])
    assert {r["key"] for r in store.iter_records()} == records_before - set(done["records"])
    assert not any(store.has_object(d) for d in done["objects"])
    status = json.loads(singer(toy, "status", "--json", check=0).stdout)
    assert {s["state"] for s in status} == {"fresh"}
    rounds_before = [c for c in calls(toy) if c.startswith("rounds:")]
    singer(toy, "run", "--force", "rounds", check=0)
    assert [c for c in calls(toy) if c.startswith("rounds:")] == rounds_before  # sub-steps kept
    rerun = {r["stage"]: r["status"] for r in json.loads(singer(toy, "run", "square.power=3", "--json", check=0).stdout)}
    assert rerun["square"] == "ran"
