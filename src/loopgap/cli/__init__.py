"""The ``loopgap`` command line.

Each subcommand lives in its own module here and calls exactly one library function, then renders what it
returns. Errors loopgap raises on purpose (:class:`~loopgap.errors.LoopgapError`) are printed on one line and
exit 1; usage errors exit 2 (click's convention); a partial result (for example some logs quarantined) exits 3.
"""

from __future__ import annotations

import sys
import warnings

import click
from click.exceptions import NoArgsIsHelpError

from loopgap import __version__
from loopgap.errors import LoopgapError

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_PARTIAL = 3


class UsageLine(click.UsageError):
    """A usage error shown as one line on stderr (``loopgap: error: simulate: Invalid value for '--routes':
    ...``), the form of every other loopgap error, instead of click's usage block and "Try ... for help" line
    around it. Exits 2, as click's own usage errors do.

    Args:
        error: The usage error click (or a command) raised.
    """

    def __init__(self, error: click.UsageError) -> None:
        super().__init__(error.format_message(), error.ctx)
        self.error = error

    def show(self, file: object = None) -> None:
        """Print the one line on stderr."""
        path = self.ctx.command_path.split(" ", 1)[1] if self.ctx and " " in self.ctx.command_path else ""
        where = f"{path}: " if path else ""
        helped = f"loopgap {path} -h" if path else "loopgap -h"
        click.echo(f"loopgap: error: {where}{self.message.rstrip('.')} (see '{helped}')", err=True)


class _Group(click.Group):
    """A group that turns :class:`LoopgapError` into one line on stderr and its exit code, and shows usage
    errors (bad option values, missing arguments, unknown options) as one line that exits 2."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        try:
            return super().parse_args(ctx, args)
        except (UsageLine, NoArgsIsHelpError):
            raise
        except click.UsageError as exc:
            raise UsageLine(exc) from exc

    def invoke(self, ctx: click.Context) -> object:
        # Warnings (an undefined correlation, say) are facts about the data, not about our code: the user
        # gets each one once, as a line, rather than Python's "file:line: Category:" form.
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", UserWarning)
            try:
                return super().invoke(ctx)
            except (UsageLine, NoArgsIsHelpError):
                # `loopgap config` alone prints its help (click's NoArgsIsHelpError), as `loopgap` does.
                raise
            except click.UsageError as exc:
                raise UsageLine(exc) from exc
            except LoopgapError as exc:
                click.echo(f"loopgap: error: {exc}", err=True)
                ctx.exit(exc.exit_code)
            finally:
                seen: set[str] = set()
                for w in caught:
                    text = str(w.message)
                    if issubclass(w.category, UserWarning) and text not in seen:
                        seen.add(text)
                        click.echo(f"loopgap: warning: {text}", err=True)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="loopgap")
@click.option(
    "--config",
    "config_path",
    # Checked here, so that a missing file is a usage error naming --config (exit 2); a file that exists but
    # cannot be read or parsed is a ConfigError (exit 1) when a command loads it.
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="Configuration file (default: ./loopgap.toml if present, else the study's defaults).",
)
@click.pass_context
def cli(ctx: click.Context, config_path: str | None) -> None:
    """loopgap: which offline 3D-detection metric predicts closed-loop driving?

    Record closed-loop episodes as MCAP logs, ingest them into a Parquet store, compute offline
    detection metrics (KITTI AP/AOS, nuScenes NDS and its TP errors, inverse-distance variants,
    planner ADE/FDE), and correlate them with driving outcomes (driving score, collisions).

    \b
    Example:
      loopgap demo                      # simulate a small study end to end
      loopgap validate runs/*.mcap      # check logs against the episode-log contract
      loopgap config show               # effective configuration and where each value came from
    """
    ctx.ensure_object(dict)
    ctx.obj["config_path"] = config_path


def _register() -> None:
    from loopgap.cli import config, demo, eval, ingest, query, recompute, report, schema, simulate, status, validate
    from loopgap.cli import schedule as schedule_  # a line of its own: the one above is at 120 columns

    for module in (demo, simulate, validate, ingest, recompute, schedule_, query, report, eval, schema, status, config):
        cli.add_command(module.command)


_register()


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``loopgap`` console script."""
    try:
        cli.main(args=argv, prog_name="loopgap", standalone_mode=True)
    except SystemExit as exc:
        code = exc.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
