"""``ffotsmc export LOG.mcap --format csv|mat --out FILE`` (registered by ``cli/app.py``).

Every failure a user can cause (a missing or foreign log, an existing ``--out``
without ``--force``, a directory or FIFO as ``--out``, an unwritable folder) is one
``error:`` line and exit code 2; a damaged or truncated log is exported as far as
it is intact, with a ``warning:`` line saying what is missing.
"""

from __future__ import annotations

import os
from pathlib import Path

import typer

from ffotsmc_cli.cli.common import fail as _fail


def export_command(
    log: Path = typer.Argument(..., help="A run log (.mcap) written by ffotsmc run."),
    fmt: str | None = typer.Option(None, "--format", help="csv | mat (default: --out's suffix, else csv)."),
    out: Path | None = typer.Option(None, "--out", help="File to write (default: LOG with .csv or .mat)."),
    force: bool = typer.Option(False, "--force", help="Replace --out if it exists."),
) -> None:
    """Every per-tick signal of a log: CSV (one column per joint, units in the names) or MATLAB .mat
    (one N x n matrix per signal, its columns the joints)."""
    from ffotsmc_cli.analysis.export import ExportError, export
    from ffotsmc_cli.logs import LogError

    if fmt is None:
        suffix = out.suffix.lower().lstrip(".") if out is not None else ""
        fmt = suffix if suffix in ("csv", "mat") else "csv"
    fmt = fmt.lower()
    if fmt not in ("csv", "mat"):
        raise _fail(f"--format: expected csv or mat, got {fmt!r}")
    target = out if out is not None else log.with_suffix(f".{fmt}")
    if _same_file(target, log):
        raise _fail(f"--out: {target} is the log itself; exporting would replace it (even with --force)")
    try:
        samples, missing = export(log, target, fmt, force=force)
    except (ExportError, LogError) as exc:
        raise _fail(str(exc)) from None
    if missing:
        typer.echo(f"warning: {log}: {missing}; exported the {samples} intact samples", err=True)
    typer.echo(f"wrote {target} ({samples} samples, {fmt})")


def _same_file(a: Path, b: Path) -> bool:
    """Whether ``a`` and ``b`` are one file (the same path, a link to it, a hard link)."""
    try:
        return a.resolve() == b.resolve() or os.path.samefile(a, b)
    except OSError:
        return False


def register(app: typer.Typer) -> None:
    app.command("export")(export_command)
