"""The CLI's consoles keep wide tables whole when the output is redirected."""

from flowkit.cli.console import REDIRECTED_WIDTH, cli_console


def test_redirected_console_is_wide_unless_columns_is_set(monkeypatch):
    monkeypatch.delenv("COLUMNS", raising=False)
    assert cli_console().width == REDIRECTED_WIDTH  # pytest captures stdout: not a terminal
    monkeypatch.setenv("COLUMNS", "97")
    assert cli_console().width == 97
