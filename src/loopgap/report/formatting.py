"""Display names and number formats shared by every report output (tables, figures, text)."""

from __future__ import annotations

import math

from loopgap.pipeline.metrics.names import ALL, parse_column

#: Long names of the paper's metrics and outcomes; any other name is shown as it is.
DISPLAY_NAMES: dict[str, str] = {
    "NDS": "nuScenes Detection Score",
    "AP": "Average Precision",
    "AOS": "Avg. Orientation Similarity",
    "ADE": "Avg. Displacement Error",
    "FDE": "Final Displacement Error",
    "ID-AP": "Inverse-distance AP",
    "ID-NDS": "Inverse-distance NDS",
    "ATE": "Avg. Translation Error",
    "ASE": "Avg. Scale Error",
    "AOE": "Avg. Orientation Error",
    "AVE": "Avg. Velocity Error",
    "NDS-noATE": "NDS without ATE",
    "NDS-noASE": "NDS without ASE",
    "NDS-noAOE": "NDS without AOE",
    "NDS-noAVE": "NDS without AVE",
    "NDS-noTP": "NDS without TP terms",
    "nuScenes-AP": "nuScenes AP (centre distance)",
    "ID-nuScenes-AP": "Inverse-distance nuScenes AP",
    "AP-R11": "Average Precision, 11 recall points",
    "AOS-R11": "Avg. Orientation Similarity, 11 recall points",
    "AP-BEV": "BEV Average Precision (rotated BEV IoU)",
    "AOS-BEV": "BEV Avg. Orientation Similarity",
    "AP-BEV-R11": "BEV AP, 11 recall points",
    "AOS-BEV-R11": "BEV AOS, 11 recall points",
    "NDS-devkit": "NDS, devkit weighting",
    "NDS-study": "NDS, study weighting",
    "ID-NDS-devkit": "Inverse-distance NDS, devkit weighting",
    "ID-NDS-study": "Inverse-distance NDS, study weighting",
}

#: Outcome labels as the paper's column headers write them.
OUTCOME_LABELS: dict[str, str] = {
    "DS": "DS",
    "collisions": "#Col.",
    "RC": "RC",
    "IS": "IS",
}

#: Long outcome names, for prose.
OUTCOME_NAMES: dict[str, str] = {
    "DS": "the driving score (DS)",
    "collisions": "the number of collisions",
    "RC": "route completion (RC)",
    "IS": "the infraction score (IS)",
}


def display_name(metric: str) -> str:
    """``"nuScenes Detection Score (NDS)"`` for a known metric; class and bin appended: ``"... (AP) [car] @ 0-20m"``."""
    col = parse_column(metric)
    long = DISPLAY_NAMES.get(col.metric)
    label = f"{long} ({col.metric})" if long else col.metric
    if col.class_name != ALL:
        label += f" [{col.class_name}]"
    return f"{label} @ {col.distance_bin}" if col.distance_bin != ALL else label


def outcome_label(outcome: str) -> str:
    """Short column label of an outcome (``#Col.`` for collisions)."""
    return OUTCOME_LABELS.get(outcome, outcome)


def outcome_name(outcome: str) -> str:
    """Outcome name for prose."""
    return OUTCOME_NAMES.get(outcome, outcome)


def fmt_r(value: float | None) -> str:
    """A correlation with three decimals as in the paper, an en dash when undefined."""
    if value is None or not math.isfinite(value):
        return "–"
    return f"{value:.3f}"


def fmt_ci(low: float | None, high: float | None) -> str:
    """A confidence interval as ``[0.612, 0.947]``."""
    if low is None or high is None or not (math.isfinite(low) and math.isfinite(high)):
        return "–"
    return f"[{low:.3f}, {high:.3f}]"


def fmt_p(value: float | None) -> str:
    """A p-value: three significant digits, ``<0.001`` below that."""
    if value is None or not math.isfinite(value):
        return "–"
    if value < 0.001:
        return "<0.001"
    return f"{value:.3g}" if value < 0.01 else f"{value:.3f}"


def fmt_num(value: float | int | None, digits: int = 3) -> str:
    """A plain number with ``digits`` significant digits (integers as they are)."""
    if value is None:
        return "–"
    if isinstance(value, int):
        return str(value)
    if not math.isfinite(value):
        return "–"
    # "#" keeps trailing zeros (6.00 beside 6.14); a bare trailing point (123.) is dropped.
    return f"{value:#.{digits}g}".rstrip(".")
