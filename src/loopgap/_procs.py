"""Worker processes that do not outlive the command that started them.

A ``kill -9`` of ``loopgap ingest`` or ``loopgap recompute`` left its pool running for good: the workers are
children of the forkserver, not of the command, and each holds the write end of its own task queue and of the
forkserver's "alive" pipe, so none of them ever sees the command go. They also kept the command's stderr open,
so a caller waiting on that pipe hung. Each worker therefore watches the command's pid itself and exits with
it; the forkserver and the resource tracker then see their pipes close and exit too.
"""

from __future__ import annotations

import os
import select
import threading
import time

#: How often a worker looks for its command where the kernel cannot tell it (no pidfd), in s.
_POLL_S = 0.25


def die_with(pid: int) -> None:
    """Pool initializer: exit this process as soon as process ``pid`` (the command) has ended.

    Args:
        pid: The command's pid, taken in the command (``os.getpid()``) when the pool is made.
    """
    try:
        fd: int | None = os.pidfd_open(pid)  # readable once the process has ended (Linux >= 5.3)
    except (AttributeError, OSError):
        fd = None

    def watch() -> None:
        if fd is not None:
            select.select([fd], [], [])
        else:
            while True:
                try:
                    os.kill(pid, 0)
                except (ProcessLookupError, PermissionError):
                    break  # gone, or the pid now belongs to another user's process: the command has ended
                time.sleep(_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="loopgap-die-with-command", daemon=True).start()
