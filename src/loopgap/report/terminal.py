"""Table 1 and the per-model metrics for the terminal (rich), as ``make demo`` prints them."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from loopgap.config import ReportConfig
from loopgap.pipeline.correlations import CorrelationStudy, ModelTable
from loopgap.report.formatting import fmt_num, outcome_label
from loopgap.report.tables import table1
from loopgap.tabular import Column, RichTable, TableSpec, to_rich


def table1_rich(study: CorrelationStudy, cfg: ReportConfig | None = None) -> RichTable:
    """Table 1 (the study's layout) as a rich Table, ready for ``Console().print``.

    Args:
        study: The study's results.
        cfg: Report configuration (which metrics and outcomes).

    Returns:
        The rich Table.
    """
    return to_rich(table1(study, cfg))


#: The per-model metrics ``make demo`` prints (issue 5), then the outcomes they are correlated with.
DEMO_MODEL_METRICS = ("AP", "AOS", "NDS", "ATE", "ASE", "AOE", "AVE", "ID-AP", "ID-NDS", "ADE", "FDE")
DEMO_MODEL_OUTCOMES = ("DS", "collisions")


def _fmt_count(v: float) -> str:
    """A total such as #collisions: an integer, an en dash when undefined."""
    return str(int(v)) if math.isfinite(v) else fmt_num(v)


def model_metrics_table(table: ModelTable, metrics: Sequence[str] = DEMO_MODEL_METRICS,
                        outcomes: Sequence[str] = DEMO_MODEL_OUTCOMES) -> TableSpec:
    """Per model, the mean over its routes of each offline metric, beside its outcomes.

    Args:
        table: The per-model table the correlations ran on.
        metrics: Offline metric columns to show (those present).
        outcomes: Outcome columns to show (those present, and known for some model: an open-loop store has
            none).

    Returns:
        The table (rows: ``model`` and one float per shown column).
    """
    shown = [m for m in metrics if m in table.offline]
    shown_out = [o for o in outcomes if o in table.online and np.isfinite(table.online[o]).any()]
    rows = tuple(
        {"model": model, **{m: float(table.offline[m][i]) for m in shown},
         **{o: float(table.online[o][i]) for o in shown_out}}
        for i, model in enumerate(table.models)
    )
    cols = (Column("model", ("model",), align="left", no_wrap=True),
            *(Column(m, (m,), fmt_num) for m in shown),
            *(Column(outcome_label(o), (o,), _fmt_count if o == "collisions" else fmt_num) for o in shown_out))
    return TableSpec(
        name="model_metrics",
        title="Offline metrics per model (mean over routes)",
        caption="TP errors, ADE and FDE: lower is better (m, 1 - IoU, rad, m/s, m, m)."
                + (" #Col. is the total over the model's routes." if "collisions" in shown_out else ""),
        columns=cols,
        rows=rows,
    )


def model_metrics_rich(table: ModelTable, metrics: Sequence[str] = DEMO_MODEL_METRICS,
                       outcomes: Sequence[str] = DEMO_MODEL_OUTCOMES) -> RichTable:
    """:func:`model_metrics_table` as a rich Table, ready for ``Console().print``."""
    return to_rich(model_metrics_table(table, metrics, outcomes))
