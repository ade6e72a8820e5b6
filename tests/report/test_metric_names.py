"""Issue 12: every metric and outcome name the pipeline, the configuration and the report use is registered."""

from __future__ import annotations

import numpy as np
import pytest

from loopgap.config import CorrelateConfig, MetricsConfig, ReportConfig
from loopgap.pipeline import stages
from loopgap.pipeline.correlations import ModelTable
from loopgap.pipeline.metrics import BoxSet, evaluate_episode
from loopgap.pipeline.metrics.names import UnknownMetricError, get_metric, parse_column
from loopgap.report import formatting, terminal


def _names_in_use() -> dict[str, list[str]]:
    ccfg, rcfg = CorrelateConfig(), ReportConfig()
    return {
        "CorrelateConfig.outcomes": list(ccfg.outcomes),
        "CorrelateConfig.comparisons": [m for pair in ccfg.comparisons for m in pair],
        "ReportConfig.table1_outcomes": list(rcfg.table1_outcomes),
        "ReportConfig.summary_metrics": list(rcfg.summary_metrics),
        "stages.OUTCOME_COLUMNS": list(stages.OUTCOME_COLUMNS),
        "stages.SUMMED_OUTCOMES": list(stages.SUMMED_OUTCOMES),
        "formatting.DISPLAY_NAMES": list(formatting.DISPLAY_NAMES),
        "formatting.OUTCOME_LABELS": list(formatting.OUTCOME_LABELS),
        "formatting.OUTCOME_NAMES": list(formatting.OUTCOME_NAMES),
        "terminal.DEMO_MODEL_METRICS": list(terminal.DEMO_MODEL_METRICS),
    }


@pytest.mark.parametrize(("where", "names"), list(_names_in_use().items()), ids=list(_names_in_use()))
def test_every_name_in_use_is_registered(where: str, names: list[str]) -> None:
    for name in names:
        parse_column(name)  # raises UnknownMetricError, naming it


def test_every_name_the_kernels_emit_is_registered() -> None:
    cfg = MetricsConfig()
    boxes = np.array([[10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    gt = BoxSet.create(np.zeros(1, np.int64), np.zeros(1, np.int64), boxes, np.zeros((1, 2)))
    det = BoxSet.create(np.zeros(1, np.int64), np.zeros(1, np.int64), boxes, np.zeros((1, 2)), np.ones(1))
    plan = np.zeros((2, 4, 2))
    rows = evaluate_episode(gt, det, cfg=cfg, plan_m=plan, plan_gt_m=plan).rows
    for r in rows:
        parse_column(f"{r.metric}")
        get_metric(r.metric)
    assert {r.metric for r in rows} >= {"AP", "NDS", "ID-NDS", "ADE", "FDE"}


def test_an_unregistered_name_fails_where_it_enters() -> None:
    with pytest.raises(UnknownMetricError, match="NDS-noAAE"):
        ModelTable(models=("a", "b"), offline={"NDS-noAAE": [0.1, 0.2]}, online={})
    with pytest.raises(UnknownMetricError, match="0-20"):
        ModelTable(models=("a", "b"), offline={"AP@0-20": [0.1, 0.2]}, online={})
