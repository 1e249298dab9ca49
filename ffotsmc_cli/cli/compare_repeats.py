"""``compare CONFIG --repeats N``: the paired repeats of ``run/repeats.py`` and their
tables (``analysis/repeats.py``)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer

from ffotsmc_cli.cli.common import EXIT_RUN_FAILED, fail as _fail, with_path as _with_path


def compare_repeats(  # noqa: PLR0913 - the options of compare that apply
    path: Path,
    exp: Any,
    names: list[str],
    sets: list[str],
    repeats: int,
    seed: int,
    chosen: list[str],
    fmt: str,
    out: Path | None,
    log_dir: Path | None,
    jobs: int | None,
    plot: Path | None,
    quiet: bool,
    band: float,
    hf_cutoff: float,
    live_asked: bool,
    emit: Callable[[str, Path | None], None],
) -> None:
    """``compare CONFIG --repeats N`` (run/repeats.py, analysis/repeats.py)."""
    import time

    from ffotsmc_cli.analysis.repeats import render_repeats, tables_from_repeats
    from ffotsmc_cli.config import ConfigError
    from ffotsmc_cli.logs import LogError
    from ffotsmc_cli.run.repeats import MAX_REPEATS, describe, run_repeats, start_override

    if live_asked:
        raise _fail(
            "--repeats: the live view watches one run per variant; drop --spawn/--connect/--serve/--save"
        )
    if not 1 <= repeats <= MAX_REPEATS:
        raise _fail(f"--repeats: expected 1 to {MAX_REPEATS}, got {repeats}")
    if not 0 <= seed < 2**63:
        raise _fail(f"--repeat-seed: expected 0 to 2^63 - 1, got {seed}")
    try:
        start_override(exp, 0, seed)  # a plant without a start to vary: refused before any run
    except ConfigError as exc:
        raise _fail(str(exc)) from None
    t0 = time.monotonic()
    try:
        done = run_repeats(
            path, sets, names, repeats, seed=seed, log_dir=log_dir, jobs=jobs, config_label=str(path),
            progress=False if quiet else None, base=exp,
        )  # fmt: skip
    except ConfigError as exc:
        raise _fail(_with_path(path, exc)) from None
    except OSError as exc:
        raise _fail(f"cannot write logs: {exc}", EXIT_RUN_FAILED) from None
    wall = time.monotonic() - t0
    full = done.complete_repeats
    notes = [
        describe(exp),
        f"logs: {done.folder}",
        f"{len(full)} repeats x {len(done.variants)} variants in {wall:.1f} s wall",
    ]
    if done.not_run:
        notes.append(
            f"not run (interrupted): {len(done.not_run)} runs; "
            f"the table holds the {len(full)} complete repeats"
        )
    try:
        tables = tables_from_repeats(full, exp.plant.type, chosen, band=band, cutoff_hz=hf_cutoff)
    except (LogError, OSError) as exc:
        raise _fail(f"cannot read the repeats' logs: {exc}", EXIT_RUN_FAILED) from None
    extra = {"repeat_seed": seed, "band": band, "hf_cutoff_hz": hf_cutoff, "wall_s": round(wall, 3)}
    text = render_repeats(tables, fmt, notes, extra) if full else "no repeat completed\n"
    emit(text, out)
    if done.stopped_by:
        typer.echo(f"interrupted ({done.stopped_by}): the table holds the repeats that completed", err=True)
        raise typer.Exit(143 if done.stopped_by == "SIGTERM" else 130)
    crashed = [
        f"repeat {r} {x.variant}" for r, rs in enumerate(done.results) for x in rs if x.status == "crashed"
    ]
    if crashed:
        raise _fail(
            f"{', '.join(crashed[:5])}{' ...' if len(crashed) > 5 else ''} crashed (see notes)",
            EXIT_RUN_FAILED,
        )
    if plot is not None and full:
        from ffotsmc_cli.analysis.plots import plot_comparison

        try:
            plot_comparison([x.log_path for x in full[0]], plot)
        except (LogError, OSError) as exc:
            raise _fail(f"--plot: {exc}", EXIT_RUN_FAILED) from None
        typer.echo(f"wrote {plot} (repeat 0)")


def compare_folder(
    folder: Path,
    chosen: list[str],
    fmt: str,
    out: Path | None,
    band: float,
    hf_cutoff: float,
    emit: Callable[[str, Path | None], None],
) -> None:
    """``compare FOLDER``: the tables of a finished ``compare --repeats`` from its logs."""
    from ffotsmc_cli.analysis.repeats import render_repeats, tables_from_folder
    from ffotsmc_cli.logs import LogError

    try:
        tables, n = tables_from_folder(folder, chosen, band=band, cutoff_hz=hf_cutoff)
    except (LogError, OSError, ValueError) as exc:
        raise _fail(str(exc)) from None
    notes = [f"logs: {folder}"]
    emit(render_repeats(tables, fmt, notes, {"band": band, "hf_cutoff_hz": hf_cutoff}), out)
