"""Progress reporting: a tqdm bar on a terminal, occasional log lines otherwise.

Logs go to stderr either way, so `singer run --json` keeps stdout clean.
"""

from __future__ import annotations

import logging
import sys
import time
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")

LOG_EVERY_S = 30.0


def progress(iterable: Iterable[T], total: int | None = None, desc: str | None = None, log: logging.Logger | None = None) -> Iterator[T]:
    if total is None:
        try:
            total = len(iterable)  # type: ignore[arg-type]
        except TypeError:
            total = None
    if sys.stderr.isatty():
        from tqdm import tqdm

        yield from tqdm(iterable, total=total, desc=desc, file=sys.stderr, leave=False, dynamic_ncols=True)
        return
    logger = log or logging.getLogger("singer.progress")
    label = desc or "progress"
    start = last = time.monotonic()
    count = 0
    # Without a terminal: a line at each tenth of the way and at most every LOG_EVERY_S seconds.
    step = max(1, (total or 0) // 10) if total else None
    for item in iterable:
        yield item
        count += 1
        now = time.monotonic()
        if (step and count % step == 0 and now - last >= 1.0) or now - last >= LOG_EVERY_S:
            last = now
            of = f"/{total}" if total else ""
            logger.info("%s: %d%s (%.1fs)", label, count, of, now - start)
