"""The content-addressed store: objects by sha256, run records, refs, sub-steps, locks.

Knows nothing about pipelines; `singer.pipeline` builds on it.
"""

from singer.store.canonical import canonical_json, sha256_bytes, sha256_json
from singer.store.hashing import StatCache, sha256_file
from singer.store.lock import FileLock
from singer.store.store import Store, is_hash

__all__ = [
    "FileLock",
    "StatCache",
    "Store",
    "canonical_json",
    "is_hash",
    "sha256_bytes",
    "sha256_file",
    "sha256_json",
]
