"""The store's write lock: one writer (ingest or recompute) at a time."""

from __future__ import annotations

import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from loopgap.errors import StoreError
from loopgap.store.layout import LOCK_FILE

_READ_ONLY = "cannot write here ({}); ingest and recompute need write access to the store"


@contextmanager
def store_lock(root: Path) -> Iterator[None]:
    """Hold ``<root>/.lock`` exclusively (``flock``; released when the process dies, so a crash never leaves
    a stale lock).

    Raises:
        StoreError: Another process holds it, or the store cannot be written (not a directory, read-only).
    """
    if root.exists() and not root.is_dir():
        raise StoreError(root, "not a directory (--store names a file)")
    try:
        root.mkdir(parents=True, exist_ok=True)
        fh = open(root / LOCK_FILE, "a+b")  # noqa: SIM115 - closed below, after the lock is released
    except OSError as exc:
        raise StoreError(root, _READ_ONLY.format(exc.strerror or exc)) from None
    if not os.access(root, os.W_OK):  # the lock file may be writable in a directory that is not
        fh.close()
        raise StoreError(root, _READ_ONLY.format("Permission denied"))
    with fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise StoreError(root, "another loopgap process is writing this store (lock held)") from None
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
