"""The report without correlations (issue 14: open-loop evaluation) and the report of a study in which some
models have no outcome: what each says, and that every number is the table's."""

from __future__ import annotations

import csv
from collections.abc import Callable
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from loopgap.config import CorrelateConfig, ReportConfig
from loopgap.pipeline.correlations import ExcludedEpisode, ModelTable, run_study
from loopgap.pipeline.coverage import Coverage
from loopgap.report import findings, model_metrics_table, render_offline_report, render_report
from loopgap.report.formatting import fmt_num
from loopgap.report.html import OPEN_EXCLUDED


def _open_loop(table: ModelTable) -> ModelTable:
    """``table``'s offline metrics without any outcome (as ``Aggregates.evaluated`` has them: NaN)."""
    nan = np.full(table.n_models, np.nan)
    return ModelTable(models=table.models, offline=table.offline, online={o: nan for o in table.online})


def _coverage(models: int, correlated_models: int, per_model: int = 3, truncated: int = 0) -> Coverage:
    return Coverage(episodes=models * per_model + truncated, with_metrics=models * per_model + truncated,
                    evaluated=models * per_model, truncated=truncated, correlated=correlated_models * per_model,
                    models=models, models_correlated=correlated_models)


def _excluded(n: int) -> tuple[ExcludedEpisode, ...]:
    return tuple(ExcludedEpisode(episode_id=f"e{i:03d}", model=f"det{i % 16:02d}", route=str(i // 16),
                                 reason="no outcome") for i in range(n))


class _Tags(HTMLParser):
    """Open elements; any end tag that does not close the innermost open one is an error."""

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


def test_open_loop_report_says_why_and_shows_every_models_metrics(
    tmp_path: Path, make_table: Callable[..., ModelTable]
) -> None:
    table = _open_loop(make_table(n_models=16, seed=2))
    excluded = _excluded(48)
    files = render_offline_report(table, _coverage(16, 0), tmp_path, min_models=3, excluded=excluded)
    page = files.html.read_text()
    assert files.findings[0] == ("None of the 48 episodes has an outcome (open-loop evaluation), so there is no "
                                 "driving to correlate the offline metrics with.")
    for sentence in files.findings:
        assert sentence.replace("'", "&#x27;") in page
    assert "<h2>No correlations</h2>" in page and "open-loop evaluation: no correlations" in page
    assert "Figures" not in page and "Table 1" not in page and not files.figures
    # The headline table holds the table's numbers, no outcome column (no model has one).
    with (tmp_path / "model_metrics.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["model"] for r in rows] == list(table.models)
    assert "DS" not in rows[0] and "collisions" not in rows[0]
    for i, row in enumerate(rows):
        assert float(row["NDS"]) == table.offline["NDS"][i]
        assert fmt_num(table.offline["NDS"][i]) in page
    with (tmp_path / "offline_models.csv").open(newline="") as fh:
        full = list(csv.DictReader(fh))
    assert set(full[0]) == {"model", *table.offline}, "every offline column, no empty outcome column"
    # 48 excluded episodes: listed, collapsed.
    assert len(excluded) > OPEN_EXCLUDED and "<summary>The 48 episodes</summary>" in page
    assert all(e.episode_id in page for e in excluded)
    parser = _Tags()
    parser.feed(page)
    parser.close()
    assert parser.errors == [] and parser.stack == []


def test_report_with_too_few_models_with_outcomes_says_how_many(
    tmp_path: Path, make_table: Callable[..., ModelTable]
) -> None:
    base = make_table(n_models=5, seed=4)
    online = {o: np.where(np.arange(5) < 2, v, np.nan) for o, v in base.online.items()}
    table = ModelTable(models=base.models, offline=base.offline, online=online)
    files = render_offline_report(table, _coverage(5, 2, truncated=1), tmp_path, min_models=3)
    text = " ".join(files.findings)
    assert "The correlations need outcomes for at least 3 models, and 2 of the 5 models have any (6 of 15 episodes)." \
        in text
    assert "1 truncated episode is left out of them" in text
    with (tmp_path / "model_metrics.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert float(rows[0]["DS"]) == base.online["DS"][0] and rows[4]["DS"] in ("", "nan", "NaN")
    assert "outcomes for 2 model(s): no correlations" in files.html.read_text()


def test_model_metrics_table_leaves_out_outcomes_no_model_has(make_table: Callable[..., ModelTable]) -> None:
    table = make_table(n_models=4, seed=1)
    assert [c.label for c in model_metrics_table(table).columns][-2:] == ["DS", "#Col."]
    spec = model_metrics_table(_open_loop(table))
    labels = [c.label for c in spec.columns]
    assert "DS" not in labels and "#Col." not in labels and "NDS" in labels
    assert "#Col." not in spec.caption


def test_study_report_names_the_models_without_outcomes(
    tmp_path: Path, make_table: Callable[..., ModelTable]
) -> None:
    table = make_table(n_models=8, seed=5)
    study = run_study(table, CorrelateConfig(n_resamples=50))
    extra = ("det98", "det99")
    nan = np.full(2, np.nan)
    evaluated = ModelTable(models=(*table.models, *extra),
                           offline={k: np.concatenate([v, [0.5, 0.6]]) for k, v in table.offline.items()},
                           online={k: np.concatenate([v, nan]) for k, v in table.online.items()})
    cfg = ReportConfig(figure_formats=("png",), figure_dpi=50)
    files = render_report(table, study, tmp_path, cfg, evaluated=evaluated)
    sentence = ("2 models have offline metrics but no outcome (det98, det99): open-loop episodes, in model_metrics "
                "and under 'Offline metrics of every model', not in the correlations.")
    assert files.findings[-1] == sentence
    assert sentence.replace("'", "&#x27;") in files.html.read_text()
    with (tmp_path / "offline_models.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["model"] for r in rows] == list(evaluated.models)
    assert float(rows[-1]["AP"]) == 0.6 and rows[-1]["DS"] in ("", "nan", "NaN")
    assert "offline_models" in files.tables
    # The study itself is untouched: its models are the table's, and without extra models nothing is added.
    plain = render_report(table, study, tmp_path / "plain", cfg, evaluated=table)
    assert "offline_models" not in plain.tables
    assert plain.findings == tuple(findings(study, cfg))


@pytest.mark.parametrize("n", [1, 9, 12])
def test_offline_only_sentence_counts_and_names(n: int) -> None:
    from loopgap.report.findings import offline_only_sentence

    models = [f"m{i}" for i in range(n)]
    text = offline_only_sentence(models)
    assert text.startswith(f"{n} model has" if n == 1 else f"{n} models have")
    assert ("and 4 more" in text) == (n == 12) and ("and 1 more" in text) == (n == 9)
    assert offline_only_sentence([]) == ""
