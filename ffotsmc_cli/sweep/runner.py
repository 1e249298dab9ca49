"""Running a sweep: every (point, variant) once, on a local pool or a Dask cluster.

One function, :func:`run_task`, runs one experiment from plain data (the base
config's path, the point's overrides, the variant) and returns one results row;
both executors call it, so a row is the same bit for bit whichever ran it (only
``wall_s``, ``worker``, ``attempts`` and ``log_path`` differ). The parent alone
writes rows (``store.py``), as each run finishes.

**Local pool** (default): ``concurrent.futures.ProcessPoolExecutor`` over forked
workers, a few runs queued per worker. Workers die with the parent (Linux
``PR_SET_PDEATHSIG``). A worker that dies mid-run breaks the pool; the pool is
rebuilt and the runs that were in it are given again, up to :data:`ATTEMPTS`
times, then written as ``failed`` with the reason. The standard library's pool
is kept rather than Dask's ``LocalCluster`` for the default because it starts in
~10 ms instead of ~2 s and costs nothing per task (benchmarks/bench_sweep.py).

**Dask** (``--scheduler tcp://HOST:8786``): ``distributed.Client.submit`` per run,
``as_completed`` as they finish. A worker that dies is the scheduler's business:
it reruns the worker's tasks elsewhere (``distributed.scheduler.allowed-failures``,
3 by default) and reports ``KilledWorker`` after that, which becomes a ``failed``
row. The workers need ``ffotsmc`` installed (same version) and the base config at
the same path (docs/sweeps.md).

**Batches**: on a MuJoCo base config the runs go to the workers in batches
(:class:`TaskBatch`, :func:`batch_units`; ``run/batch.py``), a batch a unit of
work on either executor: one per local worker by default (at most
:data:`AUTO_BATCH_MAX` runs), or ``--batch N``. A batch's rows are the rows its
runs would give one at a time; a worker that dies takes its batch with it, and
the batch is given again, as a run is.

Ctrl-C or SIGTERM stops handing out runs, asks the running ones to stop (they
close their logs as "interrupted"; such runs are not written, so ``--resume``
runs them again) and returns within a few seconds.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import signal
import socket
import tempfile
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ffotsmc_cli import waits
from ffotsmc_cli.config.overrides import Override
from ffotsmc_cli.run.compare import die_with_parent
from ffotsmc_cli.run.setup import StopFlag

#: How often a run is given to a (new) local worker before it is written as failed.
ATTEMPTS = 3
#: ``--jobs`` is refused above this many local workers per CPU (:func:`max_jobs`).
JOBS_PER_CPU = 4


@dataclass(frozen=True)
class Task:
    """One run of a sweep: plain data, picklable, for any worker."""

    point: int
    variant: str
    seed: int
    base: str
    overrides: tuple[Override, ...]
    #: Folder for the run's MCAP log when logs are kept, else None (a temporary file).
    log_dir: str | None
    sweep_name: str
    #: Metrics besides the MAE and the peak error (``analysis/metrics.py``: chattering,
    #: effort, settling, ...), computed from the run's log before it is removed.
    metrics: tuple[str, ...] = ()


def run_task(task: Task) -> dict[str, Any]:
    """Run one experiment and return its results row (never raises for a bad run). A
    stop that reaches the worker outside the run's own loop (before it, or while its
    temporary log is removed) makes the row "interrupted", which is not a result."""
    try:
        return _run_task(task)
    except KeyboardInterrupt:
        return {"point": task.point, "variant": task.variant, "seed": task.seed, "status": "interrupted"}


def _run_task(task: Task) -> dict[str, Any]:
    from ffotsmc_cli.config import ConfigError, load_experiment
    from ffotsmc_cli.run import run_experiment

    worker = f"{socket.gethostname()}:{os.getpid()}"
    row: dict[str, Any] = {"point": task.point, "variant": task.variant, "seed": task.seed, "worker": worker}
    tmp = None
    try:
        exp, text = load_experiment(task.base, task.overrides)
        if task.log_dir is None:
            tmp = tempfile.mkdtemp(prefix="ffotsmc-sweep-")
        log_path = _log_path(task, tmp or "")
        res = run_experiment(
            exp,
            text,
            variant=task.variant,
            log_path=log_path,
            progress=False,
            config_label=f"sweep {task.sweep_name} point {task.point}",
            overwrite=True,
        )
        extra = _metrics(task.metrics, res, log_path)
    except ConfigError as exc:
        return row | {"status": "failed", "reason": f"config: {exc}"}
    except Exception as exc:  # noqa: BLE001 - the run's own failure is a row, not a crash of the sweep
        return row | {"status": "crashed", "reason": f"{type(exc).__name__}: {exc}"}
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return row | extra | _result_fields(res, log_path if task.log_dir is not None else None)


def _log_path(task: Task, tmp: str) -> Path:
    """Where a run's log goes: the kept logs' folder, or a temporary one."""
    if task.log_dir is not None:
        # sweep_name carries the sweep's own tag: only this sweep's (interrupted) log
        # of this run can be replaced.
        return Path(task.log_dir) / f"{task.sweep_name}-p{task.point:05d}-{task.variant}.mcap"
    return Path(tmp) / f"p{task.point:05d}-{task.variant}.mcap"


def _result_fields(res: Any, log_path: Path | None) -> dict[str, Any]:
    return {
        "status": res.status,
        "reason": res.reason,
        "samples": res.samples,
        "planned": res.planned_samples,
        "wall_s": res.wall_s,
        "log_path": None if log_path is None else str(log_path),
        "mae": res.mae,
        "max_error": res.peak,
    }


def _metrics(names: Sequence[str], res: Any, log_path: Path) -> dict[str, Any]:
    """``{"metrics": {metric: {row: value or None}}}`` of a completed run's log (empty
    for none asked, or a run that did not complete: it is a loss whatever it measured)."""
    wanted = [m for m in names if m != "mae"]
    if not wanted or res.status != "completed":
        return {}
    from ffotsmc_cli.analysis.metrics import run_rows
    from ffotsmc_cli.logs import read_log

    return _metric_fields(names, res.status, run_rows(read_log(log_path), wanted))


def _metric_fields(names: Sequence[str], status: str, rows: dict[str, Any]) -> dict[str, Any]:
    """The row's ``metrics`` field of a run's metric rows (``analysis.metrics.run_rows``)."""
    wanted = [m for m in names if m != "mae"]
    if not wanted or status != "completed":
        return {}
    return {"metrics": {m: {r: _finite_or_none(v) for r, v in rows.get(m, {}).items()} for m in wanted}}


def _finite_or_none(v: Any) -> Any:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else ("inf" if v == math.inf else None)


# --- batches: many runs of a MuJoCo base config in one mujoco.batch (run/batch.py) ----------

#: The most runs a batch gets when ``--batch`` is not given (each holds its reference,
#: its arm and its log writer in memory).
AUTO_BATCH_MAX = 20


@dataclass(frozen=True)
class TaskBatch:
    """Runs of a sweep that go in one batch (``run/batch.py``), on one worker."""

    tasks: tuple[Task, ...]


Unit = Task | TaskBatch


def run_unit(unit: Unit) -> list[dict[str, Any]]:
    """The rows of one unit of work: a run, or a batch of runs (never raises for bad runs)."""
    if isinstance(unit, Task):
        return [run_task(unit)]
    try:
        return _run_task_batch(unit)
    except KeyboardInterrupt:
        return [
            {"point": t.point, "variant": t.variant, "seed": t.seed, "status": "interrupted"}
            for t in unit.tasks
        ]


def _run_task_batch(unit: TaskBatch) -> list[dict[str, Any]]:
    """Every run of ``unit`` as :func:`run_task` runs one, but in one batch on one thread:
    the same rows (``run/batch.py`` gives every run the numbers of a single one)."""
    from ffotsmc_cli.config import ConfigError, load_experiment
    from ffotsmc_cli.run.batch import BatchRun, run_batch

    worker = f"{socket.gethostname()}:{os.getpid()}"
    rows: list[dict[str, Any]] = []
    runs: list[tuple[int, BatchRun, Path | None]] = []
    tmp = tempfile.mkdtemp(prefix="ffotsmc-sweep-")
    try:
        for t in unit.tasks:
            rows.append({"point": t.point, "variant": t.variant, "seed": t.seed, "worker": worker})
            try:
                exp, text = load_experiment(t.base, t.overrides)
            except ConfigError as exc:
                rows[-1] |= {"status": "failed", "reason": f"config: {exc}"}
                continue
            path = _log_path(t, tmp)
            label = f"sweep {t.sweep_name} point {t.point}"
            # A row needs no ticks in the log: the MAE and peak come from the run's tick
            # check, the other metrics from what the tick kernel records (run/batch.py).
            ticks = t.log_dir is not None
            run = BatchRun(
                exp, text, t.variant, path, label, overwrite=True, log_ticks=ticks, metrics=tuple(t.metrics)
            )
            runs.append((len(rows) - 1, run, t))
        done = run_batch([r for _, r, _ in runs], threads=1)
        for (i, run, t), res in zip(runs, done, strict=True):
            if isinstance(res, ConfigError):
                rows[i] |= {"status": "failed", "reason": f"config: {res}"}
                continue
            if isinstance(res, BaseException):
                rows[i] |= {"status": "crashed", "reason": f"{type(res).__name__}: {res}"}
            else:
                kept = Path(run.log_path) if t.log_dir is not None else None
                rows[i] |= _metric_fields(t.metrics, res.status, res.metrics) | _result_fields(res, kept)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return rows


def batch_units(tasks: Sequence[Task], batch: int | None, workers: int) -> list[Unit]:
    """``tasks`` as units of work: batches of ``batch`` runs where the base config's plant
    batches (``run.batch.batch_refusal``), else single runs. ``batch`` None: the tasks
    shared evenly among ``workers`` (one batch each), at most :data:`AUTO_BATCH_MAX` a
    batch; 1: no batches (the per-run path)."""
    from ffotsmc_cli.config import ConfigError, load_experiment
    from ffotsmc_cli.run.batch import batch_refusal

    if not tasks or batch == 1:
        return list(tasks)
    try:
        exp, _ = load_experiment(tasks[0].base, tasks[0].overrides)
    except ConfigError:
        return list(tasks)  # each run reports it
    if batch_refusal(exp) is not None:
        return list(tasks)
    size = batch or min(AUTO_BATCH_MAX, -(-len(tasks) // max(1, workers)))
    return [TaskBatch(tuple(tasks[i : i + size])) for i in range(0, len(tasks), size)]


def unit_tasks(unit: Unit) -> tuple[Task, ...]:
    return (unit,) if isinstance(unit, Task) else unit.tasks


def failed_row(task: Task, reason: str, attempts: int = 1) -> dict[str, Any]:
    return {
        "point": task.point,
        "variant": task.variant,
        "seed": task.seed,
        "status": "failed",
        "reason": reason,
        "attempts": attempts,
    }


def _worker_init(parent: int) -> None:
    """In each local worker: die with the parent, and take SIGINT/SIGTERM only inside
    a run. Between runs both are ignored, so a stop can never raise in the pool's own
    code (which would leave the pool hanging); during a run the run's StopFlag takes
    them and the run ends "interrupted" with its log closed (:func:`run_local` keeps
    asking until every run in flight has ended)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    die_with_parent(parent, signal.SIGKILL)  # SIGTERM is ignored here between runs


OnRow = Callable[[dict[str, Any]], None]


def _warm_up(tasks: Sequence[Task]) -> None:
    """The kernels of the sweep's runs, loaded before the pool forks (``run.setup.warm_up_for``);
    a base config that does not load is left to the workers to report."""
    from ffotsmc_cli.config import ConfigError, load_experiment
    from ffotsmc_cli.run.setup import warm_up_for

    if tasks:
        try:
            exp, _ = load_experiment(tasks[0].base, tasks[0].overrides)
        except ConfigError:
            return
        warm_up_for(exp)


def max_jobs() -> int:
    """The largest ``--jobs`` accepted: :data:`JOBS_PER_CPU` workers per CPU. Each local
    worker is a forked process holding a simulation; far more of them than CPUs only
    competes for the same cores and, past some thousands, exhausts the memory."""
    return JOBS_PER_CPU * (os.cpu_count() or 1)


def check_jobs(jobs: int | None) -> None:
    """A ``--jobs`` above :func:`max_jobs` is one ConfigError line."""
    if jobs is not None and jobs > max_jobs():
        from ffotsmc_cli.config import ConfigError

        raise ConfigError(
            f"--jobs {jobs}: at most {max_jobs()} ({JOBS_PER_CPU} per CPU, {os.cpu_count() or 1} CPUs here)"
        )


class LocalPool:
    """Forked workers kept for several batches of tasks (a tuning's trials), started
    on the first batch, never more than ``jobs`` nor than ``most`` (the most tasks any
    batch will hold): the standard library's pool forks all its workers at once."""

    def __init__(self, jobs: int, most: int) -> None:
        self.workers = max(1, min(jobs, most))
        self._pool: Any = None

    def __enter__(self) -> LocalPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def _get(self, tasks: Sequence[Task]) -> Any:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        if self._pool is None:
            _warm_up(tasks)
            self._pool = ProcessPoolExecutor(
                max_workers=self.workers,
                mp_context=mp.get_context("fork"),
                initializer=_worker_init,
                initargs=(os.getpid(),),
            )
        return self._pool

    def run(self, tasks: Sequence[Task], on_row: OnRow, stop: StopFlag, batch: int | None = 1) -> None:
        """Every task on the pool (module docstring); a broken pool is replaced. ``batch``:
        runs per batch where the plant batches (:func:`batch_units`; 1: none)."""
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        pending: deque[Unit] = deque(batch_units(tasks, batch, self.workers))
        attempts: Counter[Unit] = Counter()
        jobs = self.workers

        def retry(u: Unit, why: str) -> None:
            attempts[u] += 1
            if attempts[u] >= ATTEMPTS:
                for t in unit_tasks(u):
                    on_row(failed_row(t, f"{why} ({attempts[u]} attempts)", attempts[u]))
            else:
                pending.appendleft(u)

        while pending and not stop.requested:
            pool = self._get(tasks)
            inflight: dict[Any, Unit] = {}
            broken = False
            try:
                while (pending or inflight) and not stop.requested and not broken:
                    while pending and len(inflight) < 2 * jobs:
                        u = pending.popleft()
                        inflight[pool.submit(run_unit, u)] = u
                    done, _ = wait(list(inflight), timeout=0.2, return_when=FIRST_COMPLETED)
                    for f in done:
                        u = inflight.pop(f)
                        try:
                            rows = f.result()
                        except BrokenProcessPool:
                            broken = True
                            retry(u, "worker process died")
                        except Exception as exc:  # noqa: BLE001 - e.g. an unpicklable result
                            for t in unit_tasks(u):
                                on_row(failed_row(t, f"{type(exc).__name__}: {exc}"))
                        else:
                            for row in rows:
                                row["attempts"] = attempts[u] + 1
                                on_row(row)
                if broken:
                    for u in inflight.values():
                        retry(u, "worker process died")
                    inflight.clear()
            finally:
                if stop.requested:
                    _stop_runs(pool, inflight, on_row)
                if stop.requested or broken:
                    self.close()


def run_local(tasks: Sequence[Task], jobs: int, on_row: OnRow, stop: StopFlag, batch: int | None = 1) -> None:
    """Every task on a pool of at most ``jobs`` forked workers, one per task at most
    (module docstring); ``batch``: see :meth:`LocalPool.run`."""
    with LocalPool(jobs, len(tasks)) as pool:
        pool.run(tasks, on_row, stop, batch)


#: Seconds a stopped sweep waits for the runs in flight to end before killing their workers.
STOP_GRACE_S = 10.0


def _stop_runs(pool: Any, inflight: dict[Any, Unit], on_row: OnRow) -> None:
    """After a stop: cancel what has not started, ask the running runs to stop (again
    every half second: a worker between two runs ignores it), keep the rows of runs
    that finished anyway, and kill workers still busy after :data:`STOP_GRACE_S`."""
    from concurrent.futures import wait

    running = [f for f in inflight if not f.cancel()]
    deadline = time.monotonic() + STOP_GRACE_S
    while running and time.monotonic() < deadline:
        _interrupt_workers(pool)
        done, _ = wait(running, timeout=0.5)
        for f in done:
            running.remove(f)
            try:
                rows = f.result()
            except BaseException:  # noqa: BLE001, S112 - a worker stopped or dead on the signal
                continue
            for row in rows:
                if row.get("status") != "interrupted":
                    on_row(row)
    if running:
        for proc in list(getattr(pool, "_processes", {}).values()):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(proc.pid, signal.SIGKILL)


def _interrupt_workers(pool: Any) -> None:
    for proc in list(getattr(pool, "_processes", {}).values()):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(proc.pid, signal.SIGINT)


#: Seconds a Dask scheduler has to answer its first request (a server that accepts the
#: connection and never answers is given up after this), and to answer later ones; and
#: seconds a Dask sweep goes on with its scheduler unreachable, or with no worker and
#: nothing finishing, before it gives up (the runs not done stay for --resume). Both
#: from ``waits.py`` (``$FFOTSMC_CONNECT_TIMEOUT_S``, ``$FFOTSMC_LOST_AFTER_S``).
CONNECT_TIMEOUT_S, LOST_AFTER_S = waits.CONNECT_TIMEOUT_S, waits.LOST_AFTER_S
#: How often the cluster is looked at while waiting for runs (s).
POLL_S = 0.5


def probe_scheduler(scheduler: str) -> None:
    """One request to the scheduler, on an event loop of this call's own, bounded by
    :data:`CONNECT_TIMEOUT_S`: ``distributed.Client`` waits forever on a server that
    accepts the connection and never answers, whatever its ``timeout``."""
    import asyncio

    from ffotsmc_cli.config import ConfigError

    async def probe() -> Any:
        from distributed.comm import connect

        comm = await connect(scheduler, timeout=CONNECT_TIMEOUT_S)
        try:
            await comm.write({"op": "identity", "reply": True})
            return await comm.read()
        finally:
            comm.abort()

    try:
        answer = asyncio.run(asyncio.wait_for(probe(), CONNECT_TIMEOUT_S))
    except TimeoutError:
        raise ConfigError(
            f"--scheduler: no answer from a Dask scheduler at {scheduler} within {CONNECT_TIMEOUT_S:g} s"
        ) from None
    except Exception as exc:  # noqa: BLE001 - OSError, CommClosedError, a bad address (ValueError) ...
        why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ConfigError(f"--scheduler: cannot reach the Dask scheduler at {scheduler}: {why}") from None
    if not isinstance(answer, dict) or answer.get("type") != "Scheduler":
        raise ConfigError(f"--scheduler: {scheduler} answers, but not as a Dask scheduler")


@contextlib.contextmanager
def _quiet_distributed() -> Any:
    """``distributed`` logs a lost connection as tracebacks on stderr; the sweep says
    what happened in one line of its own instead."""
    import logging

    # distributed gives several of its loggers (distributed.client, ...) levels of their
    # own, so each is quietened, not only the parent.
    names = [n for n in logging.root.manager.loggerDict if n.split(".", 1)[0] in ("distributed", "tornado")]
    loggers = [logging.getLogger(n) for n in {*names, "distributed", "tornado", "asyncio"}]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


def run_dask(
    tasks: Sequence[Task], scheduler: str, on_row: OnRow, stop: StopFlag, batch: int | None = 1
) -> str | None:
    """Every task on the Dask cluster at ``scheduler`` (module docstring), a batch of
    runs per Dask task where the plant batches (``batch``, :func:`batch_units`; None:
    :data:`AUTO_BATCH_MAX` a batch at most). Returns None, or one line saying why the
    cluster was given up (scheduler lost, no worker left): the runs it did not report
    are then not rows, so ``--resume`` runs them."""
    import uuid

    from distributed import Client

    from ffotsmc_cli.config import ConfigError

    probe_scheduler(scheduler)
    with _quiet_distributed():
        try:
            client = Client(scheduler, timeout=f"{CONNECT_TIMEOUT_S:g}s")
        except (OSError, TimeoutError) as exc:
            raise ConfigError(f"--scheduler: cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        tag = uuid.uuid4().hex[:8]
        lost: str | None = None
        try:
            by_key: dict[str, Unit] = {}
            futures = []
            for u in batch_units(tasks, batch, max(1, len(tasks) // AUTO_BATCH_MAX)):
                t = unit_tasks(u)[0]
                key = f"ffotsmc-{t.sweep_name}-{tag}-{t.point}-{t.variant}-{len(unit_tasks(u))}"
                by_key[key] = u
                futures.append(client.submit(run_unit, u, key=key, pure=False, retries=1))
            pending = set(futures)
            # Woken by each future's end (the callbacks run on the client's thread), or
            # every POLL_S to look at the stop flag and the cluster: a stop acts at once,
            # not when the next run ends.
            changed = threading.Event()
            for f in futures:
                f.add_done_callback(lambda _: changed.set())
            watch = _ClusterWatch(client, scheduler)
            while pending and not stop.requested and lost is None:
                changed.wait(POLL_S)
                changed.clear()
                done = {f for f in pending if f.status != "pending"}
                pending -= done
                for f in done:
                    u = by_key[f.key]
                    if f.status == "finished":
                        for row in f.result():
                            on_row(row | {"attempts": 1})
                    elif f.status == "error":
                        exc = f.exception()
                        for t in unit_tasks(u):
                            on_row(failed_row(t, f"{type(exc).__name__}: {exc}"))
                    else:  # cancelled or lost with the scheduler: not run, not a result
                        lost = lost or f"lost the Dask scheduler at {scheduler}"
                lost = lost or watch.check(bool(done))
            if pending:
                with contextlib.suppress(Exception):
                    client.cancel(list(pending), asynchronous=False)
        finally:
            with contextlib.suppress(Exception):
                client.close(timeout=5)
    return lost


class _ClusterWatch:
    """Whether a Dask sweep should give up waiting: the scheduler unreachable, or no
    worker and nothing finished, for :data:`LOST_AFTER_S`."""

    def __init__(self, client: Any, scheduler: str) -> None:
        self.client = client
        self.scheduler = scheduler
        self.unreachable_since: float | None = None
        self.idle_since: float | None = None
        self.next_look = 0.0

    def check(self, progressed: bool) -> str | None:
        now = time.monotonic()
        if progressed:
            self.idle_since = None
        if self.client.status != "running":
            self.unreachable_since = self.unreachable_since or now
            if now - self.unreachable_since > LOST_AFTER_S:
                return f"lost the Dask scheduler at {self.scheduler} (unreachable for {LOST_AFTER_S:g} s)"
            return None
        self.unreachable_since = None
        if now < self.next_look:
            return None
        self.next_look = now + 2.0
        try:
            workers = len(self.client.sync(self.client.scheduler.ncores, callback_timeout=CONNECT_TIMEOUT_S))
        except Exception:  # noqa: BLE001 - the scheduler went away between two looks
            self.unreachable_since = self.unreachable_since or now
            return None
        if workers or progressed:
            self.idle_since = None
        else:
            self.idle_since = self.idle_since or now
            if now - self.idle_since > LOST_AFTER_S:
                return f"no Dask worker at {self.scheduler} for {LOST_AFTER_S:g} s"
        return None
