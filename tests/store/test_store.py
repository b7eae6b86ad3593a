"""The content-addressed store: objects, stat cache, locks, sub-steps, canonical JSON."""

from __future__ import annotations

import hashlib
import os
import stat
import time

import pytest

from singer.store import FileLock, StatCache, Store, canonical_json, sha256_file
from singer.store import hashing


def test_put_file_is_content_addressed_read_only_and_deduplicated(tmp_path):
    store = Store(tmp_path / "store")
    data = b"hello store\n" * 100
    first = store.new_staging_dir("t") / "a.bin"
    first.write_bytes(data)
    digest, size = store.put_file(first)
    assert digest == hashlib.sha256(data).hexdigest() and size == len(data)
    path = store.object_path(digest)
    assert path.read_bytes() == data
    assert path.parent.name == digest[:2] and path.name == digest[2:]
    assert not path.stat().st_mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH)
    assert not first.exists()
    second = store.new_staging_dir("t") / "b.bin"
    second.write_bytes(data)
    assert store.put_file(second)[0] == digest
    assert [d for d, _ in store.iter_objects()] == [digest]


def test_sha256_file_matches_hashlib(tmp_path):
    path = tmp_path / "big"
    data = os.urandom(9 * 1024 * 1024 + 17)  # crosses the 4 MiB read buffer
    path.write_bytes(data)
    assert sha256_file(path) == hashlib.sha256(data).hexdigest()


def test_stat_cache_hashes_an_unchanged_file_once(tmp_path, monkeypatch):
    path = tmp_path / "code.py"
    path.write_text("x = 1\n")
    old = time.time() - 60
    os.utime(path, (old, old))  # outside the racy window
    count = {"n": 0}
    real = hashing.sha256_file

    def counting(p):
        count["n"] += 1
        return real(p)

    monkeypatch.setattr(hashing, "sha256_file", counting)
    cache = StatCache(tmp_path / "stat.json")
    first = cache.hash(path)
    cache.save()
    again = StatCache(tmp_path / "stat.json")
    assert again.hash(path) == first
    assert count["n"] == 1
    path.write_text("x = 2\n")
    os.utime(path, (old + 1, old + 1))
    assert again.hash(path) != first
    assert count["n"] == 2


def test_stat_cache_does_not_trust_a_just_written_file(tmp_path, monkeypatch):
    path = tmp_path / "fresh.py"
    path.write_text("a")
    cache = StatCache(tmp_path / "stat.json")
    cache.hash(path)
    assert str(path) not in cache._entries


def test_canonical_json_ignores_key_order():
    assert canonical_json({"b": 1, "a": [1, {"d": 2, "c": 3}]}) == '{"a":[1,{"c":3,"d":2}],"b":1}'
    assert canonical_json({"a": 1, "b": 2}) == canonical_json({"b": 2, "a": 1})
    with pytest.raises(ValueError):
        canonical_json(float("nan"))


def test_file_lock_excludes_a_second_holder(tmp_path):
    first = FileLock(tmp_path / "k.lock")
    second = FileLock(tmp_path / "k.lock")
    assert first.acquire()
    assert not second.acquire(blocking=False)
    first.release()
    assert second.acquire(blocking=False)
    second.release()


def test_substep_commit_and_lookup(tmp_path):
    store = Store(tmp_path / "store")
    key = "ab" * 32
    assert store.substep_lookup(key) is None
    work = store.new_staging_dir("s")
    (work / "sub").mkdir()
    (work / "sub" / "x.txt").write_text("x")
    (work / "y.txt").write_text("y")
    folder = store.substep_commit(key, work, {"name": "n", "stage_key": "cd" * 32})
    assert (folder / "sub" / "x.txt").read_text() == "x"
    assert store.substep_lookup(key) == folder
    record = store.read_substep(key)
    assert set(record["files"]) == {"sub/x.txt", "y.txt"}
    # a missing object means the sub-step is not finished any more
    os.unlink(store.object_path(record["files"]["y.txt"]))
    assert store.substep_lookup(key) is None


def test_stale_staging_of_dead_processes_is_removed(tmp_path):
    store = Store(tmp_path / "store")
    dead = store.staging / "999999999-stage-x"
    dead.mkdir(parents=True)
    mine = store.new_staging_dir("live")
    store.clean_stale_staging()
    assert not dead.exists() and mine.exists()
