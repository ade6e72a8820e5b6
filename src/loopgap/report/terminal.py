"""Table 1 for the terminal (rich), as ``make demo`` prints it."""

from __future__ import annotations

from rich.table import Table
from rich.text import Text

from loopgap.config import ReportConfig
from loopgap.pipeline.correlate import StudyResult
from loopgap.report.tables import ReportTable, table1

_STYLES = {"best": "bold green", "worst": "bold red"}


def rich_table(t: ReportTable) -> Table:
    """Any report table as a rich Table; best cells green, worst red (as in the HTML)."""
    out = Table(title=t.title, caption=t.caption, caption_justify="left", title_justify="left")
    for c in t.columns:
        out.add_column(c.label, justify="left" if c.align == "left" else "right")
    for i, row in enumerate(t.cells()):
        # Text objects, not markup strings: a CI such as "[0.612, 0.947]" would parse as a markup tag.
        out.add_row(*(Text(text, style=_STYLES.get(t.mark(i, j) or "", "")) for j, text in enumerate(row)))
    return out


def table1_rich(study: StudyResult, cfg: ReportConfig | None = None) -> Table:
    """Table 1 (the study's layout) as a rich Table, ready for ``Console().print``.

    Args:
        study: The study's results.
        cfg: Report configuration (which metrics and outcomes).

    Returns:
        The rich Table.
    """
    return rich_table(table1(study, cfg))
