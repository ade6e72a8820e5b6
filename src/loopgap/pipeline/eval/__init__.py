"""``loopgap eval``: the metric engine without the closed loop (docs/eval.md).

Ground truth and detections as Parquet/Arrow tables (one row per box) or nuScenes results JSON; the output is
nuscenes-devkit's ``metrics_summary.json`` fields (``mean_ap``, ``nd_score``, ``label_aps`` at 0.5/1/2/4 m,
``label_tp_errors`` at 2 m, ...) plus loopgap's own metrics, per frame group, class and distance bin::

    result = evaluate("gt.json", "results.json")              # the devkit's defaults
    result.summary["nd_score"], result.summary["mean_ap"]
    result.value("AP", "car")                                 # KITTI AP R40, loopgap's rows
    result.write("eval-out")                                  # eval-out/metrics_summary.json
"""

from loopgap.pipeline.eval.api import DEVKIT_DIST_THS, EvalResult, evaluate
from loopgap.pipeline.eval.engine import NUSCENES_CLASSES, TP_METRICS
from loopgap.pipeline.eval.inputs import TABLE_COLUMNS, EvalInputError

__all__ = ["DEVKIT_DIST_THS", "NUSCENES_CLASSES", "TABLE_COLUMNS", "TP_METRICS", "EvalInputError", "EvalResult",
           "evaluate"]
