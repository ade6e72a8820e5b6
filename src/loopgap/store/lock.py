"""The store's write lock: one writer (ingest, recompute, the batch job) at a time.

The lock is an exclusive ``flock`` on ``<root>/.lock``: the kernel releases it when its holder dies, so a crash
never leaves a stale lock. The holder also writes who it is into the file (host, pid, since, command), which is
only what the error of a second writer names: the flock, not the content, is the lock. A released lock leaves
the file empty, so its bytes are the same before and after any run.
"""

from __future__ import annotations

import fcntl
import os
import shlex
import socket
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import BinaryIO

import orjson

from loopgap.errors import StoreError
from loopgap.store.layout import LOCK_FILE

__all__ = ["holder_line", "store_lock"]

_READ_ONLY = "cannot write here ({}); ingest and recompute need write access to the store"
#: The longest command recorded in the lock file (a long argument list says nothing more).
_COMMAND_CHARS = 200

#: The locks this process holds: lock file (resolved) -> (pid that took it, nesting depth). The pid keeps a
#: forked child from taking its parent's hold for its own.
_HELD: dict[str, tuple[int, int]] = {}


def _command() -> str:
    args = list(sys.argv)
    if args:
        # `python -m loopgap` runs .../loopgap/__main__.py; the console script is .../bin/loopgap.
        head = Path(args[0]).name
        args[0] = "loopgap" if head in ("__main__.py", "loopgap") else head
    text = shlex.join(args)
    return text if len(text) <= _COMMAND_CHARS else text[: _COMMAND_CHARS - 3] + "..."


def _record(fh: BinaryIO) -> None:
    """Write this process as the holder (the lock is already taken, so no other writer touches the file)."""
    since = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    fh.seek(0)
    fh.truncate()
    fh.write(orjson.dumps({"host": socket.gethostname(), "pid": os.getpid(), "since": since,
                           "command": _command()}))
    fh.flush()


def holder_line(path: Path) -> str:
    """Who holds the lock, from its file: ``pid 4242 on host 'build-1' since 2026-12-20T05:31:07Z (loopgap
    recompute)``, or ``held by another process`` when the file says nothing usable (the holder has not
    written it yet, or it is not loopgap's)."""
    try:
        info = orjson.loads(path.read_bytes())
        pid, host, since = info["pid"], info["host"], info["since"]
        command = info.get("command") or ""
    except (OSError, orjson.JSONDecodeError, TypeError, KeyError):
        return "held by another process"
    if not (isinstance(pid, int) and isinstance(host, str) and isinstance(since, str) and isinstance(command, str)):
        return "held by another process"
    return f"pid {pid} on host {host!r} since {since}" + (f" ({command})" if command else "")


def _open(root: Path) -> BinaryIO:
    if root.exists() and not root.is_dir():
        raise StoreError(root, "not a directory (--store names a file)")
    try:
        root.mkdir(parents=True, exist_ok=True)
        # Read-write without truncating: the holder's record must survive a second writer's open.
        fd = os.open(root / LOCK_FILE, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
    except OSError as exc:
        raise StoreError(root, _READ_ONLY.format(exc.strerror or exc)) from None
    fh = os.fdopen(fd, "r+b")
    if not os.access(root, os.W_OK):  # the lock file may be writable in a directory that is not
        fh.close()
        raise StoreError(root, _READ_ONLY.format("Permission denied"))
    return fh


@contextmanager
def store_lock(root: Path, *, wait: bool = False, poll_s: float = 0.2) -> Iterator[None]:
    """Hold ``<root>/.lock`` exclusively (``flock``; released when the process dies, so a crash never leaves
    a stale lock).

    Re-entrant within a process: a nested ``store_lock`` of a root this process holds yields at once (the
    batch job holds the lock across ingest, recompute and the report, which take it too).

    Args:
        root: Store root (created if missing).
        wait: When another process holds the lock, poll until it is free (Ctrl-C still interrupts) instead of
            raising.
        poll_s: Seconds between two tries while waiting.

    Raises:
        StoreError: Another process holds it (and ``wait`` is False; the message names the holder), or the
            store cannot be written (not a directory, read-only).
    """
    fh = _open(root)
    key = os.path.realpath(root / LOCK_FILE)
    pid = os.getpid()
    held = _HELD.get(key)
    if held is not None and held[0] == pid:
        # Closing this second descriptor leaves the hold alone: a flock belongs to the descriptor that took it.
        fh.close()
        _HELD[key] = (pid, held[1] + 1)
        try:
            yield
        finally:
            _HELD[key] = (pid, _HELD[key][1] - 1)
        return
    with fh:
        while True:
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if not wait:
                    raise StoreError(root, f"another loopgap process is writing this store: "
                                     f"{holder_line(root / LOCK_FILE)}; pass --wait to wait for it") from None
                time.sleep(poll_s)
        _HELD[key] = (pid, 1)
        try:
            _record(fh)
            yield
        finally:
            del _HELD[key]
            try:
                # Emptied before the release: once released, the file is the next holder's to write.
                fh.seek(0)
                fh.truncate()
                fh.flush()
            except OSError:
                pass
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
