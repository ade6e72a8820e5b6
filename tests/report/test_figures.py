"""Figures: markers by family, CI whiskers from the results, labels that do not overlap."""

from __future__ import annotations

import pathlib
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest
from matplotlib.text import Text

from loopgap.config import CorrelateConfig, ReportConfig
from loopgap.pipeline.correlations import CorrelationStudy, ModelTable, run_study
from loopgap.report.figures import (
    FAMILY_STYLE,
    correlation_summary_figure,
    forest_figure,
    place_labels,
    scatter_figure,
    summary_bar_figure,
    summary_metrics,
)


def _label_boxes(fig: object) -> list[object]:
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    boxes = []
    for ax in fig.axes:  # type: ignore[attr-defined]
        for child in ax.texts:
            child.update_positions(renderer)
            boxes.append(Text.get_window_extent(child, renderer))
    return boxes


def _overlaps(boxes: list[object]) -> int:
    n = 0
    for i, a in enumerate(boxes):
        for b in boxes[i + 1 :]:
            if a.overlaps(b):  # type: ignore[attr-defined]
                n += 1
    return n


def test_summary_markers_follow_families_and_whiskers_follow_cis(study: CorrelationStudy) -> None:
    cfg = ReportConfig()
    fig = correlation_summary_figure(study, cfg)
    ax = fig.axes[0]
    metrics = summary_metrics(study, cfg)
    assert sorted(t.get_text() for t in ax.texts) == sorted(metrics)
    # One scatter collection per metric, at (|r| DS, |r| #collisions).
    offsets = {tuple(np.round(c.get_offsets()[0], 12)) for c in ax.collections if len(c.get_offsets()) == 1}
    for m in metrics:
        ds, col = study.get(m, "DS"), study.get(m, "collisions")
        assert ds is not None and col is not None
        assert (round(ds.abs_r, 12), round(col.abs_r, 12)) in offsets
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend == [FAMILY_STYLE[f].label for f in ("detection", "inverse-distance", "planner")]
    # The error bars span exactly the |r|-scale CI of each point (x whiskers).
    segments = [seg for coll in ax.collections if hasattr(coll, "get_segments") for seg in coll.get_segments()]
    x_spans = {(round(s[0][0], 9), round(s[1][0], 9)) for s in segments if s[0][1] == s[1][1]}
    ap = study.get("AP", "DS")
    assert ap is not None
    assert (round(ap.abs_ci_low, 9), round(ap.abs_ci_high, 9)) in x_spans


def test_summary_labels_do_not_overlap(study: CorrelationStudy) -> None:
    fig = correlation_summary_figure(study, ReportConfig())
    fig.draw_without_rendering()
    assert _overlaps(_label_boxes(fig)) == 0


def test_crowded_labels_do_not_overlap(study: CorrelationStudy) -> None:
    # Every metric of the synthetic study (16, half of them within 0.05 of each other).
    every = tuple(m for m in study.metrics() if "@" not in m)
    fig = correlation_summary_figure(study, replace(ReportConfig(), summary_metrics=every))
    fig.draw_without_rendering()
    boxes = _label_boxes(fig)
    assert len(boxes) == len(every)
    assert _overlaps(boxes) == 0


def test_place_labels_keeps_labels_inside_axes() -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(3, 3))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    xs, ys = [0.99, 0.01, 0.5], [0.99, 0.01, 0.5]
    ax.scatter(xs, ys)
    arts = place_labels(ax, xs, ys, ["top right corner", "bottom left", "middle"])
    renderer = fig.canvas.get_renderer()
    box = ax.get_window_extent(renderer)
    for a in arts:
        a.update_positions(renderer)  # type: ignore[attr-defined]
        bb = Text.get_window_extent(a, renderer)  # type: ignore[arg-type]
        assert box.x0 <= bb.x0 and bb.x1 <= box.x1 and box.y0 <= bb.y0 and bb.y1 <= box.y1


def test_bar_and_forest_figures_draw_the_study_values(study: CorrelationStudy) -> None:
    cfg = ReportConfig()
    fig = summary_bar_figure(study, cfg)
    widths = sorted(round(p.get_width(), 12) for p in fig.axes[0].patches)
    expected = sorted(
        round(r.abs_r, 12)
        for m in summary_metrics(study, cfg)
        for o in ("DS", "collisions")
        if (r := study.get(m, o)) is not None
    )
    assert widths == expected
    every = [m for m in study.metrics() if "@" not in m]
    forest = forest_figure(study, every, ("DS", "collisions"))
    labels = [t.get_text() for t in forest.axes[0].get_yticklabels()]
    assert sorted(labels) == sorted(every)
    # Sorted by |r| with DS, strongest at the top (last tick).
    assert labels[-1] == max(every, key=lambda m: study.get(m, "DS").abs_r)  # type: ignore[union-attr]


def test_scatter_draws_the_fit(make_table: Callable[..., ModelTable]) -> None:
    table = make_table(n_models=10, seed=2)
    study = run_study(table, CorrelateConfig(n_resamples=50))
    fig = scatter_figure(table, study, "ATE")
    line = fig.axes[0].lines[0]
    pred = study.prediction("ATE", "DS")
    assert pred is not None
    xs, ys = line.get_data()
    np.testing.assert_allclose(ys, pred.intercept + pred.slope * np.asarray(xs))
    assert "lower is better" in fig.axes[0].get_xlabel()
    assert pred.slope < 0
    with pytest.raises(KeyError):
        scatter_figure(table, study, "no-such-metric")


def test_bar_value_labels_are_never_cut_off_nor_crossed(make_table: Callable[..., ModelTable]) -> None:
    # Regression: the value of each bar was white text at the bar's base, cut off (white on white) on a bar
    # shorter than the label, such as |r| = 0.02, and crossed by the whisker wherever the CI reached 0.
    table = make_table()
    ds = table.online["DS"]
    noise = np.random.default_rng(5).normal(size=ds.size)
    # Residual of the noise on DS, plus a trace of DS: |r| with DS of about 0.02.
    noise = noise - np.polyval(np.polyfit(ds, noise, 1), ds) + 0.02 * (ds - ds.mean()) / ds.std()
    table = ModelTable(models=table.models, offline={**table.offline, "AOS": noise}, online=table.online)
    study = run_study(table, CorrelateConfig(n_resamples=100))
    aos = study.get("AOS", "DS")
    assert aos is not None and aos.abs_r < 0.05
    fig = summary_bar_figure(study, ReportConfig())
    fig.draw_without_rendering()
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    ax = fig.axes[0]
    frame = ax.get_window_extent(renderer)
    right_of_one = ax.transData.transform((1.0, 0.0))[0]
    labels = {t.get_text() for t in ax.texts}
    assert {f"{r.abs_r:.3f}" for m in summary_metrics(study, ReportConfig()) for o in ("DS", "collisions")
            if (r := study.get(m, o)) is not None} == labels
    bars = [p.get_window_extent(renderer) for p in ax.patches]
    for t in ax.texts:
        bb = t.get_window_extent(renderer)
        assert frame.x0 <= bb.x0 and bb.x1 <= frame.x1 and frame.y0 <= bb.y0 and bb.y1 <= frame.y1
        # Right of |r| = 1, so right of every bar and every whisker, and drawn in a colour, not white.
        assert bb.x0 > right_of_one
        assert not any(bb.overlaps(b) for b in bars)
        assert t.get_color() != "white"


def test_an_svg_is_the_same_bytes_in_two_processes(tmp_path: pathlib.Path) -> None:
    # matplotlib draws an SVG's clip-path ids from a per-process random salt unless svg.hashsalt is set: the
    # same report differed between two runs (the kill fuzz test compares a rerun with a clean run).
    import subprocess
    import sys

    code = ("import sys; from pathlib import Path; from matplotlib.figure import Figure; "
            "from loopgap.report.figures import save_figure; fig = Figure(); ax = fig.subplots(); "
            "ax.plot([0, 1], [1, 0]); ax.set_title('r'); save_figure(fig, Path(sys.argv[1]), ['svg'], 72)")
    for name in ("a", "b"):
        subprocess.run([sys.executable, "-c", code, str(tmp_path / name)], check=True, timeout=120)
    assert (tmp_path / "a.svg").read_bytes() == (tmp_path / "b.svg").read_bytes()
