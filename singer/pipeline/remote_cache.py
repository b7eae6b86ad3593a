"""The remote cache during `singer run` / `singer study`: read-through and write-through.

`store.remote` names the remote (singer.store.remote); `store.fetch` (default true) lets a
stage whose key has a complete remote record be downloaded instead of computed; `store.push:
on_success` pushes every stage that ran (blobs first, record last). A remote that cannot be
reached is bad input (exit 2, before any stage runs) when pushing needs it; for read-through
only it is a warning and the run computes locally. A remote that dies mid-run is the same: the
run goes on locally, says so once, and never leaves a partial push (a record is written only
after every blob it names).
"""

from __future__ import annotations

from singer.pipeline.errors import PipelineError

PUSH_MODES = ("off", "on_success")


class RemoteCache:
    def __init__(self, remote, *, fetch: bool = True, push: str = "off", err=None):
        if push not in PUSH_MODES:
            raise PipelineError(f"config: store.push = {push!r}: expected one of {', '.join(PUSH_MODES)}")
        self.remote, self.fetch_enabled, self.push_mode = remote, bool(fetch), push
        self.err = err or (lambda line: None)
        self.alive = True
        self._checked = False

    @classmethod
    def for_project(cls, project, err=None) -> "RemoteCache | None":
        from singer.store.remote import RemoteError, from_config

        cfg = project.config.get("store") or {}
        try:
            remote = from_config(cfg)
        except RemoteError as error:
            raise PipelineError(str(error)) from None
        if remote is None:
            return None
        push = cfg.get("push") or "off"
        return cls(remote, fetch=cfg.get("fetch", True) is not False, push="off" if push is False else str(push), err=err)

    def start(self) -> None:
        """Before any stage runs: a remote that pushing needs must answer (else exit 2)."""
        from singer.store.remote import RemoteError

        if self.push_mode == "off":
            return
        try:
            self.remote.check()
        except RemoteError as error:
            raise PipelineError(f"{error} (store.push = {self.push_mode} needs it; store.push=off computes locally)") from None
        self._checked = True

    def _lost(self, error) -> None:
        if self.alive:
            self.err(f"singer: {error}; going on without the remote (nothing partial was pushed)")
        self.alive = False

    def fetch(self, store, key: str) -> dict | None:
        """The record for `key` brought from the remote, or None (then the stage is computed)."""
        if not (self.fetch_enabled and self.alive):
            return None
        from singer.store.remote import RemoteError
        from singer.store.sync import Transfer, fetch_record

        report = Transfer()
        try:
            record = fetch_record(store, self.remote, key, report)
        except RemoteError as error:
            self._lost(error)
            return None
        for line in report.problems:
            self.err(f"singer: {line}")
        return record

    def push(self, store, stage_name: str, key: str) -> None:
        if self.push_mode != "on_success" or not self.alive:
            return
        from singer.store.remote import RemoteError
        from singer.store.sync import Transfer, push_record

        report = Transfer()
        try:
            push_record(store, self.remote, key, report, stage=stage_name)
        except RemoteError as error:
            self._lost(error)
            return
        for line in report.problems:
            self.err(f"singer: {line}")

    def servable(self, key: str) -> dict | None:
        """The remote's record for `key` when every blob it needs is there (for `singer status`;
        downloads nothing)."""
        if not (self.fetch_enabled and self.alive):
            return None
        from singer.store.remote import RemoteError
        from singer.store.sync import servable

        try:
            return servable(self.remote, key)[0]
        except RemoteError as error:
            self._lost(error)
            return None
