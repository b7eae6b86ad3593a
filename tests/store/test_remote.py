"""The remote cache against a real S3 server (SeaweedFS on 127.0.0.1, tests/store/conftest.py),
on the engine's toy project: push, pull and read-through; a record only after its blobs; corrupt
and missing blobs never served; interrupted and concurrent pushes; an unreachable remote; gc and
verify on the remote; no credential in anything singer writes or prints."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _env(store: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["SINGER_STORE"] = str(store)
    return env


def singer_in(project: Path, store: Path, *args: str, check: int | None = 0, timeout: float = 180):
    proc = subprocess.run([sys.executable, "-m", "singer", "--project", str(project), *args], capture_output=True,
                          text=True, env=_env(store), timeout=timeout)
    if check is not None:
        assert proc.returncode == check, f"exit {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    return proc


def rows(proc) -> dict[str, dict]:
    return {r["stage"]: r for r in json.loads(proc.stdout)}


def remote_keys(client, url: str, folder: str) -> list[str]:
    """Keys under the remote's `folder`, relative to its prefix."""
    bucket, prefix = url[len("s3://"):].split("/", 1)
    pages = client.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=f"{prefix}/{folder}/")
    return [item["Key"][len(prefix) + 1:] for page in pages for item in page.get("Contents", [])]


def split_url(url: str) -> tuple[str, str]:
    bucket, prefix = url[len("s3://"):].split("/", 1)
    return bucket, prefix


def test_push_then_an_empty_store_takes_every_stage_from_the_remote(toy, tmp_path, remote_env, calls):
    url, remote = remote_env
    first, second = tmp_path / "laptop", tmp_path / "cluster"
    ran = rows(singer_in(toy, first, "run", "--json", *remote))
    assert {r["status"] for r in ran.values()} == {"ran"}
    pushed = singer_in(toy, first, "push", *remote)
    assert "push:" in pushed.stdout and "0 already there" in pushed.stdout
    executed = len(calls(toy))
    status = json.loads(singer_in(toy, second, "status", "--json", *remote).stdout)
    assert {s["stage"]: s["state"] for s in status} == {name: "remote" for name in ran}
    again = rows(singer_in(toy, second, "run", "--json", *remote))
    assert {r["status"] for r in again.values()} == {"cached"} and {r.get("source") for r in again.values()} == {"remote"}
    assert len(calls(toy)) == executed  # nothing computed
    assert {n: r["key"] for n, r in again.items()} == {n: r["key"] for n, r in ran.items()}
    for name in ran:  # the same bytes, verified on the way in
        a = json.loads((first / "actions" / f"{ran[name]['key']}.json").read_text())["outputs"]
        b = json.loads((second / "actions" / f"{ran[name]['key']}.json").read_text())
        assert {k: v["hash"] for k, v in a.items()} == {k: v["hash"] for k, v in b["outputs"].items()}
        assert b["fetched"]["from"] == url
    assert singer_in(toy, second, "verify").returncode == 0
    # A second push sends nothing: uploads are idempotent.
    assert f"0 records sent, {len(ran)} already there" in singer_in(toy, first, "push", *remote).stdout


def test_write_through_pushes_each_stage_that_ran_and_a_pull_verifies_it(toy, tmp_path, remote_env):
    url, remote = remote_env
    singer_in(toy, tmp_path / "a", "run", *remote, "+store.push=on_success")
    pulled = singer_in(toy, tmp_path / "b", "pull", "--json", *remote)
    report = json.loads(pulled.stdout)
    assert report["problems"] == [] and report["not_on_remote"] == [] and report["records"]
    status = json.loads(singer_in(toy, tmp_path / "b", "status", "--json").stdout)  # no remote needed now
    assert {s["state"] for s in status} == {"fresh"}


def test_a_corrupt_remote_blob_is_quarantined_never_used_and_the_stage_computed_locally(
        toy, tmp_path, remote_env, s3_server):
    url, remote = remote_env
    bucket, prefix = split_url(url)
    ran = rows(singer_in(toy, tmp_path / "a", "run", "--json", *remote, "+store.push=on_success"))
    square = json.loads((tmp_path / "a" / "actions" / f"{ran['square']['key']}.json").read_text())
    digest = square["outputs"]["table"]["hash"]
    client = s3_server.client()
    client.put_object(Bucket=bucket, Key=f"{prefix}/objects/sha256/{digest[:2]}/{digest[2:]}", Body=b"not the table")
    again = singer_in(toy, tmp_path / "b", "run", "--json", *remote)
    statuses = {n: (r["status"], r.get("source", "local")) for n, r in rows(again).items()}
    assert statuses["square"] == ("ran", "local")
    assert statuses["make_numbers"] == ("cached", "remote")
    assert statuses["train@small"] == ("cached", "remote")  # early cutoff: the same bytes recomputed
    assert "do not match its name; quarantined" in again.stderr
    assert (tmp_path / "b" / "quarantine" / f"remote-{digest}").read_bytes() == b"not the table"
    assert remote_keys(client, url, "quarantine") == [f"quarantine/sha256/{digest}"]
    objects = (tmp_path / "b" / "objects" / "sha256" / digest[:2] / digest[2:]).read_bytes()
    assert objects == (tmp_path / "a" / "objects" / "sha256" / digest[:2] / digest[2:]).read_bytes()


def test_a_record_whose_blob_is_missing_is_never_served_and_verify_reports_it(toy, tmp_path, remote_env, s3_server):
    url, remote = remote_env
    bucket, prefix = split_url(url)
    ran = rows(singer_in(toy, tmp_path / "a", "run", "--json", *remote, "+store.push=on_success"))
    record = json.loads((tmp_path / "a" / "actions" / f"{ran['make_numbers']['key']}.json").read_text())
    digest = record["outputs"]["table"]["hash"]
    s3_server.client().delete_object(Bucket=bucket, Key=f"{prefix}/objects/sha256/{digest[:2]}/{digest[2:]}")
    status = {s["stage"]: s["state"] for s in json.loads(singer_in(toy, tmp_path / "b", "status", "--json",
                                                                   *remote).stdout)}
    assert status["make_numbers"] == "never-run"
    checked = singer_in(toy, tmp_path / "b", "verify", "--remote", "--json", *remote, check=1)
    broken = json.loads(checked.stdout)["broken_records"]
    assert [b["key"] for b in broken] == [ran["make_numbers"]["key"]] and broken[0]["missing"] == [digest]
    again = rows(singer_in(toy, tmp_path / "b", "run", "--json", *remote))
    assert again["make_numbers"]["status"] == "ran"
    assert again["square"].get("source") == "remote"  # the same bytes: downstream still served


def _remote_is_consistent(client, url: str) -> None:
    """Every record on the remote names only blobs the remote has, with the right bytes."""
    import hashlib

    bucket, prefix = split_url(url)
    present = {k.rsplit("/", 2)[-2] + k.rsplit("/", 1)[-1] for k in remote_keys(client, url, "objects")}
    for key in remote_keys(client, url, "actions"):
        record = json.loads(client.get_object(Bucket=bucket, Key=f"{prefix}/{key}")["Body"].read())
        for out in record["outputs"].values():
            assert out["hash"] in present, (key, out)
            body = client.get_object(Bucket=bucket, Key=f"{prefix}/objects/sha256/{out['hash'][:2]}/{out['hash'][2:]}")
            assert hashlib.sha256(body["Body"].read()).hexdigest() == out["hash"]


@pytest.mark.heavy
def test_a_push_killed_at_any_moment_leaves_nothing_a_pull_would_trust(toy, tmp_path, remote_env, s3_server):
    url, remote = remote_env
    bucket, prefix = split_url(url)
    client = s3_server.client()
    singer_in(toy, tmp_path / "a", "run", *remote)
    for delay in (0.3, 0.6, 0.9, 1.2, 1.6):
        proc = subprocess.Popen([sys.executable, "-m", "singer", "--project", str(toy), "push", *remote],
                                env=_env(tmp_path / "a"), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        _remote_is_consistent(client, url)
    singer_in(toy, tmp_path / "a", "push", *remote)  # finishing the push repairs nothing: nothing was broken
    _remote_is_consistent(client, url)
    assert singer_in(toy, tmp_path / "a", "verify", "--remote", *remote).returncode == 0


def test_two_machines_pushing_the_same_stages_at_once_both_succeed_and_one_record_wins(toy, tmp_path, remote_env,
                                                                                     s3_server):
    url, remote = remote_env
    bucket, prefix = split_url(url)
    for name in ("a", "b"):
        singer_in(toy, tmp_path / name, "run", *remote)
    procs = [subprocess.Popen([sys.executable, "-m", "singer", "--project", str(toy), "push", "--json", *remote],
                              env=_env(tmp_path / name), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for name in ("a", "b")]
    reports = []
    for proc in procs:
        out, err = proc.communicate(timeout=180)
        assert proc.returncode == 0, err
        reports.append(json.loads(out))
    records = remote_keys(s3_server.client(), url, "actions")
    stages = len(json.loads(singer_in(toy, tmp_path / "a", "status", "--json").stdout))
    assert len(records) == stages
    for key in (k.rsplit("/", 1)[-1][:-5] for k in records):  # each written by exactly one of them
        assert (key in reports[0]["records"]) != (key in reports[1]["records"])
    _remote_is_consistent(s3_server.client(), url)


def test_an_unreachable_remote_stops_a_pushing_run_before_any_stage_and_only_warns_a_reading_one(toy, tmp_path,
                                                                                             calls):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        dead = f"http://127.0.0.1:{s.getsockname()[1]}"
    remote = ["+store.remote=s3://singer-nowhere/cache", f"+store.endpoint={dead}", "+store.timeout_s=0.5"]
    refused = singer_in(toy, tmp_path / "a", "run", *remote, "+store.push=on_success", check=2)
    assert dead in refused.stderr and "store.push = on_success needs it" in refused.stderr
    assert calls(toy) == [] and not (tmp_path / "a" / "actions").exists()
    reading = singer_in(toy, tmp_path / "a", "run", "--json", *remote)
    assert {r["status"] for r in rows(reading).values()} == {"ran"}
    assert reading.stderr.count("going on without the remote") == 1 and dead in reading.stderr
    assert "unreachable" in singer_in(toy, tmp_path / "a", "push", *remote, check=2).stderr
    bad = singer_in(toy, tmp_path / "a", "status", "+store.remote=s3://key:secret@bucket/x", check=2)
    assert "credentials" in bad.stderr and "secret" not in bad.stderr.replace("credentials", "")


def test_gc_on_the_remote_keeps_what_the_refs_need_and_what_is_young(toy, tmp_path, remote_env, s3_server):
    url, remote = remote_env
    bucket, prefix = split_url(url)
    client = s3_server.client()
    old = rows(singer_in(toy, tmp_path / "a", "run", "--json", *remote, "+store.push=on_success"))
    new = rows(singer_in(toy, tmp_path / "a", "run", "--json", *remote, "+store.push=on_success", "square.power=3"))
    changed = {n for n in new if new[n]["key"] != old[n]["key"]}
    assert "square" in changed and "make_numbers" not in changed
    young = json.loads(singer_in(toy, tmp_path / "a", "gc", "--remote", "--keep", "1", "--json", *remote).stdout)
    assert young["records"] == [] and young["objects"] == []  # everything is within the grace period
    dry = json.loads(singer_in(toy, tmp_path / "a", "gc", "--remote", "--keep", "1", "--grace", "0", "--dry-run",
                               "--json", *remote).stdout)
    deleted = {r.rsplit("/", 1)[-1][:-5] for r in dry["records"]}
    assert deleted == {old[n]["key"] for n in changed}
    assert len(remote_keys(client, url, "actions")) == len(old) + len(changed)  # a dry run deletes nothing
    singer_in(toy, tmp_path / "a", "gc", "--remote", "--keep", "1", "--grace", "0", *remote)
    assert len(remote_keys(client, url, "actions")) == len(new)
    served = rows(singer_in(toy, tmp_path / "b", "run", "--json", *remote, "square.power=3"))
    assert {r.get("source") for r in served.values()} == {"remote"}
    _remote_is_consistent(client, url)


def test_no_credential_reaches_a_record_a_log_or_any_output(toy, tmp_path, remote_env, s3_server):
    url, remote = remote_env
    secret = s3_server.env()["AWS_SECRET_ACCESS_KEY"]
    store = tmp_path / "a"
    outputs = [singer_in(toy, store, "run", *remote, "+store.push=on_success"),
               singer_in(toy, store, "push", *remote), singer_in(toy, tmp_path / "b", "pull", *remote),
               singer_in(toy, tmp_path / "b", "status", *remote), singer_in(toy, store, "lineage", "compare", *remote),
               singer_in(toy, store, "show", "compare", *remote), singer_in(toy, store, "verify", "--remote", *remote)]
    for proc in outputs:
        assert secret not in proc.stdout + proc.stderr
    for root in (store, tmp_path / "b"):
        for path in root.rglob("*"):
            if path.is_file():
                assert secret.encode() not in path.read_bytes(), path


def test_verify_remote_samples_and_finds_a_corrupt_object(toy, tmp_path, remote_env, s3_server):
    url, remote = remote_env
    bucket, prefix = split_url(url)
    singer_in(toy, tmp_path / "a", "run", *remote, "+store.push=on_success")
    client = s3_server.client()
    objects = remote_keys(client, url, "objects")
    sampled = json.loads(singer_in(toy, tmp_path / "a", "verify", "--remote", "--sample", "2", "--json",
                                   *remote).stdout)
    assert (sampled["checked"], sampled["objects"], sampled["corrupt"]) == (2, len(objects), [])
    client.put_object(Bucket=bucket, Key=f"{prefix}/{objects[0]}", Body=b"rot")
    full = json.loads(singer_in(toy, tmp_path / "a", "verify", "--remote", "--json", *remote, check=1).stdout)
    digest = objects[0].rsplit("/", 2)[-2] + objects[0].rsplit("/", 1)[-1]
    assert full["corrupt"] == [digest] and full["broken_records"]  # its owner is now reported, never served
    assert singer_in(toy, tmp_path / "a", "verify", "--remote", *remote, "--sample", "0", check=2).returncode == 2


@pytest.mark.heavy
def test_a_remote_that_dies_mid_run_leaves_the_run_going_locally_and_nothing_partial(toy, tmp_path, monkeypatch):
    """Its own server (the module's must live on): stopped while `rounds` sleeps, then
    restarted from the same data to look at what the run left there."""
    from s3server import start_server, stop_server

    server = start_server(tmp_path / "weed")
    try:
        for name, value in server.env().items():
            monkeypatch.setenv(name, value)
        url = f"s3://{server.new_bucket()}/cache"
        remote = [f"+store.remote={url}", f"+store.endpoint={server.endpoint}", "+store.push=on_success",
                  "+store.timeout_s=1"]
        run = subprocess.Popen([sys.executable, "-m", "singer", "--project", str(toy), "run", "--json", *remote,
                                "rounds.sleep_s=4"], env=_env(tmp_path / "a"), stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 120
        while not (tmp_path / "calls.log").exists() or "rounds" not in (tmp_path / "calls.log").read_text():
            assert time.monotonic() < deadline and run.poll() is None, "the run never reached `rounds`"
            time.sleep(0.2)
        stop_server(server.process)
        out, err = run.communicate(timeout=180)
        assert run.returncode == 0, err
        assert {r["status"] for r in json.loads(out)} == {"ran"}
        assert err.count("going on without the remote (nothing partial was pushed)") == 1
        server = start_server(tmp_path / "weed")
        server.wait_for(split_url(url)[0])
        client = server.client()
        _remote_is_consistent(client, url)
        pushed = remote_keys(client, url, "actions")
        assert 0 < len(pushed) < len(json.loads(out))  # the stages before the outage, and only those
        back = [f"+store.remote={url}", f"+store.endpoint={server.endpoint}"]  # restarted on new ports
        assert singer_in(toy, tmp_path / "a", "verify", "--remote", *back).returncode == 0
    finally:
        stop_server(server.process)
