"""``ffotsmc sweep SWEEP.toml --out RESULTS.sqlite`` and ``ffotsmc sweep report RESULTS.sqlite``."""

from __future__ import annotations

import signal
from pathlib import Path

import typer
from typer.core import TyperGroup

from ffotsmc_cli.cli.common import EXIT_BAD_INPUT, EXIT_INTERRUPTED, EXIT_RUN_FAILED, check_scheduler, fail


class _RunByDefault(TyperGroup):
    """``sweep FILE ...`` means ``sweep run FILE ...``; ``sweep report ...`` is the report."""

    def resolve_command(self, ctx, args):  # noqa: ANN001, ANN201
        if args and args[0] not in self.commands and not args[0].startswith("-"):
            args = ["run", *args]
        return super().resolve_command(ctx, args)


sweep_app = typer.Typer(
    cls=_RunByDefault,
    help="Grids and Monte-Carlo robustness over a base config, paired across variants "
    "(`ffotsmc sweep SWEEP.toml --out R.sqlite`, then `ffotsmc sweep report R.sqlite`).",
    no_args_is_help=True,
    rich_markup_mode=None,
    context_settings={"help_option_names": ["-h", "--help"]},
)


@sweep_app.command("run")
def sweep_run(
    sweep_file: str = typer.Argument(
        ..., metavar="SWEEP", help="Sweep file (or built-in name, e.g. sweeps/siso-montecarlo)."
    ),
    out: Path = typer.Option(
        ..., "--out", "-o", metavar="PATH", help="Results file (SQLite); never replaced unless --force."
    ),
    jobs: int | None = typer.Option(
        None,
        "--jobs",
        "-j",
        min=1,
        metavar="INT",
        help="Local worker processes (default: cores; at most 4 per core; never more than runs).",
    ),
    scheduler: str | None = typer.Option(
        None,
        "--scheduler",
        metavar="TEXT",
        help="Run on a Dask cluster: tcp://HOST:8786 of a running `dask scheduler`.",
    ),
    keep_logs: Path | None = typer.Option(
        None, "--keep-logs", metavar="PATH", help="Keep every run's MCAP log in this folder."
    ),
    resume: bool = typer.Option(
        False, "--resume", help="Continue the sweep in --out: run only what has no row yet."
    ),
    force: bool = typer.Option(False, "--force", help="Replace --out if it exists."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
    batch: int | None = typer.Option(
        None,
        "--batch",
        min=1,
        metavar="INT",
        help="MuJoCo base configs: runs per batch, one batch per worker (default: the runs shared "
        "among the workers, at most 20 a batch; 1: one run at a time).",
    ),
) -> None:
    """Run every point of a sweep for every variant; one row per run in --out."""
    from ffotsmc_cli.config import ConfigError
    from ffotsmc_cli.config.builtin import resolve_config
    from ffotsmc_cli.sweep import load_sweep, run_sweep
    from ffotsmc_cli.sweep.runner import check_jobs

    if resume and force:
        raise fail("--resume and --force: choose one")
    if scheduler is not None and jobs is not None:
        raise fail("--jobs is for the local pool; a Dask cluster has its own workers")
    check_scheduler(scheduler)
    try:
        check_jobs(jobs)
        sweep = load_sweep(resolve_config(sweep_file))
        outcome = run_sweep(
            sweep,
            out,
            jobs=jobs,
            scheduler=scheduler,
            keep_logs=keep_logs,
            resume=resume,
            force=force,
            progress=None if not quiet else False,
            batch=batch,
        )
    except ConfigError as exc:
        raise fail(str(exc)) from None
    except FileExistsError as exc:
        raise fail(
            f"--out: {exc.filename} exists; give --resume to continue it or --force to replace it"
        ) from None
    except OSError as exc:
        raise fail(f"--out: {exc}", EXIT_RUN_FAILED) from None
    counts = ", ".join(f"{k} {v}" for k, v in sorted(outcome.counts.items())) or "none"
    typer.echo(
        f"sweep      {sweep.name}: {sweep.n_points} points x {len(sweep.variants)} variants"
        f" = {outcome.total} runs"
    )
    typer.echo(f"this call  {outcome.ran} runs ({counts}) in {outcome.wall_s:.1f} s")
    if outcome.already_done:
        typer.echo(f"resumed    {outcome.already_done} runs were already done")
    typer.echo(f"results    {out}  (ffotsmc sweep report {out})")
    if outcome.stopped_by is not None:
        left = outcome.total - outcome.already_done - outcome.ran
        typer.echo(f"interrupted: {left} runs left; continue with --resume", err=True)
        raise typer.Exit(
            EXIT_INTERRUPTED if outcome.stopped_by == signal.SIGINT else 128 + outcome.stopped_by
        )
    if outcome.lost:
        left = outcome.total - outcome.already_done - outcome.ran
        raise fail(f"{outcome.lost}; {left} runs not run, continue with --resume", EXIT_RUN_FAILED)
    broken = sum(outcome.counts.get(s, 0) for s in ("crashed", "failed"))
    if broken:
        what = "every run" if broken == outcome.ran else f"{broken} of {outcome.ran} runs"
        raise fail(
            f"{what} crashed or could not be run; the reasons are in {out} (table runs, column reason)",
            EXIT_RUN_FAILED,
        )


@sweep_app.command("report")
def sweep_report(
    results: Path = typer.Argument(..., metavar="RESULTS", help="A results file written by `ffotsmc sweep`."),
    fmt: str = typer.Option("table", "--format", metavar="TEXT", help="table | markdown | csv | json"),
    out: Path | None = typer.Option(None, "--out", metavar="PATH", help="Write the report to this file."),
    plot: Path | None = typer.Option(
        None, "--plot", metavar="PATH", help="Also draw the distributions (or a 2-D grid's maps) to this PNG."
    ),
    row: str | None = typer.Option(
        None, "--row", metavar="TEXT", help="Plot one row (joint1, x, ...) instead of all."
    ),
    force: bool = typer.Option(False, "--force", help="Replace the --plot picture if it exists."),
    metric: str = typer.Option(
        "mae",
        "--metric",
        metavar="TEXT",
        help="The quantity to report: mae, peak, or a metric the sweep recorded ([sweep] metrics).",
    ),
    versus: str | None = typer.Option(
        None,
        "--versus",
        metavar="TEXT",
        help="With --plot: every run as a point, this quantity (x) against --metric (y), "
        "e.g. --metric chattering --versus mae.",
    ),
) -> None:
    """Medians with bootstrap intervals, paired win rates and ratios, and where the paper's ranking holds."""
    from ffotsmc_cli.config import ConfigError
    from ffotsmc_cli.sweep.report import build_report, plot_report, plot_versus, render_report
    from ffotsmc_cli.sweep.store import ResultStore

    if fmt not in ("table", "markdown", "csv", "json"):
        raise fail(f"--format: expected table, markdown, csv or json, got {fmt!r}")
    if versus is not None and plot is None:
        raise fail("--versus: draws a plot; give --plot FILE.png")
    try:
        store = ResultStore.open_existing(results)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    try:
        try:
            rep = build_report(store, metric)
            text = render_report(rep, fmt)
        except (ValueError, KeyError, TypeError, AttributeError, IndexError) as exc:
            if isinstance(exc, ValueError) and str(exc).startswith("--metric"):
                raise fail(str(exc)) from None
            # JSON of the file's own tables that is not what the sweep wrote (edited, damaged)
            why = " ".join(str(exc).split())[:120]
            what = f"{type(exc).__name__}: {why}"
            raise fail(f"{results}: a results file with damaged contents ({what})") from None
        if out is None:
            typer.echo(text, nl=False)
        else:
            try:
                with open(out, "x", encoding="utf-8") as f:
                    f.write(text)
            except FileExistsError:
                raise fail(f"--out: {out} exists") from None
            except OSError as exc:
                raise fail(f"--out: {exc}", EXIT_RUN_FAILED) from None
            typer.echo(f"wrote {out}")
        if plot is not None:
            if plot.is_dir():
                raise fail(f"--plot: {plot} is a folder")
            if plot.exists() and not force:
                raise fail(f"--plot: {plot} exists; give --force to replace it")
            try:
                if versus is not None:
                    plot_versus(store, plot, metric, versus, row, force)
                else:
                    plot_report(store, plot, row, force, metric)
            except FileExistsError:
                raise fail(f"--plot: {plot} exists; give --force to replace it") from None
            except ValueError as exc:
                raise fail(str(exc), EXIT_BAD_INPUT) from None
            except OSError as exc:
                raise fail(f"--plot: {exc}", EXIT_RUN_FAILED) from None
            typer.echo(f"wrote {plot}")
    finally:
        store.close()


def register(app: typer.Typer) -> None:
    app.add_typer(sweep_app, name="sweep")
