"""Finding input files under the paths a command is given: the one walk of ``loopgap ingest`` and
``loopgap validate``.

A directory that cannot be listed is reported, as ``du`` and ``rsync`` do, rather than skipped silently; an
entry that is not a regular file (a named pipe, a device) is refused by name rather than opened, since reading
it would block or never end; an entry that vanishes while the walk runs was never there.
"""

from __future__ import annotations

import os
import stat
from dataclasses import dataclass
from pathlib import Path

#: What ``stat`` calls each kind of file that is not a regular file, for the line that refuses it.
_NOT_REGULAR = ((stat.S_ISFIFO, "a named pipe"), (stat.S_ISCHR, "a character device"),
                (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))

#: The problem of a named path that does not exist.
NO_SUCH_PATH = "no such file or directory"


def not_regular(mode: int) -> str:
    """The refusal of a file of this ``st_mode`` that is not a regular file."""
    kind = next((name for test, name in _NOT_REGULAR if test(mode)), "not a file")
    return f"not a regular file ({kind})"


@dataclass(frozen=True)
class Walk:
    """The input files under the paths, and what could not be walked.

    Attributes:
        files: Regular files with a wanted suffix (resolved, sorted, each once).
        empty: Named directories holding none (and no directory that could not be listed).
        refused: ``(path, problem)`` for a named path that does not exist or is not a regular file or
            directory, and for an entry with a wanted suffix that is not a regular file.
        unreadable: One line per directory that could not be listed: its files were not seen.
    """

    files: list[Path]
    empty: list[str]
    refused: list[tuple[Path, str]]
    unreadable: list[str]


def walk(paths: list[str | Path], suffixes: tuple[str, ...], *, done: str) -> Walk:
    """Files under the paths whose names end in one of ``suffixes`` (searched recursively; hidden files and
    symbolic links to directories are not followed).

    Args:
        paths: Files or directories. A named file is taken whatever its suffix.
        suffixes: Name endings searched for in directories, such as ``(".mcap",)``.
        done: What the command does to a file (``"ingested"``), for the line of an unreadable directory:
            "its files were not ingested".
    """
    files: dict[str, Path] = {}
    empty: list[str] = []
    refused: list[tuple[Path, str]] = []
    unreadable: list[str] = []

    def cannot_list(exc: OSError) -> None:
        if not isinstance(exc, FileNotFoundError):
            unreadable.append(f"{exc.filename}: cannot read directory ({exc.strerror}); its files were not {done}")

    for raw in paths:
        p = Path(raw)
        try:
            mode = p.stat().st_mode
        except FileNotFoundError:
            refused.append((p, NO_SUCH_PATH))
            continue
        except OSError as exc:
            refused.append((p, f"cannot access ({exc.strerror})"))
            continue
        if stat.S_ISREG(mode):
            files[str(p.resolve())] = p.resolve()
            continue
        if not stat.S_ISDIR(mode):
            refused.append((p, not_regular(mode)))
            continue
        found, seen_unreadable = 0, len(unreadable)
        for top, _, names in os.walk(p, onerror=cannot_list):
            for name in names:
                if name.startswith(".") or not name.endswith(suffixes):
                    continue
                q = Path(top, name)
                try:
                    mode = q.stat().st_mode
                except FileNotFoundError:
                    continue
                except OSError as exc:
                    refused.append((q, f"cannot access ({exc.strerror})"))
                    continue
                found += 1
                if stat.S_ISREG(mode):
                    files[str(q.resolve())] = q.resolve()
                else:
                    refused.append((q, not_regular(mode)))
        if not found and len(unreadable) == seen_unreadable:
            empty.append(str(p))
    return Walk([files[k] for k in sorted(files)], empty, refused, unreadable)
