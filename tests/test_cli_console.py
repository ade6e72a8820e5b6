"""The consoles the commands print through (``cli._common.make_console``)."""

from __future__ import annotations

from loopgap.cli._common import make_console


def test_piped_messages_are_not_folded_at_80_columns(capsys):
    # Regression: `loopgap recompute | cat` folded its summary line after 80 columns ("(metric \nconfig ...)"),
    # rich's width for a non-terminal; a message must stay one line for grep and logs.
    message = "store /a/long/path: 4 episode(s) to compute, 0 up to date, 0 removed (metric config " + "0" * 60
    make_console().print(message)
    make_console(stderr=True).print(message)
    out, err = capsys.readouterr()
    assert out == message + "\n"
    assert err == message + "\n"
