"""The store's write lock: one writer (ingest or recompute) at a time."""

from __future__ import annotations

import fcntl
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from loopgap.errors import StoreError
from loopgap.store.layout import LOCK_FILE


@contextmanager
def store_lock(root: Path) -> Iterator[None]:
    """Hold ``<root>/.lock`` exclusively (``flock``; released when the process dies, so a crash never leaves
    a stale lock).

    Raises:
        StoreError: Another process holds it.
    """
    root.mkdir(parents=True, exist_ok=True)
    with open(root / LOCK_FILE, "a+b") as fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise StoreError(root, "another loopgap process is writing this store (lock held)") from None
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
