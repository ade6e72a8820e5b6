"""Compatibility names for importers not yet moved to the split modules (runner, plan, tests/test_demo.py).

The module was split along its sections (issue 12): the bootstrap kernels are in
:mod:`loopgap.pipeline.stats.bootstrap`, correlation, Williams' test, comparisons and leave-one-out in
:mod:`loopgap.pipeline.stats.correlation`, the study assembly in :mod:`loopgap.pipeline.correlations`, and
metric names in :mod:`loopgap.pipeline.metrics.names`. Import from those; this module goes once its last
importer has moved.
"""

from loopgap.pipeline.correlations import CorrelationStudy, ExcludedEpisode, ModelTable, RouteTable, run_study
from loopgap.pipeline.stats import UndefinedCorrelationWarning

#: The old name of :class:`~loopgap.pipeline.correlations.CorrelationStudy`.
StudyResult = CorrelationStudy

__all__ = [
    "CorrelationStudy",
    "ExcludedEpisode",
    "ModelTable",
    "RouteTable",
    "StudyResult",
    "UndefinedCorrelationWarning",
    "run_study",
]
