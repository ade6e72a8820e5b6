"""The self-contained HTML report page: every table, every figure (embedded PNG) and the findings."""

from __future__ import annotations

import base64
import html
from collections.abc import Sequence
from dataclasses import dataclass

from loopgap import __version__
from loopgap.pipeline.correlations import ExcludedEpisode
from loopgap.report.findings import exclusion_sentence
from loopgap.report.tables import excluded_table
from loopgap.tabular import TABLE_CSS, TableSpec, to_html

PAGE_CSS = (
    TABLE_CSS
    + """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; color: #222; margin: 0; }
main { max-width: 72em; margin: 0 auto; padding: 1.5em 2em 4em; line-height: 1.45; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; } h2 { margin-top: 1.8em; border-bottom: 1px solid #ccc; }
p.meta { color: #666; font-size: 0.9em; margin-top: 0; }
p.findings { background: #f5f8fb; border-left: 4px solid #0072B2; padding: 0.8em 1em; }
figure { margin: 1.2em 0; } figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { color: #555; font-size: 0.88em; max-width: 60em; }
details { margin: 0.8em 0; } summary { cursor: pointer; font-weight: 600; }
.scroll { overflow-x: auto; }
p.stale { background: #fff4e5; border-left: 4px solid #E69F00; padding: 0.8em 1em; }
"""
)


#: The banner's first words when the store is not recomputed (the report, the terminal and stderr say it).
STALE_HEADLINE = "Not up to date: the store changed since the last `loopgap recompute`; run it, then this report again."


@dataclass(frozen=True)
class EmbeddedFigure:
    """A figure for the page.

    Attributes:
        key: Anchor id.
        png: The PNG bytes.
        caption: Caption text.
    """

    key: str
    png: bytes
    caption: str


def _figure_html(f: EmbeddedFigure) -> str:
    data = base64.b64encode(f.png).decode("ascii")
    cap = html.escape(f.caption)
    return (
        f'<figure id="fig-{html.escape(f.key)}"><img alt="{cap}" src="data:image/png;base64,{data}">'
        f"<figcaption>{cap}</figcaption></figure>"
    )


def _figures_section(figures: Sequence[EmbeddedFigure]) -> str:
    if not figures:
        return ""
    return '<section id="figures"><h2>Figures</h2>' + "".join(_figure_html(f) for f in figures) + "</section>"


#: Past this many excluded episodes their list is collapsed (an open-loop store lists every episode).
OPEN_EXCLUDED = 20


def _excluded_html(excluded: Sequence[ExcludedEpisode]) -> str:
    out = f"<p>{html.escape(exclusion_sentence(excluded))}</p>"
    if excluded:
        body = f'<div class="scroll">{to_html(excluded_table(excluded), caption=False)}</div>'
        if len(excluded) > OPEN_EXCLUDED:
            body = f"<details><summary>The {len(excluded)} episodes</summary>{body}</details>"
        out += body
    return out


def render_page(
    *,
    title: str,
    meta: str,
    findings: Sequence[str],
    main_tables: Sequence[TableSpec],
    figures: Sequence[EmbeddedFigure],
    detail_tables: Sequence[TableSpec],
    excluded: Sequence[ExcludedEpisode],
    notes: Sequence[str],
    stale: Sequence[str] = (),
    findings_title: str = "Findings",
) -> str:
    """Assemble the report page.

    Args:
        title: Page heading.
        meta: One line under the heading (models, method, bootstrap settings).
        findings: Sentences of the findings paragraph.
        main_tables: Tables shown open, in order (Table 1 first).
        figures: Figures, embedded as base64 PNG.
        detail_tables: Long tables, each inside a collapsed ``<details>``.
        excluded: Episodes left out of the correlations.
        notes: Paragraphs of the "how to read" section.
        stale: What the store's recompute plan says is out of date (a banner above the findings).
        findings_title: The heading of the findings paragraph.

    Returns:
        The HTML document (no external resources).
    """
    esc = html.escape
    parts = [
        '<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{esc(title)}</title><style>{PAGE_CSS}</style></head><body><main>",
        f'<h1>{esc(title)}</h1><p class="meta">{esc(meta)} · loopgap {esc(__version__)}</p>',
        *([f'<p class="stale" role="alert"><strong>{esc(STALE_HEADLINE)}</strong> '
           f'{esc("; ".join(stale))}.</p>'] if stale else []),
        f'<section id="findings"><h2>{esc(findings_title)}</h2>',
        f'<p class="findings">{esc(" ".join(findings))}</p></section>',
    ]
    for k, t in enumerate(main_tables):
        if k == 1:
            parts.append(_figures_section(figures))
        body = to_html(t, caption=False)
        parts.append(
            f'<section id="sec-{esc(t.name)}"><h2>{esc(t.title)}</h2><div class="scroll">{body}</div></section>'
        )
    if len(main_tables) <= 1:
        parts.append(_figures_section(figures))
    if detail_tables:
        parts.append('<section id="details"><h2>All numbers</h2>')
        for t in detail_tables:
            body = to_html(t, caption=False)
            parts.append(
                f'<details id="det-{esc(t.name)}"><summary>{esc(t.title)}</summary>'
                f'<div class="scroll">{body}</div></details>'
            )
        parts.append("</section>")
    parts.append(f'<section id="excluded"><h2>Excluded episodes</h2>{_excluded_html(excluded)}</section>')
    parts.append('<section id="reading"><h2>How to read this report</h2>')
    parts.extend(f"<p>{esc(n)}</p>" for n in notes)
    parts.append("</section></main></body></html>\n")
    return "".join(parts)
