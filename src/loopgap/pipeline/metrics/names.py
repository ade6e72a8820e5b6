"""The one registry of metric and outcome names, and the one spelling of a (metric, class, bin) column.

Every name the pipeline writes (``episode_metrics.metric``, ``model_metrics.metric``, the ``correlations``
table's ``metric`` and ``outcome``) and every name the report and CLI look up is a :class:`MetricSpec`
registered here; :func:`get_metric` and :func:`parse_column` raise :class:`UnknownMetricError` on any other,
so a misspelt name fails where it is used instead of silently matching nothing. Registering a name twice
raises, as waymax's ``metric_factory.register_metric`` does.

A correlation column names one metric, one class and one distance bin::

    column_name("AP")                          -> "AP"              (class mean, whole range)
    column_name("AP", "car")                   -> "AP[car]"
    column_name("ATE", "car", "0-20m")         -> "ATE[car]@0-20m"
    parse_column("ID-ATE[car]@0-20m")          -> Column(metric="ID-ATE", class_name="car", distance_bin="0-20m")

Distance-bin labels are ``"{lo:g}-{hi:g}m"`` (``"0-20m"``, ``"20-40m"``, ``"40-50m"``), the same string in
``episode_metrics.distance_bin``, ``model_metrics.distance_bin`` and after the ``@`` of a column name;
``"all"`` (:data:`ALL`) is the whole range and, for classes, the class mean.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Literal, get_args

__all__ = [
    "ALL",
    "BIN_SEP",
    "CLASS_CLOSE",
    "CLASS_OPEN",
    "FAMILIES",
    "NDS_WEIGHTINGS",
    "Column",
    "Family",
    "MetricSpec",
    "UnknownMetricError",
    "bin_label",
    "column_name",
    "get_metric",
    "has_distance_bin",
    "is_registered",
    "metric_family",
    "parse_bin",
    "parse_column",
    "register_metric",
    "registered",
    "unweighted",
]

Family = Literal["detection", "inverse-distance", "planner", "outcome"]
#: Every family, in the order the report lists them.
FAMILIES: tuple[Family, ...] = get_args(Family)

#: The class of a class mean and the distance bin of the whole range.
ALL = "all"
#: Delimiters of a column name: ``metric[class]@bin``. No registered name contains them.
CLASS_OPEN, CLASS_CLOSE, BIN_SEP = "[", "]", "@"
_BIN_RE = re.compile(r"^(?P<lo>\d+(?:\.\d+)?)(?:-(?P<hi>\d+(?:\.\d+)?)m|m\+)$")


class UnknownMetricError(KeyError):
    """A metric or outcome name that is not registered (or a column name that does not parse)."""

    def __init__(self, name: str, why: str = "not a registered metric or outcome") -> None:
        self.name = name
        self.why = why
        super().__init__(name)

    def __str__(self) -> str:
        return f"{self.name!r}: {self.why} (see loopgap.pipeline.metrics.names)"


@dataclass(frozen=True, kw_only=True)
class MetricSpec:
    """What a metric or outcome name means.

    Attributes:
        name: The name as stored and correlated (``"NDS"``, ``"ID-ATE"``, ``"DS"``).
        higher_is_better: Whether a larger value is better (False for TP errors, ADE/FDE, #collisions).
        unit: SI unit, ``"1"`` for a dimensionless value.
        family: ``"detection"``, ``"inverse-distance"`` (ID- weighting), ``"planner"`` or ``"outcome"``.
        doc: One line saying what it is (docs/metrics.md has the definitions).
    """

    name: str
    higher_is_better: bool
    unit: str
    family: Family
    doc: str

    def __post_init__(self) -> None:
        if self.name in ("", ALL) or any(c in self.name for c in (CLASS_OPEN, CLASS_CLOSE, BIN_SEP)):
            raise ValueError(f"metric name {self.name!r} must not be '' or 'all' nor hold '[', ']' or '@'")
        if self.family not in FAMILIES:
            raise ValueError(f"metric {self.name!r}: unknown family {self.family!r} (known: {', '.join(FAMILIES)})")

    @property
    def lower_is_better(self) -> bool:
        """``not higher_is_better``."""
        return not self.higher_is_better


_REGISTRY: dict[str, MetricSpec] = {}


def register_metric(spec: MetricSpec) -> MetricSpec:
    """Add a name to the registry.

    Args:
        spec: The metric.

    Returns:
        ``spec``.

    Raises:
        ValueError: The name is registered already.
    """
    if spec.name in _REGISTRY:
        raise ValueError(f"metric {spec.name!r} is already registered")
    _REGISTRY[spec.name] = spec
    return spec


def get_metric(name: str) -> MetricSpec:
    """The spec of a bare metric or outcome name (no ``[class]`` or ``@bin``).

    Raises:
        UnknownMetricError: The name is not registered.
    """
    try:
        return _REGISTRY[name]
    except KeyError:
        raise UnknownMetricError(name) from None


def is_registered(name: str) -> bool:
    """Whether a bare name is registered."""
    return name in _REGISTRY


def registered(family: Family | None = None) -> tuple[MetricSpec, ...]:
    """Every registered spec (of one family, if given), in registration order."""
    return tuple(s for s in _REGISTRY.values() if family is None or s.family == family)


def bin_label(lo_m: float, hi_m: float) -> str:
    """The label of the distance bin ``lo <= d < hi``: ``bin_label(0, 20) == "0-20m"``, ``bin_label(40, inf) ==
    "40m+"`` (a bin without upper limit)."""
    return f"{lo_m:g}m+" if math.isinf(hi_m) else f"{lo_m:g}-{hi_m:g}m"


def parse_bin(label: str) -> tuple[float, float] | None:
    """The edges (metres) of a distance-bin label, or None for ``"all"``.

    Raises:
        UnknownMetricError: Not ``"all"`` and not a label of :func:`bin_label`'s form.
    """
    if label == ALL:
        return None
    m = _BIN_RE.match(label)
    if m is None:
        raise UnknownMetricError(label, "not a distance-bin label such as '0-20m' or 'all'")
    return float(m["lo"]), float(m["hi"]) if m["hi"] is not None else math.inf


@dataclass(frozen=True, kw_only=True)
class Column:
    """A parsed column name.

    Attributes:
        metric: The registered metric or outcome.
        class_name: A class, or ``"all"`` for the class mean.
        distance_bin: A bin label such as ``"0-20m"``, or ``"all"`` for the whole range.
    """

    metric: str
    class_name: str = ALL
    distance_bin: str = ALL

    @property
    def spec(self) -> MetricSpec:
        """The metric's registry entry."""
        return get_metric(self.metric)

    @property
    def name(self) -> str:
        """The column name (:func:`column_name`)."""
        return column_name(self.metric, self.class_name, self.distance_bin)


def column_name(metric: str, class_name: str = ALL, distance_bin: str = ALL) -> str:
    """The one spelling of a (metric, class, bin) column: ``metric``, then ``[class]`` unless the class is
    ``"all"``, then ``@bin`` unless the bin is ``"all"``.

    Raises:
        UnknownMetricError: The metric is not registered, or the bin is not a bin label.
    """
    get_metric(metric)
    parse_bin(distance_bin)
    if not class_name or any(c in class_name for c in (CLASS_OPEN, CLASS_CLOSE, BIN_SEP)):
        raise UnknownMetricError(class_name, "not a class name")
    cls = "" if class_name == ALL else f"{CLASS_OPEN}{class_name}{CLASS_CLOSE}"
    dist = "" if distance_bin == ALL else f"{BIN_SEP}{distance_bin}"
    return f"{metric}{cls}{dist}"


def parse_column(name: str) -> Column:
    """The inverse of :func:`column_name`.

    Raises:
        UnknownMetricError: The name does not parse, or its metric is not registered.
    """
    base, sep, dist = name.partition(BIN_SEP)
    if sep and not dist:
        raise UnknownMetricError(name, "empty distance bin")
    metric, cls = base, ALL
    if base.endswith(CLASS_CLOSE) and CLASS_OPEN in base:
        metric, _, cls = base[:-1].partition(CLASS_OPEN)
    col = Column(metric=metric, class_name=cls, distance_bin=dist or ALL)
    if column_name(col.metric, col.class_name, col.distance_bin) != name:
        raise UnknownMetricError(name, "not a column name of the form metric[class]@bin")
    return col


def metric_family(name: str) -> Family:
    """The family of a column's metric: ``metric_family("ID-AP@0-20m") == "inverse-distance"``."""
    return parse_column(name).spec.family


def has_distance_bin(name: str) -> bool:
    """Whether a column is one distance bin's breakdown (``AP@0-20m``) rather than the whole range."""
    return parse_column(name).distance_bin != ALL


#: Inverse-distance metric -> the same metric unweighted (filled as the study's metrics are registered).
_UNWEIGHTED: dict[str, str] = {}


def unweighted(name: str) -> str | None:
    """The column of the same metric without inverse-distance weighting (``"ID-AP[car]"`` -> ``"AP[car]"``),
    or None for a column whose metric is not inverse-distance weighted."""
    col = parse_column(name)
    plain = _UNWEIGHTED.get(col.metric)
    return None if plain is None else column_name(plain, col.class_name, col.distance_bin)


# --- the registry -------------------------------------------------------------------------------------------

_KITTI = (
    ("AP", "KITTI 3D AP, R40 (IoU >= 0.7 car, 0.5 pedestrian)"),
    ("AOS", "KITTI average orientation similarity on the 3D matches, R40"),
    ("AP-R11", "KITTI 3D AP, R11 (the original devkit's 11 recall points 0, 0.1, ..., 1), same matches as AP"),
    ("AOS-R11", "KITTI AOS on the 3D matches, R11, same curve as AOS"),
    ("AP-BEV", "KITTI BEV AP, R40: matched by rotated BEV IoU (same thresholds as AP)"),
    ("AOS-BEV", "KITTI average orientation similarity on the BEV matches, R40"),
    ("AP-BEV-R11", "KITTI BEV AP, R11, same matches as AP-BEV"),
    ("AOS-BEV-R11", "KITTI AOS on the BEV matches, R11, same curve as AOS-BEV"),
)
#: The two NDS weightings (``MetricsConfig.nds_weighting``). ``NDS`` uses the configured one; the other is
#: stored beside it as ``NDS-<weighting>`` (and ``ID-NDS-<weighting>``), so every store holds both.
NDS_WEIGHTINGS = ("study", "devkit")
_NDS_WEIGHTING_DOCS = {
    "study": "AP/2 + mean(TP scores)/2",
    "devkit": "(w AP + sum TP scores) / (w + n), w = 5",
}
_TP = (
    ("ATE", "m", "nuScenes average translation error (BEV centre distance)"),
    ("ASE", "1", "nuScenes average scale error, 1 - aligned 3D IoU"),
    ("AOE", "rad", "nuScenes average orientation error (smallest yaw difference)"),
    ("AVE", "m/s", "nuScenes average velocity error (BEV)"),
)


def _register_study_metrics() -> None:
    """The study's metrics and outcomes (docs/metrics.md), in the order the summary emits them."""

    def add(name: str, higher: bool, unit: str, family: Family, doc: str) -> None:
        register_metric(MetricSpec(name=name, higher_is_better=higher, unit=unit, family=family, doc=doc))
        if family == "inverse-distance":
            _UNWEIGHTED[name] = name.removeprefix("ID-")

    for name, doc in _KITTI:
        add(name, True, "1", "detection", doc)
    add("ID-AP", True, "1", "inverse-distance", "KITTI 3D AP with every box weighted by 1 / max(d, d_min)")
    add("nuScenes-AP", True, "1", "detection", "nuScenes AP, centre-distance matching, 101 points")
    for name, unit, doc in _TP:
        add(name, False, unit, "detection", doc)
    add("NDS", True, "1", "detection", "nuScenes detection score (no AAE)")
    for name, _, _ in _TP:
        add(f"NDS-no{name}", True, "1", "detection", f"NDS without its {name} term (ablation)")
    add("NDS-noTP", True, "1", "detection", "NDS without any TP term (ablation)")
    for weighting in NDS_WEIGHTINGS:
        add(f"NDS-{weighting}", True, "1", "detection",
            f"NDS with the {weighting} weighting {_NDS_WEIGHTING_DOCS[weighting]} (stored when NDS uses the other)")
    add("ID-nuScenes-AP", True, "1", "inverse-distance", "nuScenes AP, inverse-distance weighted")
    for name, unit, doc in _TP:
        add(f"ID-{name}", False, unit, "inverse-distance", f"{doc}, inverse-distance weighted")
    add("ID-NDS", True, "1", "inverse-distance", "NDS from the inverse-distance AP and TP errors")
    for weighting in NDS_WEIGHTINGS:
        add(f"ID-NDS-{weighting}", True, "1", "inverse-distance",
            f"ID-NDS with the {weighting} weighting (stored when ID-NDS uses the other)")
    add("ADE", False, "m", "planner", "mean L2 between the plans given ground truth and given perception")
    add("FDE", False, "m", "planner", "L2 between the last waypoints of those two plans")
    add("DS", True, "1", "outcome", "driving score RC x IS, in [0, 100]")
    add("collisions", False, "1", "outcome", "number of collisions (vehicle, pedestrian, static)")
    add("RC", True, "1", "outcome", "route completion, percent in [0, 100]")
    add("IS", True, "1", "outcome", "infraction score, product of the penalty multipliers, in [0, 1]")


_register_study_metrics()
