"""The report: every file is written, and every number in it is the computed one (nothing typed in)."""

from __future__ import annotations

import base64
import csv
import json
import math
import re
from collections.abc import Callable
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console
from scipy import stats

from loopgap.config import CorrelateConfig, ReportConfig
from loopgap.pipeline.correlations import CorrelationStudy, ExcludedEpisode, ModelTable, run_study
from loopgap.pipeline.metrics.names import UnknownMetricError
from loopgap.report import ReportFiles, findings, render_report, table1, table1_rich
from loopgap.report.formatting import display_name, fmt_ci, fmt_num, fmt_p, fmt_r
from loopgap.report.tables import ablation_table, distance_table, inverse_distance_table
from loopgap.tabular import to_markdown

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TABLES = (
    "table1", "ablation", "inverse_distance", "distance_bins", "key_comparisons", "prediction_DS",
    "comparisons", "correlations", "models",
)  # fmt: skip
FIGURES = ("correlation_summary", "summary_bars", "forest", "scatter_grid")


@pytest.fixture(scope="module")
def rendered(
    tmp_path_factory: pytest.TempPathFactory,
    table: ModelTable,
    study: CorrelationStudy,
    excluded: tuple[ExcludedEpisode, ...],
) -> ReportFiles:
    out = tmp_path_factory.mktemp("report")
    # Both formats (the default) at a low resolution: every file is produced, in a fraction of the time.
    cfg = ReportConfig(figure_dpi=60)
    return render_report(table, study, out, cfg, excluded=excluded, correlate_cfg=CorrelateConfig(n_resamples=500))


def _csv_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


# --- files --------------------------------------------------------------------------------------------------


def test_every_file_is_written(rendered: ReportFiles, table: ModelTable) -> None:
    out = rendered.out_dir
    for name in TABLES:
        for suffix in (".md", ".csv", ".json", ".html"):
            path = out / f"{name}{suffix}"
            assert path.is_file(), path
            assert path.stat().st_size > 0, path
    for name in FIGURES:
        assert (out / "figures" / f"{name}.png").read_bytes().startswith(PNG_MAGIC)
        assert b"<svg" in (out / "figures" / f"{name}.svg").read_bytes()[:2000]
    for metric in table.offline:
        stem = metric.replace("@", "_at_")
        if "@" in metric:  # distance-bin variants are in the distance table, not scattered
            assert not (out / "figures" / "scatter" / f"{stem}.png").exists()
            continue
        assert (out / "figures" / "scatter" / f"{stem}.png").read_bytes().startswith(PNG_MAGIC)
        assert (out / "figures" / "scatter" / f"{stem}.svg").is_file()
    assert rendered.html == out / "report.html"
    assert set(rendered.tables) == set(TABLES)
    assert all(p.is_file() for paths in rendered.figures.values() for p in paths)


def test_figure_formats_follow_config(tmp_path: Path, make_table: Callable[..., ModelTable]) -> None:
    small = make_table(n_models=6, seed=3)
    study = run_study(small, CorrelateConfig(n_resamples=50))
    cfg = ReportConfig(figure_formats=("png",), figure_dpi=60, summary_metrics=("AP", "NDS"))
    files = render_report(small, study, tmp_path, cfg)
    assert (tmp_path / "figures" / "summary_bars.png").is_file()
    assert not (tmp_path / "figures" / "summary_bars.svg").exists()
    assert all(p.suffix == ".png" for paths in files.figures.values() for p in paths)


# --- numbers ------------------------------------------------------------------------------------------------


def test_table1_csv_equals_scipy(rendered: ReportFiles, table: ModelTable) -> None:
    rows = _csv_rows(rendered.out_dir / "table1.csv")
    assert [r["metric"] for r in rows] == [
        m for m in sorted(ReportConfig().table1_metrics, key=lambda m: -abs(_pearson(table, m, "DS")))
    ]
    for row in rows:
        m = row["metric"]
        for outcome in ("DS", "collisions"):
            r = _pearson(table, m, outcome)
            assert float(row[f"r_{outcome}"]) == pytest.approx(r, abs=1e-14)
            assert float(row[f"abs_r_{outcome}"]) == pytest.approx(abs(r), abs=1e-14)
            p = stats.pearsonr(table.offline[m], table.online[outcome]).pvalue
            assert float(row[f"p_{outcome}"]) == pytest.approx(p, rel=1e-10)


def _pearson(table: ModelTable, metric: str, outcome: str) -> float:
    return float(stats.pearsonr(table.offline[metric], table.online[outcome]).statistic)


def test_table1_json_carries_the_cis(rendered: ReportFiles, study: CorrelationStudy) -> None:
    doc = json.loads((rendered.out_dir / "table1.json").read_text())
    assert doc["name"] == "table1"
    assert len(doc["rows"]) == len(ReportConfig().table1_metrics)
    for row in doc["rows"]:
        for outcome in ("DS", "collisions"):
            res = study.get(row["metric"], outcome)
            assert res is not None
            assert row[f"abs_r_{outcome}"] == res.abs_r
            assert row[f"ci_low_{outcome}"] == res.abs_ci_low
            assert row[f"ci_high_{outcome}"] == res.abs_ci_high
            assert row[f"ci_low_{outcome}"] <= row[f"abs_r_{outcome}"] <= row[f"ci_high_{outcome}"]


def test_table1_markdown_and_html_show_the_numbers(rendered: ReportFiles, study: CorrelationStudy) -> None:
    md = (rendered.out_dir / "table1.md").read_text()
    page = (rendered.out_dir / "table1.html").read_text()
    ranked = sorted(
        (study.get(m, "DS") for m in ReportConfig().table1_metrics),
        key=lambda r: -r.abs_r,  # type: ignore[union-attr]
    )
    best, worst = ranked[0], ranked[-1]
    assert best is not None and worst is not None
    assert f"**{fmt_r(best.abs_r)}**" in md
    assert f"_{fmt_r(worst.abs_r)}_" in md
    assert f'class="right best">{fmt_r(best.abs_r)}<' in page
    assert f'class="right worst">{fmt_r(worst.abs_r)}<' in page
    for res in ranked:
        assert res is not None
        assert display_name(res.metric) in md
        assert fmt_ci(res.abs_ci_low, res.abs_ci_high) in md
    # The header's "|r|" must not break the Markdown table: every row has the same number of cells.
    lines = [ln for ln in md.splitlines() if ln.startswith("|")]
    widths = {len(re.split(r"(?<!\\)\|", ln)) for ln in lines}
    assert len(widths) == 1


def test_correlations_csv_has_every_result(rendered: ReportFiles, study: CorrelationStudy) -> None:
    rows = _csv_rows(rendered.out_dir / "correlations.csv")
    assert len(rows) == len(study.correlations)
    for row, res in zip(rows, study.correlations, strict=True):
        assert (row["metric"], row["outcome"], row["method"]) == (res.metric, res.outcome, res.method)
        assert float(row["r"]) == res.r
        assert float(row["ci_low"]) == res.ci_low
        assert int(row["n"]) == res.n


def test_comparisons_csv_matches_study(rendered: ReportFiles, study: CorrelationStudy) -> None:
    rows = _csv_rows(rendered.out_dir / "comparisons.csv")
    assert len(rows) == len(study.comparisons)
    first = study.comparisons[0]
    assert float(rows[0]["pvalue"]) == first.pvalue
    assert float(rows[0]["diff_abs_r"]) == first.diff_abs_r


def test_ablation_and_inverse_distance_tables(study: CorrelationStudy) -> None:
    abl = ablation_table(study)
    names = [r["metric"] for r in abl.rows]
    assert names[0] == "NDS"
    assert names[-1] == "AP"
    assert set(names[1:-1]) == {"NDS-noATE", "NDS-noASE", "NDS-noAOE", "NDS-noAVE", "NDS-noTP"}
    inv = {r["metric"]: r for r in inverse_distance_table(study).rows}
    assert set(inv) == {"ID-AP", "ID-NDS"}
    for m, plain in (("ID-AP", "AP"), ("ID-NDS", "NDS")):
        a, b = study.get(m, "DS"), study.get(plain, "DS")
        assert a is not None and b is not None
        assert inv[m]["delta_DS"] == pytest.approx(a.abs_r - b.abs_r)
        cmp = study.comparison(m, plain, "DS")
        assert cmp is not None
        assert inv[m]["p_DS"] == cmp.pvalue


def test_distance_table_orders_bins_and_shows_study_values(study: CorrelationStudy) -> None:
    t = distance_table(study)
    assert [r["metric"] for r in t.rows] == ["AP"]
    row = t.rows[0]
    for b in ("0-20m", "20-40m"):
        res = study.get(f"AP@{b}", "DS")
        assert res is not None
        assert row[f"abs_r_{b}"] == res.abs_r
        assert row[f"ci_low_{b}"] == res.abs_ci_low
    ap = study.get("AP", "DS")
    assert ap is not None
    assert row["abs_r_all"] == ap.abs_r
    labels = [c.label for c in t.columns]
    assert labels.index("|r| DS, 0-20m") < labels.index("|r| DS, 20-40m")


# --- the page -----------------------------------------------------------------------------------------------


def test_html_page_holds_table_images_findings_and_exclusions(
    rendered: ReportFiles, study: CorrelationStudy, excluded: tuple[ExcludedEpisode, ...]
) -> None:
    page = rendered.html.read_text()
    assert 'id="table1"' in page
    for res in (study.get(m, "DS") for m in ReportConfig().table1_metrics):
        assert res is not None
        assert fmt_r(res.abs_r) in page
    for name in FIGURES:
        match = re.search(rf'id="fig-{name}"><img alt="[^"]*" src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
        assert match, name
        assert base64.b64decode(match.group(1)).startswith(PNG_MAGIC)
    for e in excluded:
        assert e.episode_id in page
    assert "2 episodes were excluded" in page
    # Self-contained: no external resource is referenced.
    assert not re.search(r'(src|href)="(https?:|/)', page)
    for sentence in rendered.findings:
        assert sentence.replace("'", "&#x27;") in page


def test_findings_are_generated_from_the_numbers(
    study: CorrelationStudy, excluded: tuple[ExcludedEpisode, ...]
) -> None:
    text = " ".join(findings(study, excluded=excluded))
    best = [r for r in study.ranking("DS") if "@" not in r.metric][0]
    assert f"{best.metric} is the most predictive of the driving score (DS) with |r| = {fmt_r(best.abs_r)}" in text
    assert fmt_ci(best.abs_ci_low, best.abs_ci_high) in text
    ref = "AP" if best.metric != "AP" else [r for r in study.ranking("DS") if "@" not in r.metric][1].metric
    cmp = study.comparison(best.metric, ref, "DS")
    assert cmp is not None
    verdict = "is significant" if cmp.pvalue < 0.05 else "is not significant"
    assert f"Its advantage over {ref}" in text
    assert verdict in text
    assert f"p = {fmt_p(cmp.pvalue)}" in text


@pytest.mark.parametrize("noise_ap", [0.02, 0.25])
def test_findings_significance_wording_follows_williams(noise_ap: float) -> None:
    # NDS tracks DS closely; AP is either as good (small noise) or much worse (large noise). The verdict
    # must follow the computed p-value either way.
    rng = np.random.default_rng(4)
    q = np.linspace(0.0, 1.0, 16)
    ds = 30 + 45 * q + rng.normal(0, 2.0, 16)
    table = ModelTable(
        models=tuple(f"m{i}" for i in range(16)),
        offline={"NDS": 0.3 + 0.5 * q + rng.normal(0, 0.02, 16), "AP": 0.2 + 0.5 * q + rng.normal(0, noise_ap, 16)},
        online={"DS": ds, "collisions": np.round(50 - 40 * q + rng.normal(0, 3, 16))},
    )
    study = run_study(table, CorrelateConfig(n_resamples=200))
    text = " ".join(findings(study))
    best = study.ranking("DS")[0].metric
    other = "AP" if best == "NDS" else "NDS"
    cmp = study.comparison(best, other, "DS")
    assert cmp is not None
    expected = "is significant" if cmp.pvalue < 0.05 else "is not significant"
    assert f"Its advantage over {other}" in text
    assert expected in text
    if noise_ap == 0.25:
        assert cmp.pvalue < 0.05  # the construction: AP is far worse


def test_no_exclusions_sentence(study: CorrelationStudy) -> None:
    assert findings(study)[-1] == "No episode was excluded from the correlations."


# --- terminal, edge cases -----------------------------------------------------------------------------------


def test_table1_rich_renders_values_and_brackets(study: CorrelationStudy) -> None:
    console = Console(record=True, width=140, color_system=None)
    console.print(table1_rich(study))
    text = console.export_text()
    for row in table1(study).rows:
        assert row["display"] in text
        assert fmt_r(row["abs_r_DS"]) in text
        # The CI's brackets survive (rich would read "[0.61, 0.95]" as markup if passed as a string).
        assert fmt_ci(row["ci_low_collisions"], row["ci_high_collisions"]) in text


def test_nan_metric_and_missing_metrics(tmp_path: Path, make_table: Callable[..., ModelTable]) -> None:
    base = make_table(n_models=8, seed=1)
    offline = {k: v for k, v in base.offline.items() if k in ("AP", "NDS", "ADE")}
    offline["AOS"] = np.full(8, np.nan)
    table = ModelTable(models=base.models, offline=offline, online=base.online)
    with pytest.warns(UserWarning, match="undefined"):
        study = run_study(table, CorrelateConfig(n_resamples=50))
    t1 = table1(study)
    names = [r["metric"] for r in t1.rows]
    assert "FDE" not in names  # not in the data
    assert names[-1] == "AOS"  # undefined sorts last
    assert "–" in to_markdown(t1)
    cfg = ReportConfig(figure_formats=("png",), figure_dpi=60)
    files = render_report(table, study, tmp_path, cfg)
    assert files.html.is_file()
    assert json.loads((tmp_path / "table1.json").read_text())["rows"][-1]["abs_r_DS"] is None  # NaN -> null


def test_display_names() -> None:
    assert display_name("NDS") == "nuScenes Detection Score (NDS)"
    assert display_name("AP[car]@0-20m") == "Average Precision (AP) [car] @ 0-20m"
    assert display_name("ID-ATE") == "ID-ATE"  # registered, no long name
    # Issue 12: every metric name comes from the registry, so a misspelt one fails instead of showing up.
    with pytest.raises(UnknownMetricError, match="my-metric"):
        display_name("my-metric")


def test_fmt_helpers() -> None:
    assert fmt_r(0.8523) == "0.852"
    assert fmt_r(math.nan) == "–"
    assert fmt_ci(0.61, 0.947) == "[0.610, 0.947]"
    assert fmt_p(0.0004) == "<0.001"
    assert fmt_p(0.2987) == "0.299"
    assert fmt_num(6.0) == "6.00"
    assert fmt_num(123.4) == "123"
    assert fmt_num(16) == "16"


class _TagBalance(HTMLParser):
    """Tracks open elements; records any end tag that does not close the innermost open one."""

    VOID = frozenset({"meta", "img", "br", "hr", "link", "input"})

    def __init__(self) -> None:
        super().__init__()
        self.stack: list[str] = []
        self.errors: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if tag not in self.VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag: str) -> None:
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes {self.stack[-1:] or 'nothing'}")
        else:
            self.stack.pop()


@pytest.mark.parametrize("name", ["report.html", "table1.html", "ablation.html", "models.html"])
def test_html_is_well_formed(rendered: ReportFiles, name: str) -> None:
    parser = _TagBalance()
    parser.feed((rendered.out_dir / name).read_text())
    parser.close()
    assert parser.errors == []
    assert parser.stack == []
