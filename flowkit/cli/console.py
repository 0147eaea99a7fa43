"""Rich consoles for the CLI that stay readable when the output is not a terminal."""

from __future__ import annotations

import os
import sys

from rich.console import Console

REDIRECTED_WIDTH = 200
"""Columns used when the stream is not a terminal and ``COLUMNS`` is unset (logs, CI, pipes): rich's own
default there is 80, which cuts wide tables (``flowkit train``'s validation table, ``flowkit extract``'s stage
table) into ellipses."""


def cli_console(*, stderr: bool = False) -> Console:
    """A console on stdout (or stderr): the terminal's width on a terminal, else ``COLUMNS`` or 200 columns."""
    stream = sys.stderr if stderr else sys.stdout
    is_tty = hasattr(stream, "isatty") and stream.isatty()
    width = None if is_tty or os.environ.get("COLUMNS") else REDIRECTED_WIDTH
    return Console(stderr=stderr, width=width)
