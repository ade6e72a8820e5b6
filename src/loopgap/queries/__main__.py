"""``python -m loopgap.queries docs/queries.md``: rewrite the generated list of named queries in that file."""

from __future__ import annotations

import sys
from pathlib import Path

from loopgap.queries.named import catalog_markdown, splice_markdown


def main(argv: list[str]) -> int:
    """Rewrite the section between the markers of the one file named in ``argv``; returns the exit status."""
    if len(argv) != 1:
        print("usage: python -m loopgap.queries docs/queries.md", file=sys.stderr)
        return 2
    path = Path(argv[0])
    try:
        text = splice_markdown(path.read_text(encoding="utf-8"), catalog_markdown())
    except (OSError, ValueError) as exc:
        print(f"{path}: {exc}", file=sys.stderr)
        return 1
    path.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
