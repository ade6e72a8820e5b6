"""``loopgap validate``: check logs against the episode-log contract."""

from __future__ import annotations

import json

import click
from rich.markup import escape
from rich.text import Text

from loopgap.cli._common import loaded_config, make_console
from loopgap.logs.validate import FileReport, validate_paths


def _one_line(text: str) -> str:
    return " ".join(str(text).split("\n"))


def report_lines(r: FileReport) -> list[Text]:
    """One file's lines: ``ok``/``FAIL`` with its model, route and counts, then one line per error and per
    warning, each starting with the file's path (``runs/a.mcap: error: missing outcome``), as a compiler
    writes them, so that ``grep error:`` or an editor's error list names the file of every line."""
    who = f" ({r.model}, {r.route_id})" if r.model is not None else ""
    head = Text.assemble(("ok  " if r.ok else "FAIL", "green" if r.ok else "red"),
                         f"  {r.path}{who}: {r.frames} frames, {r.messages} messages")
    lines = [head]
    lines += [Text.assemble(f"{r.path}: ", ("error", "red"), f": {_one_line(e)}") for e in r.errors]
    lines += [Text.assemble(f"{r.path}: ", ("warning", "yellow"), f": {_one_line(w)}") for w in r.warnings]
    return lines


@click.command(name="validate")
@click.argument("paths", nargs=-1, required=True, type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object per file (a JSON list).")
@click.option("--quiet", "-q", is_flag=True, help="Print only the files with errors.")
@click.pass_context
def command(ctx: click.Context, paths: tuple[str, ...], as_json: bool, quiet: bool) -> None:
    """Check episode logs against the contract, in the spirit of `mcap doctor`.

    PATHS are MCAP files or directories (searched recursively for *.mcap). Per file it reports
    missing required topics, unknown schema versions, non-monotonic frame indices, NaNs, impossible
    boxes, unknown classes, a missing outcome, and truncation. A chunk may declare at most [ingest]
    max_chunk_uncompressed_mb (and max_chunk_ratio times its file's size) uncompressed, as in ingest.
    Exits 1 when any file has an error (a named pipe or device among them), else 3 when a directory
    could not be read.

    \b
    Example:
      loopgap validate runs/                 # every log below runs/
      loopgap validate ep.mcap --json | jq '.[0].errors'
    """
    run = validate_paths(list(paths), loaded_config(ctx).config.ingest)
    reports = run.files
    for line in run.unreadable:
        make_console(stderr=True).print(f"[yellow]unreadable[/yellow] {escape(line)}", soft_wrap=True)
    if as_json:
        click.echo(json.dumps([r.to_dict() for r in reports], indent=2))
    else:
        console = make_console()
        for r in reports:
            if r.ok and quiet:
                continue
            for text in report_lines(r):
                console.print(text)
        bad = sum(not r.ok for r in reports)
        console.print(f"{len(reports) - bad} of {len(reports)} files valid")
    ctx.exit(run.exit_code)
