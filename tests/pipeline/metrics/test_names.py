"""The metric-name registry: one spelling of a column, its inverse, and a loud failure on unknown names."""

from __future__ import annotations

import pytest

from loopgap.pipeline.metrics import names
from loopgap.pipeline.metrics.names import (
    Column,
    MetricSpec,
    UnknownMetricError,
    bin_label,
    column_name,
    get_metric,
    metric_family,
    parse_bin,
    parse_column,
    register_metric,
)


@pytest.mark.parametrize(
    ("metric", "cls", "dbin", "name"),
    [
        ("AP", "all", "all", "AP"),
        ("AP", "car", "all", "AP[car]"),
        ("AP", "all", "0-20m", "AP@0-20m"),
        ("ID-ATE", "pedestrian", "40-50m", "ID-ATE[pedestrian]@40-50m"),
        ("NDS-noATE", "all", "2.5-7.5m", "NDS-noATE@2.5-7.5m"),
        ("DS", "all", "all", "DS"),
    ],
)
def test_column_name_and_parse_column_are_inverse(metric: str, cls: str, dbin: str, name: str) -> None:
    assert column_name(metric, cls, dbin) == name
    assert parse_column(name) == Column(metric=metric, class_name=cls, distance_bin=dbin)
    assert parse_column(name).name == name


@pytest.mark.parametrize(
    "bad", ["XYZ", "AP@0-20", "AP@", "AP[car", "AP[]", "AP[car]x", "AP@all", "PKL", "AAE", "ap", "AP@0-20m@1-2m"]
)
def test_unregistered_or_malformed_names_raise(bad: str) -> None:
    with pytest.raises(UnknownMetricError):
        parse_column(bad)


def test_registering_a_duplicate_raises() -> None:
    spec = get_metric("AP")
    with pytest.raises(ValueError, match="already registered"):
        register_metric(spec)


def test_specs_reject_delimiters_and_unknown_families() -> None:
    with pytest.raises(ValueError, match="must not"):
        MetricSpec(name="AP@x", higher_is_better=True, unit="1", family="detection", doc="")
    with pytest.raises(ValueError, match="family"):
        MetricSpec(name="new", higher_is_better=True, unit="1", family="other", doc="")  # type: ignore[arg-type]


def test_directions_and_families() -> None:
    lower = {s.name for s in names.registered() if s.lower_is_better}
    assert lower == {"ATE", "ASE", "AOE", "AVE", "ID-ATE", "ID-ASE", "ID-AOE", "ID-AVE", "ADE", "FDE", "collisions"}
    assert {s.name for s in names.registered("outcome")} == {"DS", "collisions", "RC", "IS"}
    assert {s.name for s in names.registered("planner")} == {"ADE", "FDE"}
    assert all(s.name.startswith("ID-") for s in names.registered("inverse-distance"))
    assert metric_family("ID-nuScenes-AP@0-20m") == "inverse-distance"
    assert metric_family("NDS-noTP[car]") == "detection"


def test_variant_names_of_issue_14() -> None:
    # R11 and both NDS weightings are detection metrics where higher is better; each ID-NDS weighting pairs
    # with its unweighted namesake (the report's inverse-distance table relies on it).
    for name in ("AP-R11", "AOS-R11", "NDS-devkit", "NDS-study"):
        assert names.get_metric(name).higher_is_better and metric_family(name) == "detection"
    assert names.unweighted("ID-NDS-devkit[car]@0-20m") == "NDS-devkit[car]@0-20m"
    assert names.unweighted("ID-NDS-study") == "NDS-study"
    assert names.NDS_WEIGHTINGS == ("study", "devkit")


def test_bin_labels() -> None:
    assert bin_label(0, 20) == "0-20m"
    assert bin_label(0.0, 2.5) == "0-2.5m"
    assert parse_bin("20-40m") == (20.0, 40.0)
    assert parse_bin("all") is None
    with pytest.raises(UnknownMetricError):
        parse_bin("0-20")
