"""One table renderer: a table's spec, rendered to Markdown, CSV, JSON, HTML and a rich Table.

The report's tables, the terminal's (the demo's per-model metrics, the simulator's summary, ``loopgap query``)
and the standalone table files are all a :class:`TableSpec` and go through the functions here, so a table
reads the same wherever it is shown and one stylesheet (:data:`TABLE_CSS`) styles every HTML table.

A spec holds machine rows (raw values under fixed keys: what CSV and JSON get) and a column list saying how
each column is displayed (what Markdown, HTML and the terminal get): label, the row keys a cell reads, the
function that formats them, alignment. Columns flagged ``highlight`` mark their best value (largest) and their
worst (smallest): green and red in HTML and the terminal, **bold** and _italic_ in Markdown.

This module sits at the bottom of the layers (beside ``config`` and ``errors``) rather than in ``report/``:
``sim`` and ``queries`` render tables too, and importing ``loopgap.report`` would pull in matplotlib and the
correlation study, which they have no use for.

Numbers in rendered tables (Markdown, HTML, the terminal) are rounded by :func:`number` unless a column brings
its own formatter: four significant digits, never fewer digits than the integer part has, trailing zeros
dropped (``0.000123``, ``0.7179``, ``96.7``, ``1234567``), scientific notation only below 1e-4 or from 1e15
(``1.23e-05``), ``NaN``/``inf`` spelled out, None an empty cell, integers exact. CSV and JSON carry the raw
values, unrounded.
"""

from __future__ import annotations

import csv
import decimal
import html
import io
import math
import numbers
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Final, Literal

import orjson
from rich.console import Console, ConsoleOptions, RenderableType, RenderResult
from rich.measure import Measurement
from rich.segment import Segment
from rich.table import Table
from rich.text import Text

__all__ = [
    "SIGNIFICANT_DIGITS", "TABLE_CSS", "Align", "Column", "Mark", "RichTable", "TableSpec", "fit_width", "number",
    "plain", "to_csv", "to_html", "to_html_page", "to_json", "to_markdown", "to_rich",
]

Align = Literal["left", "right"]
Mark = Literal["best", "worst"]


#: Significant digits of a rounded number (:func:`number`): 0.7179, 96.7 (96.70), 12.35.
SIGNIFICANT_DIGITS: Final = 4
#: Magnitudes from which :func:`number` writes scientific notation (a fixed notation would be all zeros, or
#: a run of digits nobody reads).
_SCI_BELOW, _SCI_FROM = 1e-4, 1e15


def number(value: numbers.Real | decimal.Decimal) -> str:
    """A non-integer number as table text: :data:`SIGNIFICANT_DIGITS` significant digits, but the whole
    integer part always (1234567.0 is ``1234567``, not ``1.235e+06``), trailing zeros and point dropped.

    ``0.000123`` stays ``0.000123``, ``0.717912345`` is ``0.7179``, ``96.7`` is ``96.7``, ``1234567.0`` is
    ``1234567``, ``2.0`` is ``2``; below 1e-4 and from 1e15 the notation is scientific (``1.23e-05``,
    ``1.235e+15``); NaN is ``NaN`` and infinities ``inf`` and ``-inf``.
    """
    v = float(value)
    if math.isnan(v):
        return "NaN"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    if v == 0:
        return "0"
    magnitude = abs(v)
    if magnitude < _SCI_BELOW or magnitude >= _SCI_FROM:
        return f"{v:.{SIGNIFICANT_DIGITS}g}"
    decimals = max(0, SIGNIFICANT_DIGITS - 1 - math.floor(math.log10(magnitude)))
    text = f"{v:.{decimals}f}"
    if "." in text:
        text = text.rstrip("0").rstrip(".")
    return "0" if text in ("0", "-0") else text


def plain(value: Any) -> str:
    """A cell as text: floats and decimals rounded by :func:`number`, an empty cell for None, anything else
    (integers, booleans, strings, dates) as ``str(value)``."""
    if value is None:
        return ""
    if isinstance(value, bool | numbers.Integral):
        return str(value)
    if isinstance(value, numbers.Real | decimal.Decimal):
        return number(value)
    return str(value)


@dataclass(frozen=True)
class Column:
    """How one displayed column is made from a row.

    Attributes:
        label: Header text.
        keys: Row keys the cell reads (two for a CI: low, high).
        fmt: Formats the values of ``keys`` into the cell text.
        highlight: Mark the largest value of ``keys[0]`` best and the smallest worst.
        align: ``"left"`` or ``"right"``.
        no_wrap: In the terminal, never fold or cut the cells: the column is as wide as its longest cell
            (names that differ only at their end, such as sampled profiles ``prior-s3-000``). Other
            renderings never cut a cell.
    """

    label: str
    keys: tuple[str, ...]
    fmt: Callable[..., str] = plain
    highlight: bool = False
    align: Align = "right"
    no_wrap: bool = False


def _finite(v: Any) -> bool:
    """A number that can be ranked (numpy scalars included; booleans and NaN not)."""
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class TableSpec:
    """A table: what it holds and how it is displayed, independent of the output format.

    Attributes:
        name: File stem (``table1`` gives ``table1.md``, ``.csv``, ``.json``, ``.html``) and HTML id.
        title: Heading ("" for none).
        caption: One or two sentences under the table ("" for none).
        columns: Display columns.
        rows: Machine rows; every row has the same keys.
        marks: ``(row, column) -> "best" | "worst"`` of the highlighted columns (derived from the rows).
    """

    name: str
    title: str
    caption: str
    columns: tuple[Column, ...]
    rows: tuple[Mapping[str, Any], ...]
    marks: dict[tuple[int, int], Mark] = field(default_factory=dict, init=False, compare=False)

    def __post_init__(self) -> None:
        for j, col in enumerate(self.columns):
            if not col.highlight:
                continue
            vals = [(i, r[col.keys[0]]) for i, r in enumerate(self.rows) if _finite(r[col.keys[0]])]
            if len(vals) < 2:
                continue
            best = max(v for _, v in vals)
            worst = min(v for _, v in vals)
            if best == worst:
                continue
            for i, v in vals:
                if v == best:
                    self.marks[(i, j)] = "best"
                elif v == worst:
                    self.marks[(i, j)] = "worst"

    def cells(self) -> list[list[str]]:
        """The displayed text of every cell, row by row."""
        return [[c.fmt(*(row[k] for k in c.keys)) for c in self.columns] for row in self.rows]

    def mark(self, i: int, j: int) -> Mark | None:
        """``"best"``, ``"worst"`` or None for cell (row i, column j)."""
        return self.marks.get((i, j))

    def keys(self) -> list[str]:
        """The machine rows' keys (those the columns read when there are no rows)."""
        if self.rows:
            return list(self.rows[0])
        return list(dict.fromkeys(k for c in self.columns for k in c.keys))


# --- text formats -------------------------------------------------------------------------------------------


def _md_escape(text: str) -> str:
    return text.replace("|", "\\|")


def to_markdown(t: TableSpec) -> str:
    """GitHub Markdown: title as a heading, the table (best **bold**, worst _italic_), the caption."""
    head = "| " + " | ".join(_md_escape(c.label) for c in t.columns) + " |"
    rule = "|" + "|".join(":---" if c.align == "left" else "---:" for c in t.columns) + "|"
    body = []
    for i, row in enumerate(t.cells()):
        out = []
        for j, text in enumerate(row):
            mark = t.mark(i, j)
            out.append(f"**{text}**" if mark == "best" else f"_{text}_" if mark == "worst" else text)
        body.append("| " + " | ".join(_md_escape(s) for s in out) + " |")
    lines = [f"### {t.title}", ""] if t.title else []
    lines += [head, rule, *body, ""]
    if t.caption:
        lines += [t.caption, ""]
    return "\n".join(lines)


def _machine(v: Any) -> Any:
    """NaN and infinities have no CSV or JSON spelling: they become empty (null)."""
    return None if isinstance(v, float) and not math.isfinite(v) else v


def to_csv(t: TableSpec) -> str:
    """CSV of the machine rows (raw numbers, unrounded; None and NaN as an empty field)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=t.keys(), lineterminator="\n")
    writer.writeheader()
    for row in t.rows:
        writer.writerow({k: ("" if (m := _machine(v)) is None else m) for k, v in row.items()})
    return buf.getvalue()


def to_json(t: TableSpec) -> bytes:
    """JSON: ``{"name", "title", "caption", "columns": [{"label", "keys"}], "rows"}``; NaN as null, unrounded."""
    doc = {
        "name": t.name,
        "title": t.title,
        "caption": t.caption,
        "columns": [{"label": c.label, "keys": list(c.keys)} for c in t.columns],
        "rows": [{k: _machine(v) for k, v in r.items()} for r in t.rows],
    }
    return orjson.dumps(doc, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY)


# --- HTML ---------------------------------------------------------------------------------------------------

#: The one stylesheet of every HTML table: the standalone table files and the report page (which adds its own
#: page layout). Numbers use tabular figures so that digits line up down a column.
TABLE_CSS: Final[str] = """
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.92em; }
caption { text-align: left; font-weight: 600; padding-bottom: 0.3em; }
th, td { padding: 0.25em 0.7em; border-bottom: 1px solid #ddd; }
th { border-bottom: 2px solid #444; vertical-align: bottom; }
tbody tr:nth-child(even) { background: #fafafa; } tbody tr:hover { background: #f0f4f8; }
.nobr { white-space: nowrap; }
.left { text-align: left; } .right { text-align: right; font-variant-numeric: tabular-nums; }
td.right { white-space: nowrap; }
td.best { color: #1b7a1b; font-weight: 700; } td.worst { color: #c0262d; font-weight: 700; }
p.caption { color: #555; font-size: 0.85em; margin-top: 0; max-width: 60em; }
"""


def _html_text(text: str) -> str:
    """Escaped text whose hyphenated words (``NDS-noAOE``, ``0-20m``) do not break at their hyphen."""
    words = html.escape(text).split(" ")
    return " ".join(f'<span class="nobr">{w}</span>' if "-" in w[1:] else w for w in words)


def to_html(t: TableSpec, *, caption: bool = True) -> str:
    """An HTML ``<table>`` fragment (id ``t.name``) and its caption paragraph; cells carry their alignment's
    class (``left``/``right``) and best/worst cells the classes ``best``/``worst``.

    Args:
        t: The table.
        caption: Put the title in a ``<caption>`` (off where a heading already shows it).
    """
    esc = html.escape
    head = "".join(f'<th class="{c.align}">{_html_text(c.label)}</th>' for c in t.columns)
    body = []
    for i, row in enumerate(t.cells()):
        tds = []
        for j, text in enumerate(row):
            mark = t.mark(i, j)
            classes = f"{t.columns[j].align} {mark}" if mark else t.columns[j].align
            # Numbers do not wrap at all (td.right); labels wrap between words only.
            cell = esc(text) if t.columns[j].align == "right" else _html_text(text)
            tds.append(f'<td class="{classes}">{cell}</td>')
        body.append("<tr>" + "".join(tds) + "</tr>")
    return (
        f'<table id="{esc(t.name)}">'
        + (f"<caption>{esc(t.title)}</caption>" if caption and t.title else "")
        + f"<thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"
        + (f'<p class="caption">{esc(t.caption)}</p>' if t.caption else "")
    )


def to_html_page(t: TableSpec) -> str:
    """A standalone HTML document holding one table."""
    return (
        '<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
        f"<title>{html.escape(t.title or t.name)}</title><style>{TABLE_CSS}</style></head>"
        f"<body>{to_html(t)}</body></html>\n"
    )


# --- terminal -----------------------------------------------------------------------------------------------

#: Terminal styles of the marks, the HTML's colours.
RICH_STYLES: Final[dict[str, str]] = {"best": "bold green", "worst": "bold red"}


def _rstrip(line: list[Segment]) -> list[Segment]:
    """A rendered line without its trailing whitespace (whole blank segments dropped, the last one cut)."""
    out = list(line)
    while out and not out[-1].control:
        last = out[-1]
        text = last.text.rstrip()
        if text:
            out[-1] = Segment(text, last.style, last.control)
            break
        out.pop()
    return out


class RichTable(Table):
    """A rich Table that writes no trailing whitespace to a pipe or a file, and cuts no cell there.

    rich pads a left-justified title or caption line to the table's width and keeps the space where it wraps
    one, so piped output (files, ``diff``, ``grep``, doctests) carried runs of trailing blanks. A terminal gets
    the table exactly as rich renders it. Every terminal table comes from :func:`to_rich`, so this is the one
    place that knows.
    """

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        if console.is_terminal:
            yield from super().__rich_console__(console, options)
            return
        # Piped, a cell too long even for fit_width's widest line is folded onto more lines, never cut to "…".
        for column in self.columns:
            column.overflow = "fold"
        rendered = super().__rich_console__(console, options)
        segments = (part for r in rendered
                    for part in ([r] if isinstance(r, Segment) else console.render(r, options)))
        new_line = Segment.line()
        for line in Segment.split_lines(segments):
            yield from _rstrip(line)
            yield new_line


def to_rich(t: TableSpec) -> RichTable:
    """The table as a rich Table, ready for ``Console().print``: title and caption left-aligned, best cells
    green and worst red, as in the HTML; piped, its lines carry no trailing whitespace (:class:`RichTable`).

    Cells, title and caption are :class:`rich.text.Text`, never markup: a CI such as ``[0.612, 0.947]``, a
    queried string such as ``[bold]`` or a store path with brackets would otherwise be read as a markup tag
    and vanish.
    """
    cells = t.cells()
    out = RichTable(title=Text(t.title, style="table.title") if t.title else None,
                    caption=Text(t.caption, style="table.caption") if t.caption else None,
                    title_justify="left", caption_justify="left")
    for j, c in enumerate(t.columns):
        # A column that may not fold is given its longest cell's width, or rich would cut it with an ellipsis
        # on a narrow (or piped, 80-column) terminal.
        width = max((len(row[j]) for row in cells), default=0) if c.no_wrap else None
        out.add_column(c.label, justify=c.align, no_wrap=c.no_wrap, min_width=width)
    for i, row in enumerate(cells):
        out.add_row(*(Text(text, style=RICH_STYLES.get(t.mark(i, j) or "", "")) for j, text in enumerate(row)))
    return out


#: The widest line :func:`fit_width` lets a piped table have.
MAX_PIPED_WIDTH: Final[int] = 10_000


def fit_width(console: Console, *renderables: RenderableType) -> None:
    """Widen a console that writes to a pipe or a file to the natural width of what it will print.

    rich lays out for 80 columns when it is not writing to a terminal, so a wide table piped to a file, ``less``
    or ``grep`` had its cells cut to ``cente…``; a terminal keeps its own width (rich folds to fit it).
    """
    if console.is_terminal or not renderables:
        return
    options = console.options.update_width(MAX_PIPED_WIDTH)
    widest = max(Measurement.get(console, options, r).maximum for r in renderables)
    console.width = max(console.width, min(widest, MAX_PIPED_WIDTH))
