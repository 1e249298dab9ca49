"""``ffotsmc reproduce [--quick] --out DIR`` and ``ffotsmc report INPUTS... --out DIR``."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

import typer

from ffotsmc_cli.cli.common import EXIT_INTERRUPTED, EXIT_RUN_FAILED, fail


def _check_new_folder(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise fail(f"--out: {out} is not a folder")
    if out.is_dir() and any(out.iterdir()):
        raise fail(f"--out: {out} is not empty; give a new or empty folder")


def _options_of(ctx: typer.Context, command: str) -> set[str]:
    """The options of another command of this command line (``--repeats`` of compare)."""
    root = ctx.find_root()
    get = getattr(root.command, "get_command", None)
    cmd = get(root, command) if get is not None else None
    return {opt for p in (cmd.params if cmd is not None else []) for opt in p.opts}


def reproduce(
    ctx: typer.Context,
    out: Path = typer.Option(
        ..., "--out", "-o", help="A new (or empty) folder for the report and every file."
    ),
    quick: bool = typer.Option(
        False, "--quick", help="Every step with small budgets and short runs (minutes on two cores)."
    ),
    only: str | None = typer.Option(
        None, "--only", help="A comma list of section keys to run (siso-fig3, table2-pybullet, ...)."
    ),
    jobs: int | None = typer.Option(
        None, "--jobs", "-j", min=1, help="Parallel runs per step (default: cores)."
    ),
) -> None:
    """Run the paper's evaluation end to end; write DIR/report.html (self-contained) and DIR/report.md.

    Sections: the SISO case and Fig. 3, Table 2 and Fig. 6 on PyBullet and on MuJoCo,
    the three shipped sweeps, and each controller tuned with the same budget. Every
    table and figure comes after the ffotsmc command that made it. Ctrl-C stops the
    running step and leaves the report of what finished.
    """
    from ffotsmc_cli.report.context import cores
    from ffotsmc_cli.report.plan import evaluation
    from ffotsmc_cli.report.runner import reproduce as run

    _check_new_folder(out)
    n = jobs or cores()
    plans = evaluation(quick, n, repeats="--repeats" in _options_of(ctx, "compare"))
    if only is not None:
        keys = [k.strip() for k in only.split(",") if k.strip()]
        known = [p.key for p in plans]
        unknown = [k for k in keys if k not in known]
        if unknown or not keys:
            raise fail(
                f"--only: unknown section {', '.join(unknown) or '(none)'}; "
                f"expected some of {', '.join(known)}"
            )
        plans = [p for p in plans if p.key in keys]
    command = "ffotsmc " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    try:
        rep = run(plans, out, quick=quick, command=command)
    except OSError as exc:
        raise fail(f"--out: {exc}", EXIT_RUN_FAILED) from None
    typer.echo(f"report     {out / 'report.html'}")
    typer.echo(f"           {out / 'report.md'}")
    typer.echo(f"ended      {rep.ending} in {rep.wall_s:.1f} s")
    if rep.ending.startswith("interrupted"):
        raise typer.Exit(143 if "SIGTERM" in rep.ending else EXIT_INTERRUPTED)
    if rep.ending != "completed":
        raise typer.Exit(EXIT_RUN_FAILED)


def report(
    inputs: list[str] = typer.Argument(
        ...,
        help="Logs (.mcap) or folders of them, sweep results (.sqlite), tuning folders, a reproduce folder.",
    ),
    out: Path = typer.Option(
        ..., "--out", "-o", help="A new (or empty) folder for report.html and report.md."
    ),
) -> None:
    """The report of existing logs and sweep/tune results, without rerunning anything."""
    from ffotsmc_cli.report.inputs import InputError, build, classify

    _check_new_folder(out)
    try:
        classify(inputs)  # every input checked before anything is written
    except InputError as exc:
        raise fail(str(exc)) from None
    command = "ffotsmc " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    try:
        rep = build(inputs, out, command)
    except InputError as exc:
        raise fail(str(exc)) from None
    except OSError as exc:
        raise fail(f"--out: {exc}", EXIT_RUN_FAILED) from None
    typer.echo(f"report     {out / 'report.html'}")
    typer.echo(f"           {out / 'report.md'}")
    typer.echo(f"sections   {len(rep.sections)} ({rep.ending})")


def register(app: typer.Typer) -> None:
    app.command("reproduce")(reproduce)
    app.command("report")(report)
