"""Render the topic and field tables of ``docs/log-format.md`` from the contract, so the two cannot drift."""

from __future__ import annotations

from loopgap.logs.contract import TOPICS

BEGIN = "<!-- BEGIN GENERATED: topics (python -m loopgap.logs.docs) -->"
END = "<!-- END GENERATED: topics -->"


def render_topic_tables() -> str:
    """Markdown: an overview table of the topics, then one field table per topic."""
    lines = [BEGIN, "", "| topic | schema | version | written | required | content |", "|---|---|---|---|---|---|"]
    for t in TOPICS:
        lines.append(f"| `{t.topic}` | `{t.schema_name}` | {t.version} | {t.per} | "
                     f"{'yes' if t.required else 'no'} | {t.doc} |")
    for t in TOPICS:
        lines += ["", f"### `{t.topic}` (`{t.schema_name}` v{t.version})", "", t.doc, "",
                  "| field | kind | type | unit | frame | description |", "|---|---|---|---|---|---|"]
        for f in t.fields:
            kind = "column" if f.column else "scalar"
            dtype = f.dtype + (" or null" if f.nullable else "")
            lines.append(f"| `{f.name}` | {kind} | {dtype} | {f.unit or '-'} | {f.frame or '-'} | {f.doc} |")
    lines += ["", END]
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover
    print(render_topic_tables())
