"""Table 1 and the per-model metrics for the terminal (rich), as ``make demo`` prints them."""

from __future__ import annotations

import math
from collections.abc import Sequence

from rich.table import Table
from rich.text import Text

from loopgap.config import ReportConfig
from loopgap.pipeline.correlations import CorrelationStudy, ModelTable
from loopgap.report.formatting import fmt_num, outcome_label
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


def table1_rich(study: CorrelationStudy, cfg: ReportConfig | None = None) -> Table:
    """Table 1 (the study's layout) as a rich Table, ready for ``Console().print``.

    Args:
        study: The study's results.
        cfg: Report configuration (which metrics and outcomes).

    Returns:
        The rich Table.
    """
    return rich_table(table1(study, cfg))


#: The per-model metrics ``make demo`` prints (issue 5), then the outcomes they are correlated with.
DEMO_MODEL_METRICS = ("AP", "AOS", "NDS", "ATE", "ASE", "AOE", "AVE", "ID-AP", "ID-NDS", "ADE", "FDE")
DEMO_MODEL_OUTCOMES = ("DS", "collisions")


def model_metrics_rich(table: ModelTable, metrics: Sequence[str] = DEMO_MODEL_METRICS,
                       outcomes: Sequence[str] = DEMO_MODEL_OUTCOMES) -> Table:
    """Per model, the mean over its routes of each offline metric, beside its outcomes.

    Args:
        table: The per-model table the correlations ran on.
        metrics: Offline metric columns to show (those present).
        outcomes: Outcome columns to show (those present).

    Returns:
        The rich Table.
    """
    shown = [m for m in metrics if m in table.offline]
    shown_out = [o for o in outcomes if o in table.online]
    out = Table(title="Offline metrics per model (mean over routes)", title_justify="left",
                caption="TP errors, ADE and FDE: lower is better (m, 1 - IoU, rad, m/s, m, m). "
                        "#Col. is the total over the model's routes.", caption_justify="left")
    out.add_column("model")
    for name in shown:
        out.add_column(name, justify="right")
    for name in shown_out:
        out.add_column(outcome_label(name), justify="right")
    for i, model in enumerate(table.models):
        cells = [fmt_num(float(table.offline[m][i])) for m in shown]
        cells += [str(int(table.online[o][i])) if o == "collisions" and math.isfinite(table.online[o][i])
                  else fmt_num(float(table.online[o][i])) for o in shown_out]
        out.add_row(model, *cells)
    return out
