"""The study's report: Table 1, the NDS ablation and inverse-distance tables, figures, one HTML page.

Everything is rendered from :class:`loopgap.pipeline.correlations.CorrelationStudy` and the per-model table it was
computed from; no number is typed in. Entry points: :func:`render_report` (write everything into a
directory), :func:`render_offline_report` (a store without correlations: open-loop evaluation) and
:func:`table1_rich` (Table 1 for the terminal). Every table is a :class:`loopgap.tabular.TableSpec`,
rendered by :mod:`loopgap.tabular`. docs/report.md explains how to read it.
"""

from __future__ import annotations

from loopgap.report.findings import findings
from loopgap.report.render import ReportFiles, render_offline_report, render_report
from loopgap.report.tables import table1
from loopgap.report.terminal import model_metrics_rich, model_metrics_table, table1_rich

__all__ = [
    "ReportFiles", "findings", "model_metrics_rich", "model_metrics_table", "render_offline_report", "render_report",
    "table1", "table1_rich",
]
