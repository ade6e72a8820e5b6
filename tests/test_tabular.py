"""The one table renderer: one spec, the same cells in Markdown, CSV, JSON, HTML and the terminal."""

from __future__ import annotations

import decimal
import io
import json
import math

import numpy as np
import pytest
from rich.console import Console

from loopgap.tabular import (
    MAX_PIPED_WIDTH,
    TABLE_CSS,
    Column,
    TableSpec,
    fit_width,
    number,
    plain,
    to_csv,
    to_html,
    to_html_page,
    to_json,
    to_markdown,
    to_rich,
)


def _spec(**kw: object) -> TableSpec:
    rows = (
        {"name": "alpha", "r": 0.5, "lo": 0.25, "hi": 0.75},
        {"name": "beta|x", "r": 0.875, "lo": math.nan, "hi": 0.9},
        {"name": "[bold]gamma", "r": 0.125, "lo": 0.0, "hi": 0.5},
    )
    cols = (
        Column("Name", ("name",), align="left"),
        Column("r", ("r",), lambda v: f"{v:.3f}", highlight=True),
        Column("CI", ("lo", "hi"), lambda a, b: "–" if math.isnan(a) else f"[{a:.2f}, {b:.2f}]"),
    )
    return TableSpec(name=str(kw.get("name", "t")), title=str(kw.get("title", "A title")),
                     caption=str(kw.get("caption", "A caption.")), columns=cols, rows=rows)


def test_marks_best_and_worst_of_highlighted_columns_only() -> None:
    t = _spec()
    assert t.marks == {(1, 1): "best", (2, 1): "worst"}


def test_marks_rank_numpy_scalars_and_skip_nan() -> None:
    rows = ({"v": np.int64(3)}, {"v": np.float64(math.nan)}, {"v": np.int64(1)}, {"v": None})
    t = TableSpec(name="n", title="", caption="", columns=(Column("v", ("v",), str, highlight=True),), rows=rows)
    assert t.marks == {(0, 0): "best", (2, 0): "worst"}


def test_markdown() -> None:
    assert to_markdown(_spec()) == "\n".join([
        "### A title", "",
        "| Name | r | CI |",
        "|:---|---:|---:|",
        "| alpha | 0.500 | [0.25, 0.75] |",
        "| beta\\|x | **0.875** | – |",
        "| [bold]gamma | _0.125_ | [0.00, 0.50] |",
        "", "A caption.", "",
    ])


def test_markdown_without_title_or_caption() -> None:
    md = to_markdown(_spec(title="", caption=""))
    assert md.startswith("| Name |") and md.endswith("[0.00, 0.50] |\n")


def test_csv_and_json_hold_the_machine_rows() -> None:
    t = _spec()
    assert to_csv(t).splitlines() == ["name,r,lo,hi", "alpha,0.5,0.25,0.75", "beta|x,0.875,,0.9",
                                      "[bold]gamma,0.125,0.0,0.5"]
    doc = json.loads(to_json(t))
    assert doc["rows"][1] == {"name": "beta|x", "r": 0.875, "lo": None, "hi": 0.9}
    assert doc["columns"][2] == {"label": "CI", "keys": ["lo", "hi"]}
    assert (doc["name"], doc["title"], doc["caption"]) == ("t", "A title", "A caption.")


def test_csv_of_an_empty_table_has_its_header() -> None:
    t = TableSpec(name="e", title="", caption="", columns=(Column("a", ("x",)), Column("b", ("y", "x"))), rows=())
    assert to_csv(t) == "x,y\n"


def test_html_escapes_and_classes() -> None:
    frag = to_html(_spec(), caption=True)
    assert frag.startswith('<table id="t"><caption>A title</caption><thead><tr><th class="left">Name</th>')
    assert '<td class="right best">0.875</td>' in frag and '<td class="right worst">0.125</td>' in frag
    assert '<td class="left">[bold]gamma</td>' in frag
    assert frag.endswith('</table><p class="caption">A caption.</p>')
    assert "<caption>" not in to_html(_spec(), caption=False)
    assert '<p class="caption">' not in to_html(_spec(caption=""))
    page = to_html_page(_spec())
    assert TABLE_CSS in page and frag in page


def test_rich_cells_are_text_not_markup() -> None:
    console = Console(width=120, record=True)
    console.print(to_rich(_spec()))
    text = console.export_text()
    assert "[bold]gamma" in text and "[0.25, 0.75]" in text
    assert "A title" in text and "A caption." in text


def test_rich_never_cuts_no_wrap_columns() -> None:
    names = [f"prior-s3-{i:03d}-with-a-long-suffix" for i in range(3)]
    cols = (Column("model", ("m",), align="left", no_wrap=True),
            *(Column(f"a long header {k}", (f"v{k}",)) for k in range(6)))
    rows = tuple({"m": n, **{f"v{k}": str(k) for k in range(6)}} for n in names)
    console = Console(width=80, record=True)
    console.print(to_rich(TableSpec(name="w", title="", caption="", columns=cols, rows=rows)))
    text = console.export_text()
    assert all(n in text for n in names)


def test_html_keeps_hyphenated_words_whole() -> None:
    cols = (Column("Metric", ("m",), align="left"), Column("|r| DS, 0-20m", ("v",)))
    rows = ({"m": "NDS without AOE (NDS-noAOE)", "v": "-0.5"},)
    t = TableSpec(name="h", title="", caption="", columns=cols, rows=rows)
    frag = to_html(t)
    assert '<th class="right">|r| DS, <span class="nobr">0-20m</span></th>' in frag
    assert '<td class="left">NDS without AOE <span class="nobr">(NDS-noAOE)</span></td>' in frag
    assert '<td class="right">-0.5</td>' in frag
    assert ".nobr { white-space: nowrap; }" in TABLE_CSS


def test_fit_width_widens_a_piped_console_to_the_table() -> None:
    # Regression: piped, rich lays out for 80 columns and cut every cell of a wide query result to "cente…".
    cols = tuple(Column(f"column_{k}", (f"c{k}",)) for k in range(9))
    rows = ({f"c{k}": f"centerpoint@36h-{k}" for k in range(9)},)
    view = to_rich(TableSpec(name="w", title="", caption="", columns=cols, rows=rows))
    console = Console(file=io.StringIO(), width=80)
    fit_width(console, view)
    assert console.width > 80
    console.print(view)
    text = console.file.getvalue()  # type: ignore[attr-defined]
    assert "…" not in text and all(f"centerpoint@36h-{k}" in text and f"column_{k}" in text for k in range(9))


def test_fit_width_leaves_a_terminal_and_a_narrow_table_alone() -> None:
    view = to_rich(_spec())
    terminal = Console(file=io.StringIO(), width=60, force_terminal=True)
    fit_width(terminal, view)
    assert terminal.width == 60
    piped = Console(file=io.StringIO(), width=80)
    fit_width(piped, view)
    assert piped.width == 80



def _long_caption_spec() -> TableSpec:
    return _spec(title="A title [bold]kept", caption="A caption that is long enough to wrap past the table's width "
                 "at least once or twice, with [brackets] in it.")


def test_piped_table_lines_have_no_trailing_whitespace() -> None:
    # Regression: rich pads a left-justified title and every caption line to the table's width (and keeps the
    # space where it wraps one), so piped tables ended their lines in runs of blanks.
    console = Console(file=io.StringIO(), width=80)
    view = to_rich(_long_caption_spec())
    fit_width(console, view)
    console.print(view)
    lines = console.file.getvalue().splitlines()  # type: ignore[attr-defined]
    assert lines and all(line == line.rstrip() for line in lines), [line for line in lines if line != line.rstrip()]
    assert lines[0] == "A title [bold]kept", "the title is text, not markup"
    assert "[brackets]" in "\n".join(lines), "so is the caption"
    assert sum(line.startswith("│") for line in lines) == 3, "every row is still there"


def test_piped_stripping_keeps_every_visible_character() -> None:
    piped = Console(file=io.StringIO(), width=60)
    piped.print(to_rich(_long_caption_spec()))
    terminal = Console(file=io.StringIO(), width=60, record=True, force_terminal=True)
    terminal.print(to_rich(_long_caption_spec()))
    padded = terminal.export_text().splitlines()
    assert padded != [line.rstrip() for line in padded], "a terminal gets rich's padded lines"
    assert piped.file.getvalue().splitlines() == [line.rstrip() for line in padded]  # type: ignore[attr-defined]


def test_terminal_table_is_rendered_as_rich_renders_it() -> None:
    # A terminal gets rich's own output (styled title and caption, padding included): only pipes are stripped.
    from rich.table import Table
    from rich.text import Text

    spec = _long_caption_spec()
    reference = Table(title=Text(spec.title, style="table.title"), caption=Text(spec.caption, style="table.caption"),
                      title_justify="left", caption_justify="left")
    for c in spec.columns:
        reference.add_column(c.label, justify=c.align)
    for i, row in enumerate(spec.cells()):
        style = {"best": "bold green", "worst": "bold red"}
        reference.add_row(*(Text(text, style=style.get(spec.mark(i, j) or "", "")) for j, text in enumerate(row)))
    out = []
    for view in (to_rich(spec), reference):
        console = Console(file=io.StringIO(), width=60, force_terminal=True, color_system="standard")
        console.print(view)
        out.append(console.file.getvalue())  # type: ignore[attr-defined]
    assert out[0] == out[1]
    assert "\x1b[3mA title [bold]kept" in out[0]


# --- issue 13: rounded numbers in rendered tables, exact ones in CSV and JSON; nothing cut when piped ----------


@pytest.mark.parametrize(("value", "text"), [
    (0.000123, "0.000123"), (0.717912345, "0.7179"), (0.7179, "0.7179"), (96.7, "96.7"), (96.75, "96.75"),
    (85.30305861557896, "85.3"), (123.456, "123.5"), (1234567.0, "1234567"), (1234567.891, "1234568"),
    (2.0, "2"), (0.5, "0.5"), (9.99996, "10"), (-0.7179123, "-0.7179"), (0.0, "0"), (-0.0, "0"),
    (0.0000123, "1.23e-05"), (-0.0000123, "-1.23e-05"), (2.5e15, "2.5e+15"),
    (math.nan, "NaN"), (math.inf, "inf"), (-math.inf, "-inf"),
    (np.float32(0.1), "0.1"), (np.float64(0.717912345), "0.7179"), (decimal.Decimal("0.717912345"), "0.7179"),
    (decimal.Decimal("NaN"), "NaN"),
])
def test_number_rounds_to_four_significant_digits_keeping_the_integer_part(value: object, text: str) -> None:
    assert number(value) == text  # type: ignore[arg-type]
    assert plain(value) == text


@pytest.mark.parametrize(("value", "text"), [
    (None, ""), (3, "3"), (12345678901234567890, "12345678901234567890"), (np.int64(-5), "-5"), (True, "True"),
    ("0.717912345", "0.717912345"), ("metric", "metric"),
])
def test_plain_keeps_integers_and_text_exact(value: object, text: str) -> None:
    assert plain(value) == text


def test_rendered_tables_round_and_machine_formats_stay_exact() -> None:
    rows = ({"m": "NDS", "v": 0.717912345, "ds": 96.7, "n": 1234567.0, "x": None},)
    spec = TableSpec(name="t", title="", caption="", rows=rows,
                     columns=tuple(Column(k, (k,)) for k in ("m", "v", "ds", "n", "x")))
    assert spec.cells() == [["NDS", "0.7179", "96.7", "1234567", ""]]
    assert "| NDS | 0.7179 | 96.7 | 1234567 |  |" in to_markdown(spec)
    assert '<td class="right">0.7179</td>' in to_html(spec)
    assert "0.717912345" in to_csv(spec) and "1234567.0" in to_csv(spec)
    assert json.loads(to_json(spec))["rows"][0]["v"] == 0.717912345
    console = Console(file=io.StringIO(), width=80)
    console.print(to_rich(spec))
    out = console.file.getvalue()  # type: ignore[attr-defined]
    assert "0.7179 " in out and "0.717912345" not in out


def test_piped_cell_wider_than_the_widest_line_is_folded_not_cut() -> None:
    # A cell longer than fit_width's cap (a JSON blob, a long path) was cut with "…" when piped.
    long = "m" * (MAX_PIPED_WIDTH + 500)
    spec = TableSpec(name="t", title="", caption="", columns=(Column("blob", ("metric",), align="left"),),
                     rows=({"metric": long},))
    view = to_rich(spec)
    console = Console(file=io.StringIO(), width=80)
    fit_width(console, view)
    console.print(view)
    out = console.file.getvalue()  # type: ignore[attr-defined]
    assert "…" not in out
    assert out.count("m") == len(long), "every character is there, over two lines"
    terminal = Console(file=io.StringIO(), width=60, force_terminal=True)
    terminal.print(to_rich(spec))
    assert "…" in terminal.file.getvalue(), "a terminal keeps rich's own overflow"  # type: ignore[attr-defined]
