"""``ffotsmc tune CONFIG --variant V --trials N --out BEST.toml`` (and ``--variants all``)."""

from __future__ import annotations

import signal
from pathlib import Path
from typing import Any

import typer

from ffotsmc_cli.cli.common import (
    EXIT_INTERRUPTED,
    EXIT_RUN_FAILED,
    SET_HELP,
    check_out,
    check_scheduler,
    fail,
    write_out,
)
from ffotsmc_cli.files import folder_problem


def tune(  # noqa: PLR0913 - one option per knob of a tuning
    config: str = typer.Argument(..., help="Experiment TOML file or built-in name (e.g. siso/paper-fig3)."),
    variant: str | None = typer.Option(
        None, "--variant", help="The variant to tune (default: the config's)."
    ),
    variants: str | None = typer.Option(
        None, "--variants", help="'all' or a comma list: tune each alike, then compare (--out is a folder)."
    ),
    trials: int = typer.Option(30, "--trials", "-n", min=1, help="Budget: trials per variant."),
    out: Path | None = typer.Option(
        None,
        "--out",
        "-o",
        help="Best config (.toml), or a folder of <VARIANT>.toml with --variants "
        "(default: <log.dir>/tune-<name>/). Never replaced unless --force.",
    ),
    space: Path | None = typer.Option(None, "--space", help="Search space: a TOML file with [tune.space]."),
    sets: list[str] = typer.Option([], "--set", help=SET_HELP + " Fixed for every trial."),
    objective: str = typer.Option(
        "ratio",
        "--objective",
        help="'ratio': geometric mean over the rows of MAE / the config's gains' MAE (dimensionless); "
        "a weighted ratio of metrics, e.g. 'mae:1,chattering:0.5'; 'mean': the mean MAE over the "
        "rows (deg and mm added); or one row (joint1, z). See docs/tuning.md.",
    ),
    sweep: str | None = typer.Option(
        None, "--sweep", help="Robust tuning: draw this sweep file's random axes for every trial."
    ),
    draws: int = typer.Option(8, "--draws", min=1, help="Monte-Carlo draws per trial (with --sweep)."),
    robust: str = typer.Option("mean", "--robust", help="Over the draws: mean | p90 (with --sweep)."),
    seed: int = typer.Option(0, "--seed", min=0, help="Seed of the TPE sampler."),
    storage: str | None = typer.Option(
        None, "--storage", help="Optuna storage URL (default: sqlite:///<log.dir>/tune-<name>.db)."
    ),
    study: str | None = typer.Option(
        None, "--study", help="Study name (default: <config>-<VARIANT>-<hash of the settings>)."
    ),
    pruner: str = typer.Option("median", "--pruner", help="median | none (prunes between draws)."),
    jobs: int | None = typer.Option(
        None,
        "--jobs",
        "-j",
        min=1,
        help="Trials at once: local worker processes (default 1; at most 4 per core), "
        "or on Dask (default: its threads).",
    ),
    scheduler: str | None = typer.Option(
        None, "--scheduler", help="Run the trials on a Dask cluster: tcp://HOST:8786."
    ),
    plot: Path | None = typer.Option(
        None, "--plot", help="Optimisation history PNG (default: beside --out, <stem>-history.png)."
    ),
    fmt: str = typer.Option("table", "--format", help="Comparison tables: table | markdown | csv | json."),
    force: bool = typer.Option(False, "--force", help="Replace --out (and the plots) if they exist."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No line per trial."),
    batch: int | None = typer.Option(
        None,
        "--batch",
        min=1,
        metavar="INT",
        help="MuJoCo base configs: trials asked at once per worker, run as one batch "
        "(default: one per worker, as without batches).",
    ),
) -> None:
    """Tune a variant's gains with Optuna (TPE, seeded); write the best config, ready to run.

    Without --space, lambda1, eta, k1, k2 and k3 are each scaled by a factor in
    [1/10, 10] (log) of the config's values; trial 0 is the config's own gains.
    The study is kept in SQLite (or --storage) and resumes when run again.
    """
    from ffotsmc_cli.config import ConfigError

    if variant is not None and variants is not None:
        raise fail("--variant and --variants: choose one")
    if pruner not in ("median", "none"):
        raise fail(f"--pruner: expected median or none, got {pruner!r}")
    if fmt not in ("table", "markdown", "csv", "json"):
        raise fail(f"--format: expected table, markdown, csv or json, got {fmt!r}")
    if sweep is None and (draws != 8 or robust != "mean"):
        raise fail("--draws and --robust go with --sweep FILE")
    check_scheduler(scheduler)
    try:
        from ffotsmc_cli.sweep.runner import check_jobs

        check_jobs(jobs)
        plan = _plan(config, variant, variants, sets, space, objective, sweep, draws, robust)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    path, exp, names, params, fixed, obj = plan
    many = variants is not None
    folder = out if out is not None and many else None
    if out is None:
        folder = Path(exp.log.dir) / f"tune-{exp.name}"
        many = True
    targets = {v: (folder / f"{v}.toml") if folder is not None else out for v in names}
    for target in targets.values():
        if target.exists() and not force:
            raise fail(f"--out: {target} exists; give --force to replace it")
        problem = folder_problem(target.parent)  # before the first trial, not after the last
        if problem is not None:
            raise fail(f"--out: {target}: {problem}")
    if storage is None:
        storage = _default_storage(exp)
    from ffotsmc_cli.tune.study import TPE_STARTUP_TRIALS

    random_search = trials <= TPE_STARTUP_TRIALS
    results: dict[str, Any] = {}
    for v in names:
        results[v] = _tune_one(
            path, v, params[v], fixed, obj, trials, seed, storage,
            _study_name(study, v, len(names)), pruner, jobs, scheduler,
            targets[v], plot if not many else None, force, quiet, random_search, batch,
        )  # fmt: skip
    if len(names) > 1 or variants is not None:
        _comparison(path, exp, fixed, names, results, targets, fmt, jobs, random_search)


def _study_name(given: str | None, variant: str, n_variants: int) -> str | None:
    if given is None:
        return None  # _tune_one names it by the settings
    return given if n_variants == 1 else f"{given}-{variant}"


def _default_storage(exp: Any) -> str:
    from ffotsmc_cli.tune.study import default_storage

    try:
        return default_storage(exp.log.dir, exp.name)
    except OSError as exc:
        raise fail(f"--storage: cannot create {exp.log.dir}: {exc}", EXIT_RUN_FAILED) from None


def _plan(config, variant, variants, sets, space, objective, sweep, draws, robust):  # noqa: ANN001, ANN202, PLR0913
    """Everything checked before the first trial; ConfigError (one line) otherwise."""
    from ffotsmc_cli.config import ConfigError, load_experiment
    from ffotsmc_cli.config.builtin import resolve_config
    from ffotsmc_cli.config.experiment import overridden, read_document
    from ffotsmc_cli.config.overrides import parse_overrides
    from ffotsmc_cli.plants.base import KINEMATICS, plant_class
    from ffotsmc_cli.run.controllers import own_label, resolve, variant_list
    from ffotsmc_cli.tune.objective import OBJECTIVES, Objective, parse_objective, robust_draws
    from ffotsmc_cli.tune.space import check_space, default_space, load_space

    path = resolve_config(config).resolve() if resolve_config(config).exists() else resolve_config(config)
    fixed = parse_overrides(sets)
    exp, _ = load_experiment(path, fixed)
    try:
        cls = plant_class(exp.plant.type)
    except ValueError as exc:
        raise ConfigError(f"plant.type: {exc}") from None
    if cls.clock == "wall":
        raise ConfigError(f"{path}: a hardware plant ({exp.plant.type!r}) cannot be tuned by trial and error")
    try:
        if variants is not None:
            names = variant_list(variants, exp)
        else:
            names = [resolve(exp, variant)[1] if variant else own_label(exp)]
    except ConfigError as exc:
        raise ConfigError(f"{'--variants' if variants is not None else '--variant'}: {exc}") from None
    data = overridden(read_document(path)[0], fixed, path)
    # One space for every controller (--space), or each its own default (tune/space.py).
    shared = load_space(space) if space is not None else None
    own = data.get("controller", {})
    params = {v: shared if shared is not None else default_space(own, v) for v in names}
    for v in names:
        if not params[v]:
            raise ConfigError(f"tune: nothing to tune for {v} (give --space)")
        check_space(params[v], path, fixed, v)
    row, robust, weights = parse_objective(objective, robust)
    rows = [f"joint{i + 1}" for i in range(exp.n_joints)]
    rows += ["x", "y", "z"] if KINEMATICS in cls.capabilities else []
    if row not in OBJECTIVES and row not in rows:
        raise ConfigError(f"--objective: no row {row!r}; expected ratio, mean or one of {', '.join(rows)}")
    if sweep is not None:
        ovs = robust_draws(sweep, draws, list(dict.fromkeys(p.key for ps in params.values() for p in ps)))
        obj = Objective(row, robust, ovs, sweep, weights=weights)
    else:
        obj = Objective(row, weights=weights)
    return path, exp, names, params, fixed, obj


def _tune_one(  # noqa: PLR0913
    path, variant, params, fixed, obj, trials, seed, storage, study_name, pruner, jobs, scheduler,
    target, plot, force, quiet, random_search=False, batch=None,
):  # noqa: ANN001, ANN202  # fmt: skip
    from ffotsmc_cli.config import ConfigError
    from ffotsmc_cli.tune.output import best_config_text, best_trial, best_trials_table, counts, importances
    from ffotsmc_cli.tune.output import open_new, plot_history
    from ffotsmc_cli.tune.study import TuneSpec, run_study

    spec = TuneSpec(path, variant, params, fixed, obj, trials, seed, study_name or "", storage, pruner)
    if not study_name:  # the same command resumes its study; other settings make another one
        spec.study_name = study_name = f"{path.stem}-{variant}-{spec.fingerprint()[:8]}"

    def on_trial(t: Any, _: str) -> None:
        if quiet:
            return
        outcome = t.user_attrs.get("outcome", "?")
        value = f"{t.value:.6g}" if t.value is not None else outcome
        if outcome == "pruned":
            value = f"pruned at {value}"
        why = t.user_attrs.get("reason", "")
        typer.echo(f"  {variant} trial {t.number}: {value}{'  (' + why + ')' if why else ''}", err=True)

    try:
        outcome = run_study(spec, jobs=jobs, scheduler=scheduler, on_trial=on_trial, batch=batch)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    st = outcome.study
    c = counts(st, trials)
    typer.echo(f"study      {study_name} in {storage}")
    typer.echo(
        f"trials     {sum(c.values())} of {trials} ({', '.join(f'{v} {k}' for k, v in sorted(c.items()))});"
        f" this call ran {outcome.ran} in {outcome.wall_s:.1f} s"
        + (f", {outcome.already_done} were already done" if outcome.already_done else "")
    )
    if outcome.already_done > trials:
        typer.echo(f"note       the study holds {outcome.already_done} trials; its first {trials} are used")
    if outcome.stopped_by is not None:
        typer.echo("interrupted: run the same command again to continue the study", err=True)
        raise typer.Exit(
            EXIT_INTERRUPTED if outcome.stopped_by == signal.SIGINT else 128 + outcome.stopped_by
        )
    if outcome.lost:
        raise fail(f"{variant}: {outcome.lost}; run the same command again to continue", EXIT_RUN_FAILED)
    if random_search:  # with a result: a bad input, a stop or a lost cluster stays one line
        from ffotsmc_cli.tune.study import TPE_STARTUP_TRIALS

        typer.echo(
            f"warning: --trials {trials} is within TPE's {TPE_STARTUP_TRIALS} random start-up trials: "
            f"{variant}'s is a random search (no importances; give --trials {TPE_STARTUP_TRIALS + 20} "
            "or more to tune)",
            err=True,
        )
    first = next((t for t in st.trials if t.user_attrs.get("origin") == "config"), None)
    if first is not None:
        value = f"{first.value:.6g}" if first.value is not None else first.user_attrs.get("outcome")
        typer.echo(f"config     {value} (trial {first.number}: the config's own gains)")
    best = best_trial(st, trials)
    if best is None:
        raise fail(f"{variant}: no trial completed (every one failed); nothing written", EXIT_RUN_FAILED)
    typer.echo(f"best       {best.value:.6g} (trial {best.number}): {obj.describe()}")
    typer.echo("best trials:")
    typer.echo(best_trials_table(spec, st), nl=False)
    imp, why = ({}, f"a random search: {trials} trials") if random_search else importances(st)
    typer.echo("importance " + (", ".join(f"{k} {v:.2f}" for k, v in imp.items()) if imp else f"n/a ({why})"))
    try:
        text = best_config_text(spec, st, target)
        with open_new(target, force) as f:
            f.write(text)
    except FileExistsError:
        raise fail(f"--out: {target} exists; give --force to replace it") from None
    except OSError as exc:
        raise fail(f"--out: {exc}", EXIT_RUN_FAILED) from None
    typer.echo(f"wrote      {target}")
    png = plot or target.with_name(f"{target.stem}-history.png")
    try:
        plot_history(spec, st, png, force)
        typer.echo(f"wrote      {png}")
    except FileExistsError:
        raise fail(f"--plot: {png} exists; give --force to replace it") from None
    except OSError as exc:
        raise fail(f"--plot: {exc}", EXIT_RUN_FAILED) from None
    return {"study": st, "best": best, "config": first, "wall_s": outcome.wall_s, "counts": c}


def _comparison(  # noqa: PLR0913
    path, exp, fixed, names, results, targets, fmt, jobs, random_search=False
) -> None:  # noqa: ANN001  # fmt: skip
    """The tuning summary, then the MAE tables with the config's gains and tuned (below
    TPE's start-up trials: the best of a random search, and said so)."""
    from ffotsmc_cli.analysis.mae import build_table, mae_for_table, render
    from ffotsmc_cli.config import ConfigError, load_experiment
    from ffotsmc_cli.run.compare import run_variants
    from ffotsmc_cli.tune.compare import run_configs

    best_name = "best" if random_search else "tuned"
    typer.echo(f"\ntuning summary (objective per variant: the config's gains, {best_name}):")
    typer.echo(f"{'variant':12s}{'config':>12s}{best_name:>12s}{'ratio':>8s}  trials  wall s")
    for v in names:
        r = results[v]
        cfg = r["config"].value if r["config"] is not None and r["config"].value is not None else float("nan")
        best = r["best"].value
        ratio = best / cfg if cfg == cfg and cfg > 0 else float("nan")
        c = r["counts"]
        typer.echo(
            f"{v:12s}{cfg:12.5g}{best:12.5g}{ratio:8.3f}  {sum(c.values()):6d}  {r['wall_s']:6.1f}"
            + (f"  ({c.get('failed', 0)} failed, {c.get('pruned', 0)} pruned)" if len(c) > 1 else "")
        )
    try:
        _, text = load_experiment(path, fixed)
        shared = run_variants(exp, text, names, jobs=jobs, config_label=str(path)).results
        loaded = [(targets[v], *load_experiment(targets[v])) for v in names]
        tuned = run_configs(loaded, jobs=jobs).results
    except ConfigError as exc:
        raise fail(str(exc)) from None
    own = "each variant tuned (same budget)"
    if random_search:
        own = "each variant's best of a random search (same budget)"
    for title, res in (("shared gains (the config's)", shared), (own, tuned)):
        table = build_table({r.variant: mae_for_table(r.status, r.mae) for r in res}, res[0].revolute or None)
        typer.echo(f"\nMAE, {title}:")
        typer.echo(render(table, fmt), nl=False)
    which = "last" if random_search else "tuned"
    typer.echo(f"\nreproduce the {which} table: ffotsmc compare " + " ".join(str(targets[v]) for v in names))


def tune_budget(
    storages: list[str] = typer.Argument(
        ..., help="Tuning storages: SQLite files (or Optuna URLs), one per tuner seed."
    ),
    budgets: str | None = typer.Option(
        None, "--budgets", help="Comma list of trial counts (default: 10, 25, 50, 100, ... to the studies')."
    ),
    fmt: str = typer.Option("table", "--format", help="table | markdown | json."),
    out: Path | None = typer.Option(
        None, "--out", help="Write the report here too (not replaced unless --force)."
    ),
    force: bool = typer.Option(False, "--force", help="Replace --out if it exists."),
) -> None:
    """How a tuned comparison depends on the budget and the tuner's seed, from stored studies.

    Reads the studies of `ffotsmc tune --variants ...` (one storage per --seed) and,
    without running anything, scores each controller's best trial within each budget
    (the geometric mean of its rows' MAE), ranks them per seed, says from which budget
    each ranking stops changing, and for every pair how many seeds agree (sign test).
    See docs/tuning.md."""
    from ffotsmc_cli.config.types import ConfigError
    from ffotsmc_cli.tune.budget import budget_table, read_tunings, render

    if fmt not in ("table", "markdown", "json"):
        raise fail(f"--format: expected table, markdown or json, got {fmt!r}")
    wanted = None
    if budgets is not None:
        try:
            wanted = [int(b) for b in budgets.split(",") if b.strip()]
        except ValueError:
            raise fail(f"--budgets: expected a comma list of whole numbers, got {budgets!r}") from None
        if not wanted or len(wanted) > 1000:
            raise fail("--budgets: give 1 to 1000 trial counts")
    if out is not None:
        check_out(out, "--out", force)
        problem = folder_problem(out.parent)
        if problem:
            raise fail(f"--out: {problem}")
    try:
        text = render(budget_table(read_tunings(storages), wanted), fmt)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    typer.echo(text)
    if out is not None:
        try:
            write_out(out, text + "\n", "--out", force)
        except OSError as exc:
            raise fail(f"--out: cannot write {out}: {exc}") from None


def register(app: typer.Typer) -> None:
    app.command("tune")(tune)
    app.command("tune-budget")(tune_budget)
