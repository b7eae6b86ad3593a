"""Moving records between the local store and a remote (`singer push`, `singer pull`, the
read-through of `singer run`), and keeping the remote honest (`verify --remote`, `gc --remote`).

Push, per run record: its sub-steps' files and records, then its own blobs (outputs and log),
then a check that every blob it names is on the remote, and only then the record, created
once. Fetch, per key: the remote record, a check that every blob it names is there (a record
with a missing blob is never served), each blob downloaded into staging and re-hashed before it
enters objects/, and the record last. A blob whose bytes do not match its name is quarantined
on both sides and the key counts as a miss: the stage is computed locally.
"""

from __future__ import annotations

import datetime as _dt
import os
import random
from dataclasses import dataclass, field

from singer.store.fsutil import remove_tree
from singer.store.remote import CorruptRemoteObject, Remote
from singer.store.store import Store


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def record_blobs(record: dict) -> list[str]:
    """The blobs a run record needs to be served: its outputs. (Its log travels along where it
    exists, but a record is served without it.)"""
    return list(dict.fromkeys(o["hash"] for o in (record.get("outputs") or {}).values()))


@dataclass
class Transfer:
    """What a push or pull moved (and what it could not)."""

    records: list[str] = field(default_factory=list)   # keys sent / received
    present: list[str] = field(default_factory=list)   # keys the other side had already
    substeps: int = 0
    blobs: int = 0
    bytes: int = 0
    problems: list[str] = field(default_factory=list)  # one line each: a missing or corrupt blob, ...


# ---- push --------------------------------------------------------------------------------
def push_record(store: Store, remote: Remote, key: str, report: Transfer, stage: str | None = None,
                substeps: bool = True) -> None:
    """Push one complete local record: sub-steps, blobs, then the record (create-only)."""
    record = store.read_record(key)
    if not store.record_complete(record):
        report.problems.append(f"record {key[:12]}: not a complete local run (failed, or objects missing): not pushed")
        return
    if substeps:
        for sub_key in record.get("substeps") or []:
            sub = store.read_substep(sub_key)
            if sub is None or not all(store.has_object(d) for d in sub.get("files", {}).values()):
                continue  # gc'd locally: the record does not need it to be served
            for digest in sub["files"].values():
                _upload(store, remote, digest, report)
            if remote.put_substep_once(sub_key, sub):
                report.substeps += 1
    if remote.has_record(key):
        report.present.append(key)
    else:
        blobs = record_blobs(record)
        for digest in blobs:
            _upload(store, remote, digest, report)
        if record.get("log") and store.has_object(record["log"]):
            _upload(store, remote, record["log"], report)
        missing = [d for d in blobs if not remote.has_object(d)]
        if missing:  # another machine's gc, or a quarantine, raced this push: never name a missing blob
            report.problems.append(f"record {key[:12]}: blobs {', '.join(d[:12] for d in missing)} vanished from the "
                                   "remote during the push: record not written")
            return
        if remote.put_record_once(key, record):
            report.records.append(key)
        else:
            report.present.append(key)  # a concurrent push won; the blobs are the same
    name = stage or _stage_name(record)
    if name:
        remote.update_ref(name, key, _now())


def _stage_name(record: dict) -> str | None:
    stage = record.get("stage")
    if not stage:
        return None
    return f"{stage}@{record['variant']}" if record.get("variant") else str(stage)


def _upload(store: Store, remote: Remote, digest: str, report: Transfer) -> None:
    path = store.object_path(digest)
    if remote.upload_object(digest, path):
        report.blobs += 1
        report.bytes += path.stat().st_size


def closure_keys(store: Store, keys: list[str]) -> list[str]:
    """`keys` and, transitively, the keys of the records that produced their inputs (what a
    target was built from), producers first."""
    out: list[str] = []
    seen: set[str] = set()

    def visit(key: str) -> None:
        if key in seen:
            return
        seen.add(key)
        record = store.read_record(key) or {}
        for info in (record.get("inputs") or {}).values():
            if info.get("key"):
                visit(info["key"])
        out.append(key)

    for key in keys:
        visit(key)
    return out


def push(store: Store, remote: Remote, keys: list[str], *, substeps: bool = True, echo=None) -> Transfer:
    """Push `keys` and everything they were built from."""
    report = Transfer()
    ordered = closure_keys(store, keys)
    for i, key in enumerate(ordered, 1):
        push_record(store, remote, key, report, substeps=substeps)
        if echo:
            echo(f"push {i}/{len(ordered)}  {_stage_name(store.read_record(key) or {}) or key[:12]}")
    return report


# ---- fetch / pull ------------------------------------------------------------------------
def servable(remote: Remote, key: str, have=lambda digest: False) -> tuple[dict | None, str | None]:
    """The remote's record for `key` when it may be served: a successful run of that key whose
    every output blob is on the remote (blobs `have` says are here already need not be).
    Else (None, why), the reason None when the remote simply has no record."""
    record = remote.read_record(key)
    if record is None:
        return None, None
    if record.get("status") != "ok" or record.get("key") != key:
        return None, f"remote record {key[:12]} is not a successful run of that key: not used"
    missing = [d for d in record_blobs(record) if not have(d) and not remote.has_object(d)]
    if missing:
        return None, (f"remote record {key[:12]} names blobs the remote does not have "
                      f"({', '.join(d[:12] for d in missing)}): not served")
    return record, None


def fetch_record(store: Store, remote: Remote, key: str, report: Transfer | None = None,
                 substeps: bool = False) -> dict | None:
    """Bring the remote's complete record for `key` into the local store: every blob checked
    to exist, downloaded and re-hashed first, the record last. None (with the reason in
    `report.problems`) when the remote has no such record or cannot serve it whole."""
    report = report if report is not None else Transfer()
    local = store.read_record(key)
    if store.record_complete(local):
        report.present.append(key)
        return local
    record, problem = servable(remote, key, have=store.has_object)
    if problem:
        report.problems.append(problem)
    if record is None:
        return None
    for digest in [d for d in record_blobs(record) if not store.has_object(d)]:
        if not _download(store, remote, digest, report):
            return None
    log = record.get("log")
    if log and not store.has_object(log) and remote.has_object(log):
        _download(store, remote, log, report)  # the stage's log, for `singer show`; not needed to serve
    if substeps:
        for sub_key in record.get("substeps") or []:
            fetch_substep(store, remote, sub_key, report)
    store.write_record(key, {**record, "fetched": {"from": remote.url, "at": _now()}})
    report.records.append(key)
    return store.read_record(key)


def fetch_substep(store: Store, remote: Remote, key: str, report: Transfer) -> bool:
    if store.substep_lookup(key) is not None:
        return True
    sub = remote.read_substep(key)
    if sub is None or sub.get("key") != key:
        return False
    files = sub.get("files") or {}
    for digest in files.values():
        if not store.has_object(digest):
            if not remote.has_object(digest) or not _download(store, remote, digest, report):
                return False
    from singer.store.canonical import canonical_json
    from singer.store.fsutil import atomic_write_text

    store._materialize_substep(key, files)
    atomic_write_text(store.substep_record_path(key), canonical_json(sub))
    report.substeps += 1
    return True


def _download(store: Store, remote: Remote, digest: str, report: Transfer) -> bool:
    """One blob into objects/ through staging, verified; a mismatch is quarantined here
    (quarantine/remote-<digest>) and on the remote, and reported."""
    folder = store.new_staging_dir(f"pull-{digest[:12]}")
    try:
        dest = folder / "blob"
        try:
            remote.download_object(digest, dest)
        except CorruptRemoteObject:
            store.quarantine.mkdir(parents=True, exist_ok=True)
            os.replace(dest, store.quarantine / f"remote-{digest}")
            try:
                remote.quarantine_object(digest)
            except Exception as error:  # the local quarantine and the report stand either way
                report.problems.append(f"could not quarantine remote object {digest[:12]}: {error}")
            report.problems.append(f"remote object {digest[:12]}: its bytes do not match its name; quarantined "
                                   f"(local copy {store.quarantine / f'remote-{digest}'}), not used")
            return False
        size = dest.stat().st_size
        store.put_file(dest)
        report.blobs += 1
        report.bytes += size
        return True
    finally:
        remove_tree(folder)


def pull(store: Store, remote: Remote, keys: list[str], *, substeps: bool = True, echo=None) -> Transfer:
    """Fetch `keys` and, transitively, the records that produced their inputs."""
    report = Transfer()
    queue, seen = list(keys), set()
    while queue:
        key = queue.pop()
        if key in seen:
            continue
        seen.add(key)
        record = fetch_record(store, remote, key, report, substeps=substeps)
        if echo:
            echo(f"pull  {_stage_name(record or {}) or key[:12]}  {'ok' if record else 'not available'}")
        if record is not None:
            queue += [i["key"] for i in (record.get("inputs") or {}).values() if i.get("key")]
    return report


# ---- verify / gc on the remote -------------------------------------------------------------
@dataclass
class RemoteCheck:
    objects: int = 0
    checked: int = 0
    corrupt: list[str] = field(default_factory=list)          # digests quarantined
    broken_records: list[dict] = field(default_factory=list)  # {"key", "missing": [digests]}


def verify_remote(store: Store, remote: Remote, sample: int | None = None, seed: int = 0) -> RemoteCheck:
    """Re-hash the remote's objects (all, or a random `sample`), quarantining corrupt ones, and
    list the records that name a blob the remote no longer has."""
    check = RemoteCheck()
    present = {}
    for rel, size, _ in remote.iter_keys("objects/sha256"):
        parts = rel.split("/")
        present[parts[-2] + parts[-1]] = size
    check.objects = len(present)
    digests = sorted(present)
    if sample is not None and sample < len(digests):
        digests = sorted(random.Random(seed).sample(digests, sample))
    for digest in digests:
        folder = store.new_staging_dir(f"verify-{digest[:12]}")
        try:
            remote.download_object(digest, folder / "blob")
        except CorruptRemoteObject:
            remote.quarantine_object(digest)
            check.corrupt.append(digest)
            present.pop(digest, None)
        finally:
            remove_tree(folder)
        check.checked += 1
    for rel, _, _ in remote.iter_keys("actions"):
        key = rel.rsplit("/", 1)[-1].removesuffix(".json")
        record = remote.read_record(key) or {}
        missing = [d for d in record_blobs(record) if d not in present]
        if missing:
            check.broken_records.append({"key": key, "stage": _stage_name(record), "missing": missing})
    return check


@dataclass
class RemoteGC:
    kept_records: int = 0
    records: list[str] = field(default_factory=list)
    substeps: list[str] = field(default_factory=list)
    objects: list[str] = field(default_factory=list)
    bytes: int = 0
    dry_run: bool = False


def gc_remote(remote: Remote, *, keep: int = 3, grace_s: float = 86400.0, dry_run: bool = False,
              now: float | None = None) -> RemoteGC:
    """Delete what no remote ref needs: kept are the newest `keep` keys of every remote ref,
    transitively the records that produced their inputs, their sub-steps, and every blob those
    name. Anything younger than `grace_s` is kept too: a push in flight uploads its blobs before
    its record, and they must not vanish in between."""
    import time

    now = time.time() if now is None else now
    report = RemoteGC(dry_run=dry_run)
    records = {rel.rsplit("/", 1)[-1].removesuffix(".json"): (rel, mtime) for rel, _, mtime in remote.iter_keys("actions")}
    kept: set[str] = set()
    stack = []
    for rel, _, _ in remote.iter_keys("refs"):
        ref = remote._get_json(remote._key(rel)) or {}
        stack += list(ref.get("history") or [])[:keep]
    bodies: dict[str, dict] = {}
    while stack:
        key = stack.pop()
        if key in kept or key not in records:
            continue
        kept.add(key)
        bodies[key] = remote.read_record(key) or {}
        stack += [i["key"] for i in (bodies[key].get("inputs") or {}).values() if i.get("key")]
    needed_blobs: set[str] = set()
    needed_subs: set[str] = set()
    for body in bodies.values():
        needed_blobs.update(record_blobs(body))
        if body.get("log"):
            needed_blobs.add(body["log"])
        needed_subs.update(body.get("substeps") or [])
    subs = {rel.rsplit("/", 1)[-1].removesuffix(".json"): (rel, mtime) for rel, _, mtime in remote.iter_keys("substeps")}
    for key, (rel, mtime) in subs.items():
        if key in needed_subs or now - mtime < grace_s:
            needed_blobs.update((remote.read_substep(key) or {}).get("files", {}).values())
        else:
            report.substeps.append(rel)
    report.kept_records = len(kept)
    report.records = [rel for key, (rel, mtime) in records.items() if key not in kept and now - mtime >= grace_s]
    for rel, size, mtime in remote.iter_keys("objects/sha256"):
        parts = rel.split("/")
        if parts[-2] + parts[-1] not in needed_blobs and now - mtime >= grace_s:
            report.objects.append(rel)
            report.bytes += size
    if not dry_run:
        # Records first: a record never names a blob already deleted.
        remote.delete(report.records)
        remote.delete(report.substeps)
        remote.delete(report.objects)
    return report
