"""The report's figures, drawn with matplotlib's object API on the Agg canvas (no pyplot, no global state).

* :func:`correlation_summary_figure` (the paper's Figure 2): |r| with DS against |r| with #collisions, one
  marker per metric: circles for the AP/NDS family, triangles for inverse-distance variants, stars for
  planner-centric metrics, with bootstrap CI whiskers on both axes.
* :func:`summary_bar_figure` (Figure 1 analogue): |r| with DS and with #collisions per metric, with CIs.
* :func:`scatter_figure` / :func:`scatter_grid_figure`: per model, metric value against DS with the
  least-squares line.

Labels are placed greedily: each label tries a ring of positions around its marker and takes the first
that overlaps no marker, no earlier label and stays inside the axes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.layout_engine import PlaceHolderLayoutEngine
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.text import Annotation, Text
from matplotlib.transforms import Bbox

from loopgap.config import ReportConfig
from loopgap.pipeline.correlations import CorrelationStudy, ModelTable
from loopgap.pipeline.metrics.names import has_distance_bin, metric_family, parse_column
from loopgap.pipeline.stats import CorrelationResult
from loopgap.report.formatting import display_name, fmt_ci, fmt_r, outcome_label


@dataclass(frozen=True)
class FamilyStyle:
    """How one metric family is drawn."""

    marker: str
    color: str
    size: float
    label: str


#: Marker and colour per metric family (Okabe-Ito colours, distinguishable with colour blindness).
FAMILY_STYLE: dict[str, FamilyStyle] = {
    "detection": FamilyStyle("o", "#0072B2", 70.0, "AP / NDS family"),
    "inverse-distance": FamilyStyle("^", "#E69F00", 80.0, "inverse-distance weighted"),
    "planner": FamilyStyle("*", "#009E73", 190.0, "planner-centric"),
}
#: Bar colours of the two outcomes in the bar chart.
OUTCOME_COLORS = ("#0072B2", "#D55E00")
#: Bar chart: the value labels' gap right of |r| = 1, and the x limit that leaves room for them ("0.999" in
#: 7.5 pt bold is about 0.07 of the axis of a 6.4 in wide figure).
BAR_LABEL_PAD = 0.012
BAR_XMAX = 1.1


def _new_figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def summary_metrics(study: CorrelationStudy, cfg: ReportConfig) -> list[str]:
    """The configured summary metrics the study has; if none, every metric without a distance bin."""
    o1 = cfg.table1_outcomes[0]
    chosen = [m for m in cfg.summary_metrics if study.get(m, o1) is not None]
    return chosen or [m for m in study.metrics() if not has_distance_bin(m)]


def _abs_err(res: CorrelationResult | None) -> tuple[float, float, float]:
    """(|r|, distance down to the CI's low end, distance up to its high end); NaN when undefined."""
    if res is None or not math.isfinite(res.abs_r):
        return math.nan, math.nan, math.nan
    lo, hi = res.abs_ci_low, res.abs_ci_high
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return res.abs_r, 0.0, 0.0
    return res.abs_r, max(res.abs_r - lo, 0.0), max(hi - res.abs_r, 0.0)


def _overlap(a: Bbox, b: Bbox) -> float:
    w = min(a.x1, b.x1) - max(a.x0, b.x0)
    h = min(a.y1, b.y1) - max(a.y0, b.y0)
    return w * h if w > 0 and h > 0 else 0.0


def place_labels(
    ax: Axes, xs: Sequence[float], ys: Sequence[float], texts: Sequence[str], fontsize: float = 9
) -> list[Annotation]:
    """Annotate points so that labels overlap neither markers nor each other (greedy, ring of offsets).

    Args:
        ax: The matplotlib Axes.
        xs: Point x in data coordinates, (k,).
        ys: Point y, (k,).
        texts: Label of each point, (k,).
        fontsize: Label size in points.

    Returns:
        The annotation artists.
    """
    fig = ax.get_figure(root=True)
    if fig is None or not isinstance(fig.canvas, FigureCanvasAgg):
        raise ValueError("place_labels needs an Axes on a Figure with an Agg canvas")
    renderer = fig.canvas.get_renderer()
    # Draw once so that limits, ticks and the layout are final before measuring anything.
    fig.draw_without_rendering()
    to_px = ax.transData
    axes_box = ax.get_window_extent(renderer)
    pad = 7.0 * fig.dpi / 72.0
    taken = []
    for x, y in zip(xs, ys, strict=True):
        px, py = to_px.transform((x, y))
        taken.append(Bbox.from_extents(px - pad, py - pad, px + pad, py + pad))
    # Candidates: 8 positions next to the marker, then rings farther out (with a leader line) at 16 angles.
    near = [(9, 0, "left", "center"), (-9, 0, "right", "center"), (0, 9, "center", "bottom"),
            (0, -9, "center", "top"), (7, 7, "left", "bottom"), (-7, 7, "right", "bottom"),
            (7, -7, "left", "top"), (-7, -7, "right", "top")]  # fmt: skip
    far = []
    for radius in (22.0, 36.0, 52.0, 70.0):
        for k in range(16):
            ang = 2.0 * math.pi * k / 16.0
            dx, dy = radius * math.cos(ang), radius * math.sin(ang)
            ha = "left" if dx > 1 else "right" if dx < -1 else "center"
            va = "bottom" if dy > 1 else "top" if dy < -1 else "center"
            far.append((dx, dy, ha, va))
    artists: list[Annotation] = []
    order = sorted(range(len(texts)), key=lambda i: -len(texts[i]))
    for i in order:
        best = None
        for k, (dx, dy, ha, va) in enumerate(near + far):
            arrow = {"arrowstyle": "-", "color": "#888", "lw": 0.6} if k >= len(near) else None
            ann = ax.annotate(
                texts[i], (xs[i], ys[i]), xytext=(dx, dy), textcoords="offset points",
                ha=ha, va=va, fontsize=fontsize, arrowprops=arrow, zorder=5,
                bbox={"boxstyle": "round,pad=0.12", "fc": "white", "ec": "none", "alpha": 0.75},
            )  # fmt: skip
            # The text's own box: Annotation.get_window_extent would include the leader line.
            ann.update_positions(renderer)
            box = Text.get_window_extent(ann, renderer).expanded(1.08, 1.15)
            cost = sum(_overlap(box, t) for t in taken)
            inside = box.x0 >= axes_box.x0 and box.x1 <= axes_box.x1 and box.y0 >= axes_box.y0 and box.y1 <= axes_box.y1
            cost += 0.0 if inside else 1e6
            if best is None or cost < best[0]:
                if best is not None:
                    best[1].remove()
                best = (cost, ann, box)
            else:
                ann.remove()
            if cost == 0.0:
                break
        assert best is not None  # the candidate list is not empty
        taken.append(best[2])
        artists.append(best[1])
    return artists


def correlation_summary_figure(study: CorrelationStudy, cfg: ReportConfig | None = None) -> Figure:
    """|r| with the first Table 1 outcome (DS) against |r| with the second (#collisions), per metric.

    Args:
        study: The study's results.
        cfg: Which metrics and outcomes.

    Returns:
        The figure.
    """
    cfg = cfg or ReportConfig()
    o1, o2 = cfg.table1_outcomes
    metrics = summary_metrics(study, cfg)
    fig = _new_figure(6.4, 5.4)
    ax = fig.add_subplot()
    pts = []
    for m in metrics:
        x, xl, xh = _abs_err(study.get(m, o1))
        y, yl, yh = _abs_err(study.get(m, o2))
        if math.isfinite(x) and math.isfinite(y):
            pts.append((m, x, xl, xh, y, yl, yh))
    seen = set()
    for m, x, xl, xh, y, yl, yh in pts:
        st = FAMILY_STYLE[metric_family(m)]
        ax.errorbar(x, y, xerr=[[xl], [xh]], yerr=[[yl], [yh]], fmt="none", ecolor=st.color,
                    alpha=0.45, lw=1.0, capsize=2.5, zorder=2)  # fmt: skip
        ax.scatter([x], [y], marker=st.marker, s=st.size, color=st.color, edgecolor="white",
                   linewidth=0.8, zorder=4)  # fmt: skip
        seen.add(metric_family(m))
    if pts:
        lo = min(min(p[1] - p[2], p[4] - p[5]) for p in pts)
        hi = max(max(p[1] + p[3], p[4] + p[6]) for p in pts)
        span = max(hi - lo, 0.1)
        lim = (max(lo - 0.06 * span, -0.05), min(hi + 0.06 * span, 1.02))
        ax.set_xlim(*lim)
        ax.set_ylim(*lim)
        ax.plot(lim, lim, ls="--", lw=0.8, color="#bbb", zorder=1)
        place_labels(ax, [p[1] for p in pts], [p[4] for p in pts], [p[0] for p in pts])
    method = study.primary_method.capitalize()
    level = study.correlations[0].confidence_level if study.correlations else 0.95
    ax.set_xlabel(f"|r| with {outcome_label(o1)} ({method})")
    ax.set_ylabel(f"|r| with {outcome_label(o2)} ({method})")
    n = max((r.n for r in study.correlations), default=0)
    ax.set_title(f"Correlation summary: {n} models, {level * 100:g} % bootstrap CIs", fontsize=11)
    ax.grid(True, lw=0.4, color="#e5e5e5", zorder=0)
    handles = [
        Line2D([], [], ls="", marker=FAMILY_STYLE[f].marker, color=FAMILY_STYLE[f].color,
               markersize=11 if f == "planner" else 8, label=str(FAMILY_STYLE[f].label))
        for f in FAMILY_STYLE
        if f in seen
    ]  # fmt: skip
    if handles:
        ax.legend(handles=handles, loc="lower right", fontsize=8.5, framealpha=0.9)
    return fig


def summary_bar_figure(study: CorrelationStudy, cfg: ReportConfig | None = None) -> Figure:
    """Horizontal bars of |r| with DS and with #collisions per summary metric, sorted by |r| with DS."""
    cfg = cfg or ReportConfig()
    o1, o2 = cfg.table1_outcomes
    metrics = summary_metrics(study, cfg)
    vals = []
    for m in metrics:
        a = _abs_err(study.get(m, o1))
        b = _abs_err(study.get(m, o2))
        if math.isfinite(a[0]):
            vals.append((m, a, b))
    vals.sort(key=lambda v: v[1][0])
    fig = _new_figure(6.4, 1.2 + 0.55 * max(len(vals), 1))
    ax = fig.add_subplot()
    h = 0.38
    ys = np.arange(len(vals), dtype=float)
    for k, (_outcome, color) in enumerate(zip((o1, o2), OUTCOME_COLORS, strict=True)):
        off = h / 2 if k == 0 else -h / 2
        for y, (_, a, b) in zip(ys, vals, strict=True):
            v, lo, hi = a if k == 0 else b
            if not math.isfinite(v):
                continue
            ax.barh(y + off, v, height=h, color=color, alpha=0.85, zorder=2)
            ax.errorbar(v, y + off, xerr=[[lo], [hi]], fmt="none", ecolor="#333", lw=0.9, capsize=2.5, zorder=3)
            # The values stand in a column right of |r| = 1, in their bar's colour: white text at the bar's
            # base was cut off (white on white) on bars shorter than the label and crossed by the whisker on
            # most others; beside the whisker's end it would read as the CI's bound.
            ax.text(1.0 + BAR_LABEL_PAD, y + off, fmt_r(v), va="center", ha="left", fontsize=7.5, color=color,
                    fontweight="bold", zorder=4)  # fmt: skip
    ax.set_yticks(ys, [m for m, _, _ in vals])
    ax.set_xlim(0.0, BAR_XMAX)
    ax.set_xticks(np.linspace(0.0, 1.0, 6))
    ax.spines[["top", "right"]].set_visible(False)
    ax.axvline(1.0, color="#bbb", lw=0.8, zorder=1)
    ax.set_xlabel(f"|r| ({study.primary_method.capitalize()}), whiskers: bootstrap CI")
    ax.grid(True, axis="x", lw=0.4, color="#e5e5e5", zorder=0)
    n = max((r.n for r in study.correlations), default=0)
    ax.set_title(f"How well each offline metric predicts driving ({n} models)", fontsize=11)
    handles = [
        Patch(color=c, alpha=0.85, label=f"|r| with {outcome_label(o)}")
        for o, c in zip((o1, o2), OUTCOME_COLORS, strict=True)
    ]
    fig.legend(handles=handles, loc="outside lower center", ncols=2, fontsize=8.5, frameon=False)
    return fig


def forest_figure(study: CorrelationStudy, metrics: Sequence[str], outcomes: Sequence[str]) -> Figure:
    """|r| with its CI for many metrics, one row per metric, one panel per outcome (sorted by the first).

    Readable where a two-axis summary would crowd: every metric, ablations and TP errors included.
    """
    rows = []
    for m in metrics:
        first = _abs_err(study.get(m, outcomes[0]))
        if math.isfinite(first[0]):
            rows.append((m, [_abs_err(study.get(m, o)) for o in outcomes]))
    rows.sort(key=lambda r: r[1][0][0])
    fig = _new_figure(3.2 * len(outcomes) + 1.4, 1.3 + 0.3 * max(len(rows), 1))
    axes = fig.subplots(1, len(outcomes), sharey=True, squeeze=False)[0]
    ys = np.arange(len(rows), dtype=float)
    for ax, k, outcome in zip(axes, range(len(outcomes)), outcomes, strict=True):
        for y, (m, vals) in zip(ys, rows, strict=True):
            v, lo, hi = vals[k]
            if not math.isfinite(v):
                continue
            st = FAMILY_STYLE[metric_family(m)]
            ax.errorbar(v, y, xerr=[[lo], [hi]], fmt="none", ecolor=st.color, lw=1.1, capsize=2, zorder=2)
            ax.scatter([v], [y], marker=st.marker, s=float(st.size) * 0.6, color=st.color,
                       edgecolor="white", linewidth=0.6, zorder=3)  # fmt: skip
        ax.set_xlim(0.0, 1.0)
        ax.set_xlabel(f"|r| with {outcome_label(outcome)}")
        ax.grid(True, axis="x", lw=0.4, color="#e5e5e5", zorder=0)
    axes[0].set_yticks(ys, [m for m, _ in rows])
    axes[0].tick_params(axis="y", labelsize=8.5)
    n = max((r.n for r in study.correlations), default=0)
    fig.suptitle(f"Every metric: |r| ({study.primary_method.capitalize()}) with bootstrap CIs, {n} models", fontsize=11)
    return fig


def _draw_scatter(ax: Axes, table: ModelTable, study: CorrelationStudy, metric: str, outcome: str, small: bool) -> None:
    """One metric-vs-outcome scatter with the all-models fit line and its r in the title."""
    x = np.asarray(table.offline[metric])
    y = np.asarray(table.online[outcome])
    ok = np.isfinite(x) & np.isfinite(y)
    st = FAMILY_STYLE[metric_family(metric)]
    ax.scatter(x[ok], y[ok], marker=st.marker, s=(st.size * (0.55 if small else 0.8)),
               color=st.color, edgecolor="white", linewidth=0.6, zorder=3)  # fmt: skip
    pred = study.prediction(metric, outcome)
    if pred is not None and math.isfinite(pred.slope) and ok.sum() >= 2:
        xx = np.array([x[ok].min(), x[ok].max()])
        ax.plot(xx, pred.intercept + pred.slope * xx, color="#444", lw=1.1, zorder=2)
    res = study.get(metric, outcome)
    r_text = f"r = {fmt_r(res.r)}" if res else "r = –"
    worse = "  (lower is better)" if parse_column(metric).spec.lower_is_better else ""
    fs = 8.5 if small else 10
    ax.set_xlabel((metric if small else display_name(metric)) + worse, fontsize=fs)
    ax.set_ylabel(outcome_label(outcome), fontsize=fs)
    if small:
        title = f"{metric}: {r_text}"
    else:
        # The LOO error goes in the title, never over the points.
        ci = fmt_ci(res.ci_low, res.ci_high) if res else "–"
        title = f"{metric} vs {outcome_label(outcome)}: {r_text}, CI {ci}"
        if pred is not None and math.isfinite(pred.rmse):
            title += f"\nleave-one-model-out RMSE {pred.rmse:.3g} (no metric: {pred.rmse_baseline:.3g})"
    ax.set_title(title, fontsize=fs + 0.5)
    ax.tick_params(labelsize=fs - 1)
    ax.grid(True, lw=0.4, color="#e5e5e5", zorder=0)


def scatter_figure(table: ModelTable, study: CorrelationStudy, metric: str, outcome: str = "DS") -> Figure:
    """Model value of one metric against the outcome, with the least-squares line."""
    fig = _new_figure(5.2, 4.0)
    _draw_scatter(fig.add_subplot(), table, study, metric, outcome, small=False)
    return fig


def scatter_grid_figure(
    table: ModelTable, study: CorrelationStudy, metrics: Sequence[str], outcome: str = "DS"
) -> Figure:
    """A grid of :func:`scatter_figure` panels (up to four per row) sharing the outcome axis label."""
    k = max(len(metrics), 1)
    cols = min(4, k)
    rows = math.ceil(k / cols)
    fig = _new_figure(3.0 * cols, 2.7 * rows)
    axes = fig.subplots(rows, cols, squeeze=False)
    for idx, ax in enumerate(axes.flat):
        if idx < len(metrics):
            _draw_scatter(ax, table, study, metrics[idx], outcome, small=True)
        else:
            ax.set_axis_off()
    fig.suptitle(f"Per model: metric against {outcome_label(outcome)}, with the least-squares line", fontsize=11)
    return fig


def save_figure(fig: Figure, stem: Path, formats: Sequence[str], dpi: int) -> list[Path]:
    """Write ``fig`` as ``stem.<fmt>`` for every format (metadata dates stripped so reruns are identical)."""
    out = []
    stem.parent.mkdir(parents=True, exist_ok=True)
    for fmt in formats:
        path = stem.with_suffix(f".{fmt}")
        meta = {"Date": None} if fmt == "svg" else ({"CreationDate": None} if fmt == "pdf" else {})
        # Without a salt an SVG's clip-path and glyph ids come from a random one per process, so the same
        # figure differed byte for byte between two runs (found by the kill fuzz test's rerun comparison).
        with matplotlib.rc_context({"svg.hashsalt": "loopgap"}):
            fig.savefig(path, format=fmt, dpi=dpi, metadata=meta)
        out.append(path)
        # The constrained layout is in figure coordinates, so the first save's holds for every later format;
        # solving it again for each save was a third of the report's time.
        freeze_layout(fig)
    return out


def freeze_layout(fig: Figure) -> None:
    """Keep the axes where the last draw's layout put them: later draws skip the layout engine."""
    if fig.get_layout_engine() is not None and not isinstance(fig.get_layout_engine(), PlaceHolderLayoutEngine):
        fig.set_layout_engine("none")
