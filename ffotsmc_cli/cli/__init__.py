"""The ``ffotsmc`` command line: typer commands, thin (parse, load, call, print)."""

from ffotsmc_cli.cli.app import app, main  # noqa: F401
