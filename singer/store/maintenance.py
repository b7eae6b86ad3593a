"""`verify` and `gc`.

verify
    Re-hashes every object. An object whose bytes no longer match its name is moved to
    `quarantine/` (never deleted: it is evidence); the run records that own it stay, so the
    next `singer run` sees a missing output and recomputes exactly those stages (and, thanks
    to early cutoff, nothing downstream when the recomputed bytes match). Sub-step records
    that referenced a quarantined object are dropped so the sub-step is recomputed.

gc: what is "kept"
    * For every stage (and variant), the newest `keep` keys in its ref history. A ref's history
      lists the keys that stage ran under or was found cached under, newest first, so this is
      "the latest run of each of the `keep` most recent configurations". The default `keep`
      is 3.
    * Transitively, every record that produced an input of a kept record (its lineage).
    * Sub-steps of kept stage keys, and sub-steps of stage keys that have no successful record
      yet: that is unfinished work a rerun resumes from.
    * The stage logs of kept records.
    Everything else is deleted: other records (including failed ones and records whose objects
    are gone), objects no kept record or sub-step references, stale staging folders, and the
    quarantine. Lock files are left alone: deleting a lock someone waits on would break the
    mutual exclusion, and they are empty.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from singer.store.fsutil import remove_tree
from singer.store.hashing import sha256_file
from singer.store.store import Store


@dataclass
class VerifyReport:
    checked: int = 0
    corrupt: list[dict] = field(default_factory=list)  # {"hash", "quarantined_to", "owners"}


def verify(store: Store, workers: int | None = None) -> VerifyReport:
    report = VerifyReport()
    objects = list(store.iter_objects())
    report.checked = len(objects)

    def check(item: tuple[str, Path]) -> tuple[str, Path, bool]:
        digest, path = item
        try:
            return digest, path, sha256_file(path) == digest
        except OSError:
            return digest, path, False

    # hashlib releases the GIL, so threads hash objects in parallel.
    with ThreadPoolExecutor(max_workers=workers or min(8, os.cpu_count() or 1)) as pool:
        results = list(pool.map(check, objects))
    bad = {digest: path for digest, path, ok in results if not ok}
    if not bad:
        return report
    owners: dict[str, list[str]] = {digest: [] for digest in bad}
    for record in store.iter_records():
        for name, out in record.get("outputs", {}).items():
            if out.get("hash") in owners:
                owners[out["hash"]].append(f"{record.get('stage')}.{name} (key {record.get('key', '')[:12]})")
    store.quarantine.mkdir(parents=True, exist_ok=True)
    for digest, path in bad.items():
        target = store.quarantine / digest
        if target.exists():
            target = store.quarantine / f"{digest}.{os.getpid()}"
        os.replace(path, target)
        report.corrupt.append({"hash": digest, "quarantined_to": str(target), "owners": owners[digest]})
    for sub in store.iter_substeps():
        if any(d in bad for d in sub.get("files", {}).values()):
            store.substep_record_path(sub["key"]).unlink(missing_ok=True)
            remove_tree(store.substep_dir(sub["key"]))
    return report


@dataclass
class GcReport:
    kept_records: int = 0
    deleted_records: list[str] = field(default_factory=list)
    deleted_objects: list[str] = field(default_factory=list)
    deleted_substeps: list[str] = field(default_factory=list)
    freed_bytes: int = 0
    dry_run: bool = False


def gc(store: Store, keep: int = 3, dry_run: bool = False) -> GcReport:
    report = GcReport(dry_run=dry_run)
    records = {r["key"]: r for r in store.iter_records() if "key" in r}

    def usable(key: str) -> bool:
        return store.record_complete(records.get(key))

    roots: list[str] = []
    for _, ref in store.iter_refs():
        roots.extend(k for k in ref.get("history", [ref.get("key")])[:keep] if k)
    kept: set[str] = set()
    stack = [k for k in roots if usable(k)]
    while stack:
        key = stack.pop()
        if key in kept:
            continue
        kept.add(key)
        for dep in records[key].get("inputs", {}).values():
            producer = dep.get("key")
            if producer and usable(producer) and producer not in kept:
                stack.append(producer)
    report.kept_records = len(kept)

    live_objects: set[str] = set()
    for key in kept:
        live_objects.update(out["hash"] for out in records[key].get("outputs", {}).values())
        if records[key].get("log"):
            live_objects.add(records[key]["log"])
    finished_stage_keys = {k for k, r in records.items() if r.get("status") == "ok"}
    doomed_substeps = []
    for sub in store.iter_substeps():
        stage_key = sub.get("stage_key")
        if stage_key in kept or stage_key not in finished_stage_keys:
            live_objects.update(sub.get("files", {}).values())
        else:
            doomed_substeps.append(sub["key"])

    report.deleted_records = sorted(k for k in records if k not in kept)
    report.deleted_substeps = sorted(doomed_substeps)
    for digest, path in store.iter_objects():
        if digest not in live_objects:
            report.deleted_objects.append(digest)
            try:
                report.freed_bytes += path.stat().st_size
            except OSError:
                pass
    if dry_run:
        return report

    for key in report.deleted_records:
        store.record_path(key).unlink(missing_ok=True)
    for key in report.deleted_substeps:
        store.substep_record_path(key).unlink(missing_ok=True)
        remove_tree(store.substep_dir(key))
    for digest in report.deleted_objects:
        store.object_path(digest).unlink(missing_ok=True)
    for name, ref in store.iter_refs():
        history = [k for k in ref.get("history", []) if k in kept]
        if not history:
            store.ref_path(name).unlink(missing_ok=True)
        elif history != ref.get("history"):
            from singer.store.canonical import canonical_json
            from singer.store.fsutil import atomic_write_text

            atomic_write_text(store.ref_path(name), canonical_json({**ref, "key": history[0], "history": history}))
    remove_tree(store.quarantine)
    store.clean_stale_staging()
    return report
