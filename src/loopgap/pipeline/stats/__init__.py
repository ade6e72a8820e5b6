"""Correlation statistics as pure kernels (numpy/scipy only; no IO, no names of tables or stores).

* :mod:`~loopgap.pipeline.stats.bootstrap`: every bootstrap resample at once, as integer weights.
* :mod:`~loopgap.pipeline.stats.correlation`: one correlation with p-value and CI, Williams' test,
  metric comparisons, leave-one-out prediction, within-route rank agreement.
* :mod:`~loopgap.pipeline.stats.results`: the frozen result records and ``to_rows``.

The study over a store's models (tables in, :class:`~loopgap.pipeline.correlations.CorrelationStudy` out)
is assembled in :mod:`loopgap.pipeline.correlations`.
"""

from loopgap.pipeline.stats.bootstrap import METHODS, Method, bootstrap_statistic, percentile_ci, resample_counts
from loopgap.pipeline.stats.correlation import (
    compare_correlations,
    correlation,
    fisher_z_interval,
    loo_prediction_error,
    rowwise_kendall,
    warn_undefined,
    williams_test,
)
from loopgap.pipeline.stats.results import (
    ComparisonResult,
    CorrelationResult,
    Level,
    PredictionResult,
    RouteAgreementResult,
    UndefinedCorrelationWarning,
    WilliamsResult,
    to_rows,
)

__all__ = [
    "METHODS",
    "ComparisonResult",
    "CorrelationResult",
    "Level",
    "Method",
    "PredictionResult",
    "RouteAgreementResult",
    "UndefinedCorrelationWarning",
    "WilliamsResult",
    "bootstrap_statistic",
    "compare_correlations",
    "correlation",
    "fisher_z_interval",
    "loo_prediction_error",
    "percentile_ci",
    "resample_counts",
    "rowwise_kendall",
    "to_rows",
    "warn_undefined",
    "williams_test",
]
