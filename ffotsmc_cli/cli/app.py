"""The ``ffotsmc`` command line. Thin: parse, load, call the library, print."""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from ffotsmc_cli import __version__
from ffotsmc_cli.cli.common import EXIT_BAD_INPUT, EXIT_RUN_FAILED, SET_HELP, OneLineGroup, checked_paths
from ffotsmc_cli.cli.common import fail as _fail
from ffotsmc_cli.cli.common import load as _load
from ffotsmc_cli.cli.common import with_path as _with_path
from ffotsmc_cli.cli import view as _view

app = typer.Typer(
    name="ffotsmc",
    cls=OneLineGroup,
    help="Run, log and compare the paper's SPO sliding-mode controllers at 2 ms.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    # Plain help: docstrings show [plant.emulate] and the like literally, not as markup.
    rich_markup_mode=None,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _variants_arg(spec: str | None, exp) -> list[str]:  # noqa: ANN001
    """The controllers of ``--variants`` for ``exp`` (``run/controllers.py``), or one line and exit 2."""
    from ffotsmc_cli.config import ConfigError
    from ffotsmc_cli.run.controllers import variant_list

    try:
        return variant_list(spec, exp)
    except ConfigError as exc:
        raise _fail(f"--variants: {exc}") from None


def _print_summary(res) -> None:  # noqa: ANN001
    typer.echo(f"run        {res.name} ({res.variant})")
    typer.echo(f"status     {res.status}{': ' + res.reason if res.reason else ''}")
    typer.echo(f"samples    {res.samples} of {res.planned_samples} at h = {res.h * 1e3:g} ms")
    typer.echo(f"duration   {res.duration_s:.3f} s of control time")
    typer.echo(f"wall time  {res.wall_s:.3f} s (real-time factor {res.real_time_factor:.1f}x)")
    for row, v in res.mae.items():
        unit = "mm" if row in ("x", "y", "z") else "deg"
        typer.echo(f"MAE {row:7s}{v:.6g} {unit}")
    for key, v in res.timing.items():
        typer.echo(f"timing {key:20s}{v:.6g}")
    typer.echo(f"log        {res.log_path}")


@app.command()
def run(
    config: str | None = typer.Argument(
        None, help="Experiment TOML file or built-in config name (default: the built-in default)."
    ),
    log: Path | None = typer.Option(None, "--log", help="Write the MCAP log here."),
    variant: str | None = typer.Option(None, "--variant", help=(
            "Run this controller instead of the config's own: SMCSPO, TSMCSPO, FOSMCSPO, "
            "FOTSMCSPO, FFOTSMCSPO, a NAME of the config's [controller.orders.NAME] "
            "(`ffotsmc validate` lists them), PID or ADRC."
        ),),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
    dry_run: bool = typer.Option(
        False, "--dry-run", help="Hardware only: read feedback and compute, never send commands."
    ),
    gui: bool = typer.Option(False, "--gui", help="PyBullet only: open the GUI (needs a display)."),
    force: bool = typer.Option(False, "--force", help="Replace the --log file if it exists."),
    sets: list[str] = typer.Option([], "--set", help=SET_HELP),
    # The live view (cli/view.py), shared with compare.
    spawn: bool = _view.LIVE_SPAWN,
    connect: str | None = _view.LIVE_CONNECT,
    serve: bool = _view.LIVE_SERVE,
    save: Path | None = _view.LIVE_SAVE,
    view_rate: float = _view.LIVE_RATE,
    grpc_port: int = _view.LIVE_GRPC_PORT,
    web_port: int = _view.LIVE_WEB_PORT,
    foxglove: bool = _view.LIVE_FOXGLOVE,
    foxglove_port: int = _view.LIVE_FOXGLOVE_PORT,
    from_log: Path | None = typer.Option(
        None, "--from-log", help="Rerun the run of this log: its config, input files and variant."
    ),
) -> None:
    """Run one experiment and record every tick to an MCAP file (and watch it live: Rerun, Foxglove)."""
    import shutil
    import tempfile

    if log is not None and log.is_dir():
        raise _fail(f"--log: {log} is a folder; give the log file's name (e.g. {log / 'run.mcap'})")
    inputs_dir = None
    if from_log is not None:
        if config is not None:
            raise _fail("--from-log: give the log or a config, not both")
        inputs_dir = Path(tempfile.mkdtemp(prefix="ffotsmc-from-log-"))
        try:
            path, exp, text, logged_variant = _load_from_log(from_log, sets, inputs_dir)
        except BaseException:
            shutil.rmtree(inputs_dir, ignore_errors=True)
            raise
        variant = variant if variant is not None else logged_variant
    else:
        path, exp, text = _load(config, sets)
    try:
        live = (spawn, connect, serve, save, view_rate, grpc_port, web_port, foxglove, foxglove_port)
        _run_loaded(path, exp, text, variant, log, quiet, dry_run, gui, force, live)
    finally:
        if inputs_dir is not None:
            shutil.rmtree(inputs_dir, ignore_errors=True)


def _load_from_log(log_path: Path, sets: list[str], folder: Path):  # noqa: ANN202
    """A logged run's config with its inputs restored (run/inputs.py), and its variant."""
    from ffotsmc_cli.config import ConfigError
    from ffotsmc_cli.config.experiment import parse_experiment
    from ffotsmc_cli.config.overrides import apply_overrides, effective_text, parse_overrides
    from ffotsmc_cli.logs import LogError, read_log
    from ffotsmc_cli.run.inputs import config_from_log

    try:
        logged = read_log(log_path)
        data, notes = config_from_log(logged, folder)
        overrides = parse_overrides(sets)
        data = apply_overrides(data, overrides)
        exp = parse_experiment(data, f"{log_path} (its config.toml)", folder)
    except (LogError, ConfigError) as exc:
        raise _fail(str(exc)) from None
    for note in notes:
        typer.echo(f"note: {note}", err=True)
    _say_provenance_differences(logged)
    source = f"the log {log_path}"
    text = effective_text(data, overrides, source) if overrides else logged.config_text or ""
    return log_path, exp, text, logged.meta.get("variant")


def _say_provenance_differences(logged) -> None:  # noqa: ANN001
    """Before a rerun: one line on stderr per way this machine differs from the one
    that recorded the log (CPU, its flags, BLAS, library versions; logs/provenance.py)."""
    import json

    from ffotsmc_cli.analysis.info import printable
    from ffotsmc_cli.logs.provenance import provenance_differences

    raw = logged.meta.get("provenance")
    if raw is None:
        typer.echo("note: the log does not record the machine it ran on", err=True)
        return
    try:
        recorded = json.loads(raw)
    except ValueError:
        recorded = None
    if not isinstance(recorded, dict):
        typer.echo("note: the log's machine record is not readable", err=True)
        return
    for line in provenance_differences(recorded):
        typer.echo(f"machine differs: {printable(line)}", err=True)


def _check_log_place(log: Path | None, log_dir: str) -> None:
    """Where the log goes, before the run: the option or config key at fault named."""
    from ffotsmc_cli.files import folder_problem

    option, folder = ("--log", log.parent) if log is not None else ("log.dir", Path(log_dir))
    if folder.exists() and not folder.is_dir():
        where = " (the config's [log] dir)" if log is None else ""
        raise _fail(f"{option}: {folder} is not a folder{where}")
    problem = folder_problem(folder)
    if problem is not None:
        raise _fail(f"{option}: {folder}: {problem}")


def _run_loaded(path, exp, text, variant, log, quiet, dry_run, gui, force, live_options) -> None:  # noqa: ANN001, PLR0913
    from ffotsmc_cli.config import ConfigError
    from ffotsmc_cli.run import run_experiment
    from ffotsmc_cli.run.controllers import resolve

    if variant is not None:
        try:
            variant = resolve(exp, variant)[1]
        except ConfigError as exc:
            raise _fail(f"--variant: {exc}") from None
    _check_log_place(log, exp.log.dir)
    if gui:
        if exp.plant.type != "pybullet":
            raise _fail('--gui: only for plant.type = "pybullet"')
        exp = exp.model_copy(update={"plant": exp.plant.model_copy(update={"gui": True})})
    live = _view.live_setup(*live_options)
    try:
        res = live.call(
            run_experiment,
            exp,
            text,
            variant=variant,
            log_path=log,
            dry_run=dry_run,
            progress=None if not quiet else False,
            config_label=str(path),
            overwrite=force,
        )
    except ConfigError as exc:
        raise _fail(_with_path(path, exc)) from None
    except FileExistsError as exc:
        raise _fail(f"--log: {exc.filename} exists; give --force to replace it") from None
    except OSError as exc:
        raise _fail(f"cannot write log: {exc}", EXIT_RUN_FAILED) from None
    _print_summary(res)
    live.serve_until_stopped()
    if res.status == "diverged":
        typer.echo(f"error: run diverged: {res.reason}; log valid up to there: {res.log_path}", err=True)
        raise typer.Exit(EXIT_RUN_FAILED)
    if res.status == "safety_stop":
        typer.echo(f"error: safety stop: {res.reason}; log: {res.log_path}", err=True)
        raise typer.Exit(EXIT_RUN_FAILED)
    if res.status == "interrupted":
        raise typer.Exit(130)


@app.command()
def compare(
    inputs: list[str] = typer.Argument(
        ...,
        help="One experiment config, several (one column each, by variant), finished .mcap logs, "
        "or the log folder of a finished compare --repeats.",
    ),
    variants: str | None = typer.Option(
        None,
        "--variants",
        help="'all' (the paper's five) or a comma list of variants and baselines (PID, ADRC); "
        "default: all, or the config's own controller if it is not a sliding-mode one. Configs only.",
    ),
    fmt: str = typer.Option("table", "--format", help="table | markdown | csv | json"),
    out: Path | None = typer.Option(None, "--out", help="Write the table to this file."),
    log_dir: Path | None = typer.Option(None, "--log-dir", help="Folder for the runs' logs."),
    jobs: int | None = typer.Option(None, "--jobs", "-j", min=1, help="Parallel runs (default: cores)."),
    plot: Path | None = typer.Option(
        None, "--plot", help="Also draw the tracking errors over time to this PNG (Fig. 6 style)."
    ),
    sets: list[str] = typer.Option([], "--set", help=SET_HELP + " Configs only."),
    # The live view (cli/view.py), shared with run; configs only.
    spawn: bool = _view.LIVE_SPAWN,
    connect: str | None = _view.LIVE_CONNECT,
    serve: bool = _view.LIVE_SERVE,
    save: Path | None = _view.LIVE_SAVE,
    view_rate: float = _view.LIVE_RATE,
    grpc_port: int = _view.LIVE_GRPC_PORT,
    web_port: int = _view.LIVE_WEB_PORT,
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress on stderr."),
    batch: bool | None = typer.Option(
        None,
        "--batch/--no-batch",
        help="MuJoCo configs: the variants shared among the --jobs worker processes, each running its "
        "share as one mujoco.batch (the default there; the same logs and numbers); --no-batch: a "
        "process per run.",
    ),
    metrics: str = typer.Option(
        "mae",
        "--metrics",
        help="Comma list of mae, peak, chattering, chattering_hf, effort, settling, rise, or 'all' "
        "(chattering: both chattering measures; settling: settling and rise time). See docs/metrics.md.",
    ),
    band: float = typer.Option(
        0.02, "--band", help="Settling band, a share of the initial error or step (0.02 = 2 %)."
    ),
    hf_cutoff: float = typer.Option(
        20.0, "--hf-cutoff", help="Hz above which torque power counts as chattering (chattering_hf)."
    ),
    repeats: int | None = typer.Option(
        None,
        "--repeats",
        help="Run every variant N times, each repeat from a start within one encoder count of the "
        "config's (the same for every variant): per cell the median and its 95 % interval, per row "
        "how often each variant is best and the paper's order holds. One config only.",
    ),
    repeat_seed: int = typer.Option(0, "--repeat-seed", help="Seed of the repeats' starts."),
) -> None:
    """MAE table (eq. (37)) of several variants on one config, of several configs, or of finished logs;
    with --metrics, also chattering, control effort, peak error, settling and rise time."""
    from ffotsmc_cli.analysis import metrics as M
    from ffotsmc_cli.analysis.mae import candidate_from_result, comparison_table, render, table_from_logs
    from ffotsmc_cli.config import ConfigError
    from ffotsmc_cli.logs import LogError

    if fmt not in ("table", "markdown", "csv", "json"):
        raise _fail(f"--format: expected table, markdown, csv or json, got {fmt!r}")
    from ffotsmc_cli.sweep.runner import check_jobs

    try:
        check_jobs(jobs)
    except ConfigError as exc:
        raise _fail(str(exc)) from None
    chosen = _metrics_arg(metrics, band, hf_cutoff)
    mae_only = chosen == ["mae"]  # the MAE table alone, exactly as without --metrics
    if repeats is not None:
        from ffotsmc_cli.cli.compare_repeats import compare_repeats

        live_asked = spawn or connect is not None or serve or save is not None
        if len(inputs) != 1 or inputs[0].endswith(".mcap"):
            raise _fail("--repeats: takes one experiment config (repeats are runs, not finished logs)")
        path, exp, _ = _load(inputs[0], sets)
        compare_repeats(path, exp, _variants_arg(variants, exp), sets, repeats, repeat_seed, chosen, fmt,
                        out, log_dir, jobs, plot, quiet, band, hf_cutoff, live_asked, _emit)  # fmt: skip
        return

    def shown(table) -> str:  # noqa: ANN001 - a MaeTable, or the metrics' Report
        return render(table, fmt) if mae_only else M.render_report(table, fmt)

    if len(inputs) == 1 and Path(inputs[0]).is_dir() and repeats is None:
        from ffotsmc_cli.cli.compare_repeats import compare_folder

        if sets:
            raise _fail("--set: only for a config; finished logs cannot be changed")
        compare_folder(Path(inputs[0]), chosen, fmt, out, band, hf_cutoff, _emit)
        return
    logs = [i for i in inputs if i.endswith(".mcap")]
    if logs and len(logs) != len(inputs):
        raise _fail("compare takes configs or .mcap logs, not both")
    if logs and sets:
        raise _fail("--set: only for a config; a finished log cannot be changed")
    if logs:
        if spawn or connect is not None or serve or save is not None:
            raise _fail("--spawn/--connect/--serve/--save: the live view is for runs of a config, not logs")
        try:
            if mae_only:
                table = table_from_logs(logs)
            else:
                table = M.report_from_logs(logs, chosen, band=band, cutoff_hz=hf_cutoff)
        except LogError as exc:
            raise _fail(str(exc)) from None
        log_paths = logs
    else:
        from ffotsmc_cli.run.compare import run_variants

        live = _view.live_setup(spawn, connect, serve, save, view_rate, grpc_port, web_port)
        show = False if quiet else None  # None: progress when stderr is a terminal
        if len(inputs) == 1:
            path, exp, text = _load(inputs[0], sets)
            names = _variants_arg(variants, exp)
        else:  # several configs (e.g. tuned ones): each runs with its own controller.variant
            if live.active:
                raise _fail("the live view watches the variants of one config, not several configs")
            loaded = [_load(i, sets) for i in inputs]
            path, exp = loaded[0][0], loaded[0][1]
        try:
            if len(inputs) == 1:
                done = live.call(
                    run_variants,
                    exp,
                    text,
                    names,
                    log_dir=log_dir,
                    jobs=jobs,
                    config_label=str(path),
                    progress=show,
                    batch=batch,
                )
            else:
                from ffotsmc_cli.tune.compare import run_configs

                done = run_configs(loaded, log_dir=log_dir, jobs=jobs, progress=show)
        except ConfigError as exc:
            raise _fail(_with_path(path, exc)) from None
        except OSError as exc:
            raise _fail(f"cannot write logs: {exc}", EXIT_RUN_FAILED) from None
        results, skipped = done.results, done.not_run
        notes = []
        if skipped:
            notes.append("not run (interrupted): " + ", ".join(skipped))
        if results:
            notes.append("logs: " + str(Path(results[0].log_path).parent))
        if mae_only:
            table = comparison_table([candidate_from_result(r, exp.plant.type) for r in results], notes)
        else:  # the other metrics from the runs' logs, once all runs are done
            table = M.report_from_results(
                results, exp.plant.type, chosen, notes, band=band, cutoff_hz=hf_cutoff
            )
        log_paths = [r.log_path for r in results]
        if done.stopped_by:
            _emit(shown(table), out)
            typer.echo(f"interrupted ({done.stopped_by}): the table holds the runs that completed", err=True)
            raise typer.Exit(143 if done.stopped_by == "SIGTERM" else 130)
        failed = [r.variant for r in results if r.status in ("diverged", "crashed")]
        if failed:
            _emit(shown(table), out)
            raise _fail(f"{', '.join(failed)} did not complete (see notes)", EXIT_RUN_FAILED)
    _emit(shown(table), out)
    if plot is not None:
        from ffotsmc_cli.analysis.plots import plot_comparison

        try:
            plot_comparison(log_paths, plot)
        except (LogError, OSError) as exc:
            raise _fail(f"--plot: {exc}", EXIT_RUN_FAILED) from None
        typer.echo(f"wrote {plot}")
    if not logs:
        live.serve_until_stopped()


def _metrics_arg(spec: str, band: float, hf_cutoff: float) -> list[str]:
    from ffotsmc_cli.analysis.metrics import expand

    try:
        chosen = expand(spec.split(","))
    except ValueError as exc:
        raise _fail(f"--metrics: {exc}") from None
    if not 0 < band < 1:
        raise _fail(f"--band: expected a share between 0 and 1 (0.02 = 2 %), got {band:g}")
    if not 0 < hf_cutoff < float("inf"):
        raise _fail(f"--hf-cutoff: expected a positive frequency in Hz, got {hf_cutoff:g}")
    return chosen


def _emit(text: str, out: Path | None) -> None:
    if out is None:
        typer.echo(text, nl=False)
    else:
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(text)
        except OSError as exc:
            raise _fail(f"--out: cannot write {out}: {exc}", EXIT_RUN_FAILED) from None
        typer.echo(f"wrote {out}")


@app.command()
def validate(
    configs: list[str] = typer.Argument(..., help="Experiment files or built-in names."),
    sets: list[str] = typer.Option([], "--set", help=SET_HELP + " Applied to every file."),
) -> None:
    """Check experiment files; print one line per file, exit 2 if any is invalid."""
    from ffotsmc_cli.config import ConfigError, load_experiment
    from ffotsmc_cli.config.builtin import resolve_config
    from ffotsmc_cli.config.overrides import parse_overrides
    from ffotsmc_cli.run.safety import validate_reference

    try:
        overrides = parse_overrides(sets)
    except ConfigError as exc:
        raise _fail(str(exc)) from None
    from ffotsmc_cli.run.controllers import make_controller, own_label
    from ffotsmc_cli.run.setup import make_trajectory, planned_samples, reference_chunks

    bad = 0
    for c in configs:
        path = resolve_config(c)
        try:
            exp, _ = load_experiment(path, overrides)
            traj = make_trajectory(exp)
            make_controller(exp)
            # Every sample against [limits], the plant's joint limits and a wall-clock arm's safety.
            h, planned = exp.run.sample_time_s, planned_samples(exp, traj)
            if planned >= 1_000_000:  # some seconds per million samples: say what is going on
                typer.echo(f"checking {planned} samples of {path} against the limits", err=True)
            validate_reference(exp, reference_chunks(traj, planned, h))
        except ConfigError as exc:
            typer.echo(f"error: {_with_path(path, exc)}", err=True)
            bad += 1
            continue
        typer.echo(
            f"ok: {path} ({exp.name}, {exp.plant.type}, "
            f"{exp.n_joints} joint{'' if exp.n_joints == 1 else 's'}, "
            f"controller {own_label(exp)}{_named_variants(exp)})"
        )
    if bad:
        raise typer.Exit(EXIT_BAD_INPUT)


def _named_variants(exp) -> str:  # noqa: ANN001
    """The config's own sets of orders, ``--variant NAME``: "; --variant also a, b"."""
    own = _own_orders(getattr(exp.controller, "orders", None) or {})
    return f"; --variant also {', '.join(own)}" if own else ""


def _own_orders(orders: dict) -> list[str]:
    """The names of ``[controller.orders.NAME]`` that are variants of their own (not one
    of the paper's five given other orders)."""
    from ffotsmc_cli.control.controller import PAPER_ORDER

    paper = {v.lower() for v in PAPER_ORDER}
    return [name for name in orders if name.lower() not in paper]


@app.command()
def configs() -> None:
    """List the built-in experiment configs (run/compare/validate) and sweeps (sweep)."""
    import tomllib

    from ffotsmc_cli.config.builtin import DEFAULT_CONFIG, builtin_configs, builtin_sweeps

    listing = (("experiments", builtin_configs()), ("sweeps (ffotsmc sweep NAME)", builtin_sweeps()))
    for title, found in listing:
        typer.echo(f"{title}:")
        for name, path in found.items():
            try:
                doc = tomllib.loads(path.read_text())
                desc = doc.get("description", "") or doc.get("sweep", {}).get("description", "")
            except (OSError, tomllib.TOMLDecodeError):
                desc = "(unreadable)"
            mark = " (default)" if name == DEFAULT_CONFIG else ""
            typer.echo(f"  {name}{mark}\n      {path}\n      {desc.strip().splitlines()[0] if desc else ''}")
            orders = doc.get("controller", {}).get("orders", {}) if desc != "(unreadable)" else {}
            own = _own_orders(orders) if isinstance(orders, dict) else []
            if own:
                typer.echo(f"      --variant also {', '.join(own)} ([controller.orders.NAME])")


@app.callback(invoke_without_command=True)
def _main(
    version: bool = typer.Option(False, "--version", help="Print the version and exit."),
) -> None:
    if version:
        typer.echo(f"ffotsmc {__version__}")
        raise typer.Exit(0)


def _register_commands() -> None:
    """Commands that live in modules of their own: identify, init, emulate, info, replay, export,
    sweep, tune, reproduce, report."""
    from ffotsmc_cli.cli import emulate, export, identify, init, reproduce, sweep, tune, view

    for module in (identify, init, emulate, view, export, sweep, tune, reproduce):
        module.register(app)
    commands = list(app.registered_commands)
    for group in app.registered_groups:
        commands += group.typer_instance.registered_commands
    for command in commands:
        _plain_metavars(command.callback)
        if command.short_help is None and command.callback.__doc__:
            command.short_help = _summary(command.callback.__doc__)
        command.callback = checked_paths(command.callback)


#: Words ending in a full stop that end no sentence ("MAE table (eq. (37))").
_ABBREVIATIONS = ("eq.", "eqs.", "e.g.", "i.e.", "cf.", "vs.", "(eq.", "(eqs.", "(e.g.", "(i.e.")


def _summary(doc: str, limit: int = 60) -> str:
    """A command's line in ``ffotsmc --help``: its first sentence, cut at a word with
    "..." if longer than ``limit`` (click cuts at the first full stop, "eq." too)."""
    words = doc.strip().split("\n\n", 1)[0].split()
    for i, word in enumerate(words):
        if word.endswith(".") and word.lower() not in _ABBREVIATIONS:
            words = words[: i + 1]
            break
    text = " ".join(words)
    if len(text) <= limit:
        return text
    return text[: limit - 3].rsplit(" ", 1)[0].rstrip(",;:(") + "..."


#: How a value reads in help, by the parameter's annotation (typer's default is <str>).
_METAVARS = {"str": "TEXT", "float": "NUMBER", "int": "INT", "Path": "PATH", "list[str]": "TEXT"}


def _plain_metavars(callback) -> None:  # noqa: ANN001
    """Arguments read as their names (CONFIG), values as TEXT, NUMBER or PATH; flags as nothing."""
    import inspect

    from typer.models import ArgumentInfo, OptionInfo

    for name, param in inspect.signature(callback).parameters.items():
        info = param.default
        if not isinstance(info, (ArgumentInfo, OptionInfo)) or info.metavar is not None:
            continue
        kind = str(param.annotation).replace(" | None", "").replace("typing.", "")
        if isinstance(info, ArgumentInfo):
            info.metavar = name.upper()
        elif kind != "bool":
            info.metavar = _METAVARS.get(kind, "TEXT")


_register_commands()


def main() -> None:
    """Entry point. Expected failures exit inside the commands with one line; an
    unexpected exception also becomes one line (set FFOTSMC_DEBUG=1 for the
    traceback) -- a log being written is closed by the loop before this point."""
    import os

    try:
        app()
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        sys.exit(130)
    except Exception as exc:  # noqa: BLE001 - last resort, see docstring
        if os.environ.get("FFOTSMC_DEBUG"):
            raise
        typer.echo(
            f"error: internal error: {type(exc).__name__}: {exc} (set FFOTSMC_DEBUG=1 for the traceback)",
            err=True,
        )
        sys.exit(EXIT_RUN_FAILED)


if __name__ == "__main__":
    main()
