"""``ffotsmc sweep``: grids and Monte-Carlo draws over a base experiment, paired across
variants, run on a local pool or a Dask cluster, results in SQLite, statistics on top.

``spec.py`` reads sweep files and makes the points; ``runner.py`` runs them;
``store.py`` keeps the rows; ``report.py`` turns them into tables and plots.
"""

from __future__ import annotations

import json
import os
import sys
import time
import uuid
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from ffotsmc_cli import __version__
from ffotsmc_cli.config.types import ConfigError
from ffotsmc_cli.logs.provenance import machine_provenance
from ffotsmc_cli.run.setup import StopFlag
from ffotsmc_cli.sweep.runner import Task, probe_scheduler, run_dask, run_local
from ffotsmc_cli.sweep.spec import Sweep, check_sweep, load_sweep
from ffotsmc_cli.sweep.store import ResultStore

__all__ = ["SweepOutcome", "load_sweep", "run_sweep"]

#: Statuses that are final results (an interrupted run is not: --resume reruns it).
FINAL = ("completed", "diverged", "crashed", "failed", "safety_stop")


@dataclass
class SweepOutcome:
    total: int
    already_done: int
    ran: int = 0
    failed: int = 0
    counts: dict[str, int] = field(default_factory=dict)
    stopped_by: int | None = None
    wall_s: float = 0.0
    #: Why the Dask cluster was given up (its runs not done stay for --resume), or None.
    lost: str | None = None


def _check_resume(store: ResultStore, sweep: Sweep, out: str | Path) -> None:
    """A resumed sweep must be the one in ``out``: same sweep file, same base config
    (its text is stored; a changed base would mix two experiments in one table)."""
    meta = store.meta()
    if meta.get("fingerprint") != sweep.fingerprint:
        raise ConfigError(f"--resume: {out} holds another sweep (or the sweep file changed since)")
    stored = meta.get("base_text")
    if stored is not None and stored != sweep.base.read_text(encoding="utf-8"):
        raise ConfigError(
            f"--resume: the base config {sweep.base} changed since {out} was started; "
            "its rows would mix two experiments (start a new results file, or restore the base)"
        )


def _meta(sweep: Sweep, plant_type: str) -> dict[str, str]:
    return {
        "log_tag": uuid.uuid4().hex[:8],
        "name": sweep.name,
        "fingerprint": sweep.fingerprint,
        "sweep_path": str(sweep.path),
        "sweep_text": sweep.text,
        "base_path": str(sweep.base),
        "base_text": sweep.base.read_text(encoding="utf-8"),
        "variants": json.dumps(sweep.variants),
        "plant": plant_type,
        "samples": str(sweep.samples),
        "metrics": json.dumps(sweep.metrics),
        "grid_axes": json.dumps([a.key for a in sweep.grid]),
        "random_axes": json.dumps([a.key for a in sweep.random]),
        "version": __version__,
        "created_utc": datetime.now(UTC).isoformat(),
        # The machine of the process that writes the results (its workers' hosts are
        # in each run's "worker"); logs/provenance.py.
        "provenance": json.dumps(machine_provenance()),
    }


class _Progress:
    def __init__(self, enabled: bool, total: int, done: int, label: str) -> None:
        self.bar = None
        self.failed = 0
        if enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self.bar = Progress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("runs, {task.fields[failed]} failed"),
                TimeRemainingColumn(),
                transient=True,
            )
            self.bar.start()
            self.task = self.bar.add_task(label, total=total, completed=done, failed=0)

    def advance(self, failed: bool) -> None:
        self.failed += failed
        if self.bar is not None:
            self.bar.update(self.task, advance=1, failed=self.failed)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


#: Points from which validating a sweep says how far it got (about 10 s of checks).
VALIDATION_NOTE_POINTS = 1000


def _validation_note(sweep: Sweep):  # noqa: ANN202
    """For a long grid: a line on stderr before the points are validated and at every tenth."""
    n = sweep.n_points
    if n < VALIDATION_NOTE_POINTS:
        return None
    print(f"validating {n} points of {sweep.name} before the first run", file=sys.stderr, flush=True)
    step = max(1, n // 10)

    def note(i: int) -> None:
        if (i + 1) % step == 0 and i + 1 < n:
            print(f"  validated {i + 1} of {n} points", file=sys.stderr, flush=True)

    return note


def _check_outputs(out: Path, keep_logs: str | Path | None, resume: bool, force: bool) -> None:
    """--out and --keep-logs, before any work: an existing results file without --resume
    or --force, and a place where nothing can be written, are one line each."""
    from ffotsmc_cli.files import folder_problem

    if out.is_dir():
        raise ConfigError(f"--out: {out} is a directory")
    if not resume and not force and (out.exists() or out.is_symlink()):
        why = "results file exists (--resume to continue it, --force to replace it)"
        raise FileExistsError(17, why, str(out))
    problem = folder_problem(out.parent)
    if problem is not None:
        raise ConfigError(f"--out: {out}: {problem}")
    if keep_logs is not None:
        if Path(keep_logs).exists() and not Path(keep_logs).is_dir():
            raise ConfigError(f"--keep-logs: {keep_logs} is not a folder")
        problem = folder_problem(keep_logs)
        if problem is not None:
            raise ConfigError(f"--keep-logs: {keep_logs}: {problem}")


def run_sweep(
    sweep: Sweep,
    out: str | Path,
    *,
    jobs: int | None = None,
    scheduler: str | None = None,
    keep_logs: str | Path | None = None,
    resume: bool = False,
    force: bool = False,
    progress: bool | None = None,
    batch: int | None = None,
) -> SweepOutcome:
    """Run every (point, variant) of ``sweep`` not yet in ``out``; see the module docstrings.
    ``batch``: runs per batch on a MuJoCo base config (``sweep.runner.batch_units``)."""
    _check_outputs(Path(out), keep_logs, resume, force)  # before the points are validated
    # a few lines on a long grid's validation, unless --quiet (progress=False)
    plant_type = check_sweep(sweep, _validation_note(sweep) if progress is not False else None)
    if progress is None:
        progress = sys.stderr.isatty()
    if scheduler:
        probe_scheduler(scheduler)  # a scheduler that does not answer: nothing is started
    points = sweep.points()
    log_dir = None
    if keep_logs is not None:
        log_dir = Path(keep_logs)
        try:
            log_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"--keep-logs: cannot create {log_dir}: {exc.strerror or exc}") from None
        if not log_dir.is_dir():
            raise ConfigError(f"--keep-logs: {log_dir} is not a folder")
    if resume:
        store = ResultStore.open_existing(out, lock=True)
        try:
            _check_resume(store, sweep, out)
        except BaseException:
            store.close()
            raise
        here = json.dumps(machine_provenance())
        if store.meta().get("provenance") not in (None, here):  # resumed on another machine
            store.set_meta(f"provenance_resumed_{datetime.now(UTC).strftime('%Y%m%dT%H%M%SZ')}", here)
    else:
        store = ResultStore.create(out, _meta(sweep, plant_type), points, force=force)
    done = store.done()
    # The logs of this sweep are named by its own tag, so a --keep-logs folder shared by
    # several sweeps (or reused) never has one sweep's log replace another's.
    meta = store.meta()
    tag = meta.get("log_tag") or meta.get("fingerprint", "")[:8]
    tasks = [
        Task(
            p.index,
            v,
            p.seed,
            str(sweep.base),
            p.overrides,
            None if log_dir is None else str(log_dir),
            f"{sweep.name}-{tag}",
            tuple(sweep.metrics),
        )
        for p in points
        for v in sweep.variants
        if (p.index, v) not in done
    ]
    outcome = SweepOutcome(total=len(points) * len(sweep.variants), already_done=len(done))
    bar = _Progress(progress, outcome.total, len(done), sweep.name)
    started = time.monotonic()

    def on_row(row: dict) -> None:
        status = row["status"]
        if status not in FINAL:
            return  # interrupted: not a result; --resume runs it again
        store.add(row)
        outcome.ran += 1
        outcome.counts[status] = outcome.counts.get(status, 0) + 1
        bad = status != "completed"
        outcome.failed += bad
        bar.advance(bad)

    try:
        with StopFlag() as stop:
            if scheduler:
                outcome.lost = run_dask(tasks, scheduler, on_row, stop, batch)
            else:
                run_local(tasks, max(1, jobs or os.cpu_count() or 1), on_row, stop, batch)
            outcome.stopped_by = stop.signum
    finally:
        bar.close()
        store.close()
        outcome.wall_s = time.monotonic() - started
    return outcome
