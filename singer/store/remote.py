"""A remote copy of the store in an S3 bucket (AWS, or any S3-compatible server: SeaweedFS,
MinIO, Ceph), shared by every machine that points `store.remote` at it.

Layout under `s3://BUCKET/PREFIX/`, the local store's own::

    objects/sha256/ab/cdef...   blobs by the sha256 of their bytes (outputs, logs, sub-step files)
    actions/<key>.json          run records, written once (create-only put)
    substeps/<key>.json         sub-step records, written once
    refs/<stage>.json           {"key", "history"}: the newest keys pushed per stage (what gc keeps)
    quarantine/sha256/<digest>  objects whose bytes did not match their name

The rules that keep a shared cache honest (the failures DVC, Bazel and Nix users reported):
blobs go first, and a record only after every blob it names is on the remote, written once
(`If-None-Match: *`), so an interrupted push leaves at most blobs that nothing names; a record
whose blobs are missing is never served; every download is re-hashed before it enters the
local store, and bytes that do not match their name are quarantined, never used. Uploads are
idempotent (a blob already there is not sent again), so two machines pushing the same stage at
once both succeed and one record wins.

Credentials come the usual way (environment variables, a profile, an instance role): nothing
here stores or prints them. boto3 is imported only when a remote is first used.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Iterator

from singer.store.canonical import canonical_json

_BUCKET = re.compile(r"^[a-z0-9][a-z0-9.\-]{1,61}[a-z0-9]$")


class RemoteError(Exception):
    """The remote is misconfigured or cannot be reached (bad input to a command that needs it)."""

    exit_code = 2


class CorruptRemoteObject(Exception):
    """A downloaded blob whose bytes do not hash to its name."""


def parse_url(url: str) -> tuple[str, str]:
    """(bucket, prefix) of `s3://BUCKET/PREFIX` (the prefix may be empty)."""
    if not isinstance(url, str) or not url.startswith("s3://"):
        raise RemoteError(f"store.remote = {url!r}: expected s3://BUCKET/PREFIX")
    bucket, _, prefix = url[len("s3://"):].partition("/")
    if "@" in bucket or ":" in bucket:
        raise RemoteError("store.remote: credentials or a port do not belong in the URL (use the environment or "
                          "a profile for credentials, store.endpoint for the server)")
    if not _BUCKET.match(bucket):
        raise RemoteError(f"store.remote = {url!r}: {bucket!r} is not a bucket name (3-63 characters: a-z, 0-9, . and -)")
    return bucket, prefix.strip("/")


class Remote:
    """One S3 location (`s3://bucket/prefix`), through boto3."""

    def __init__(self, url: str, endpoint: str | None = None, profile: str | None = None,
                 region: str | None = None, timeout_s: float = 5.0):
        self.url = url.rstrip("/")
        self.bucket, self.prefix = parse_url(url)
        self.endpoint = endpoint or os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
        self.profile, self.region, self.timeout_s = profile, region, float(timeout_s)
        self._client = None

    def __repr__(self) -> str:
        return f"Remote({self.describe()})"

    def describe(self) -> str:
        """The bucket and the server, for messages (never credentials)."""
        return self.url + (f" at {self.endpoint}" if self.endpoint else "")

    # ---- the client --------------------------------------------------------------------
    @property
    def client(self):
        if self._client is None:
            import boto3
            from botocore.config import Config

            session = boto3.session.Session(profile_name=self.profile) if self.profile else boto3.session.Session()
            self._client = session.client(
                "s3", endpoint_url=self.endpoint, region_name=self.region or session.region_name or "us-east-1",
                config=Config(connect_timeout=self.timeout_s, read_timeout=max(30.0, self.timeout_s),
                              retries={"max_attempts": 3, "mode": "standard"},
                              s3={"addressing_style": "path"} if self.endpoint else None))
        return self._client

    def _key(self, *parts: str) -> str:
        return "/".join(p for p in (self.prefix, *parts) if p)

    def object_key(self, digest: str) -> str:
        return self._key("objects", "sha256", digest[:2], digest[2:])

    def record_key(self, key: str) -> str:
        return self._key("actions", f"{key}.json")

    def substep_key(self, key: str) -> str:
        return self._key("substeps", f"{key}.json")

    def ref_key(self, name: str) -> str:
        return self._key("refs", f"{name}.json")

    def _fail(self, what: str, error: BaseException) -> RemoteError:
        text = str(error).splitlines()[0] if str(error) else type(error).__name__
        return RemoteError(f"remote {self.describe()}: {what}: {text}")

    @staticmethod
    def _code(error: BaseException) -> str:
        response = getattr(error, "response", None) or {}
        return str((response.get("Error") or {}).get("Code", "")) or str(
            (response.get("ResponseMetadata") or {}).get("HTTPStatusCode", ""))

    def check(self) -> None:
        """Raise RemoteError unless the bucket answers (one request)."""
        try:
            self.client.head_bucket(Bucket=self.bucket)
        except Exception as error:  # botocore's connection, credential and client errors alike
            raise self._fail("unreachable or refused", error) from None

    # ---- blobs -------------------------------------------------------------------------
    def _exists(self, key: str) -> bool:
        try:
            self.client.head_object(Bucket=self.bucket, Key=key)
            return True
        except Exception as error:
            if self._code(error) in ("404", "NoSuchKey", "NotFound"):
                return False
            raise self._fail(f"HEAD {key}", error) from None

    def has_object(self, digest: str) -> bool:
        return self._exists(self.object_key(digest))

    def upload_object(self, digest: str, path: Path) -> bool:
        """Upload a local object unless the remote has it; True when it was sent. An S3 object
        appears whole or not at all (a multipart upload only on completion), so an interrupted
        upload leaves nothing under the blob's name."""
        if self.has_object(digest):
            return False
        from boto3.s3.transfer import TransferConfig

        try:
            self.client.upload_file(str(path), self.bucket, self.object_key(digest),
                                    Config=TransferConfig(multipart_threshold=64 * 2**20, use_threads=False))
        except Exception as error:
            raise self._fail(f"upload of object {digest[:12]}", error) from None
        return True

    def download_object(self, digest: str, dest: Path) -> Path:
        """Download a blob to `dest` and check that its bytes hash to `digest`
        (CorruptRemoteObject if not; `dest` is then left for the caller to quarantine)."""
        from boto3.s3.transfer import TransferConfig

        from singer.store.hashing import sha256_file

        try:
            self.client.download_file(self.bucket, self.object_key(digest), str(dest),
                                      Config=TransferConfig(use_threads=False))
        except Exception as error:
            raise self._fail(f"download of object {digest[:12]}", error) from None
        if sha256_file(dest) != digest:
            raise CorruptRemoteObject(digest)
        return dest

    def quarantine_object(self, digest: str) -> None:
        """Move a corrupt blob out of objects/ (kept as evidence under quarantine/)."""
        source = self.object_key(digest)
        try:
            self.client.copy_object(Bucket=self.bucket, Key=self._key("quarantine", "sha256", digest),
                                    CopySource={"Bucket": self.bucket, "Key": source})
            self.client.delete_object(Bucket=self.bucket, Key=source)
        except Exception as error:
            raise self._fail(f"quarantine of object {digest[:12]}", error) from None

    # ---- records -----------------------------------------------------------------------
    def _get_json(self, key: str) -> dict | None:
        try:
            body = self.client.get_object(Bucket=self.bucket, Key=key)["Body"].read()
        except Exception as error:
            if self._code(error) in ("404", "NoSuchKey", "NotFound"):
                return None
            raise self._fail(f"GET {key}", error) from None
        try:
            value = json.loads(body)
        except ValueError:
            return None  # not a record singer wrote: never trusted
        return value if isinstance(value, dict) else None

    def _put_once(self, key: str, value: dict) -> bool:
        """Create `key` unless it exists (If-None-Match: *); True when this call created it."""
        try:
            self.client.put_object(Bucket=self.bucket, Key=key, Body=canonical_json(value).encode(),
                                   ContentType="application/json", IfNoneMatch="*")
            return True
        except Exception as error:
            if self._code(error) in ("412", "PreconditionFailed", "409", "ConditionalRequestConflict"):
                return False
            raise self._fail(f"PUT {key}", error) from None

    def read_record(self, key: str) -> dict | None:
        return self._get_json(self.record_key(key))

    def has_record(self, key: str) -> bool:
        return self._exists(self.record_key(key))

    def put_record_once(self, key: str, record: dict) -> bool:
        return self._put_once(self.record_key(key), record)

    def read_substep(self, key: str) -> dict | None:
        return self._get_json(self.substep_key(key))

    def put_substep_once(self, key: str, record: dict) -> bool:
        return self._put_once(self.substep_key(key), record)

    def read_ref(self, name: str) -> dict | None:
        return self._get_json(self.ref_key(name))

    def update_ref(self, name: str, key: str, when: str, keep: int = 20) -> None:
        """Put `key` first in the remote ref's history (last writer wins: a ref is a pointer;
        the records it names are immutable)."""
        current = self.read_ref(name) or {}
        history = [key] + [k for k in current.get("history", []) if k != key]
        try:
            self.client.put_object(Bucket=self.bucket, Key=self.ref_key(name), ContentType="application/json",
                                   Body=canonical_json({"key": key, "updated": when, "history": history[:keep]}).encode())
        except Exception as error:
            raise self._fail(f"PUT {self.ref_key(name)}", error) from None

    # ---- listing and deleting (verify, gc) ---------------------------------------------
    def iter_keys(self, folder: str) -> Iterator[tuple[str, int, float]]:
        """(key below the prefix, size, last-modified epoch s) of every object under `folder`."""
        start = self._key(folder) + "/"
        try:
            for page in self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=start):
                for item in page.get("Contents", []):
                    yield item["Key"][len(self._key("")) + (1 if self.prefix else 0):], int(item["Size"]), \
                        item["LastModified"].timestamp()
        except Exception as error:
            raise self._fail(f"listing {start}", error) from None

    def delete(self, relative_keys: list[str]) -> None:
        for i in range(0, len(relative_keys), 1000):
            chunk = [{"Key": self._key(k)} for k in relative_keys[i:i + 1000]]
            try:
                self.client.delete_objects(Bucket=self.bucket, Delete={"Objects": chunk, "Quiet": True})
            except Exception as error:
                raise self._fail("delete", error) from None


def from_config(store_cfg: dict | None) -> Remote | None:
    """The remote named by the config's `store` section, or None when `store.remote` is unset."""
    cfg = dict(store_cfg or {})
    url = cfg.get("remote")
    if not url:
        return None
    return Remote(str(url), endpoint=cfg.get("endpoint") or None, profile=cfg.get("profile") or None,
                  region=cfg.get("region") or None, timeout_s=float(cfg.get("timeout_s") or 5.0))
