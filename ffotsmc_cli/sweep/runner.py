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

Ctrl-C or SIGTERM stops handing out runs, asks the running ones to stop (they
close their logs as "interrupted"; such runs are not written, so ``--resume``
runs them again) and returns within a few seconds.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import tempfile
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ffotsmc_cli.config.overrides import Override
from ffotsmc_cli.run.compare import die_with_parent
from ffotsmc_cli.run.setup import StopFlag

#: How often a run is given to a (new) local worker before it is written as failed.
ATTEMPTS = 3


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
        if task.log_dir is not None:
            log_path = Path(task.log_dir) / f"p{task.point:05d}-{task.variant}.mcap"
        else:
            tmp = tempfile.mkdtemp(prefix="ffotsmc-sweep-")
            log_path = Path(tmp) / "run.mcap"
        res = run_experiment(
            exp,
            text,
            variant=task.variant,
            log_path=log_path,
            progress=False,
            config_label=f"sweep {task.sweep_name} point {task.point}",
            overwrite=True,
        )
    except ConfigError as exc:
        return row | {"status": "failed", "reason": f"config: {exc}"}
    except Exception as exc:  # noqa: BLE001 - the run's own failure is a row, not a crash of the sweep
        return row | {"status": "crashed", "reason": f"{type(exc).__name__}: {exc}"}
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return row | {
        "status": res.status,
        "reason": res.reason,
        "samples": res.samples,
        "planned": res.planned_samples,
        "wall_s": res.wall_s,
        "log_path": str(log_path) if task.log_dir is not None else None,
        "mae": res.mae,
        "max_error": res.peak,
    }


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


def run_local(tasks: Sequence[Task], jobs: int, on_row: OnRow, stop: StopFlag) -> None:
    """Every task on a pool of ``jobs`` forked workers (module docstring)."""
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    pending: deque[Task] = deque(tasks)
    attempts: Counter[Task] = Counter()
    ctx = mp.get_context("fork")
    _warm_up(tasks)

    def retry(t: Task, why: str) -> None:
        attempts[t] += 1
        if attempts[t] >= ATTEMPTS:
            on_row(failed_row(t, f"{why} ({attempts[t]} attempts)", attempts[t]))
        else:
            pending.appendleft(t)

    while pending and not stop.requested:
        pool = ProcessPoolExecutor(
            max_workers=jobs, mp_context=ctx, initializer=_worker_init, initargs=(os.getpid(),)
        )
        inflight: dict[Any, Task] = {}
        broken = False
        try:
            while (pending or inflight) and not stop.requested and not broken:
                while pending and len(inflight) < 2 * jobs:
                    t = pending.popleft()
                    inflight[pool.submit(run_task, t)] = t
                done, _ = wait(list(inflight), timeout=0.2, return_when=FIRST_COMPLETED)
                for f in done:
                    t = inflight.pop(f)
                    try:
                        row = f.result()
                    except BrokenProcessPool:
                        broken = True
                        retry(t, "worker process died")
                    except Exception as exc:  # noqa: BLE001 - e.g. an unpicklable result
                        on_row(failed_row(t, f"{type(exc).__name__}: {exc}"))
                    else:
                        row["attempts"] = attempts[t] + 1
                        on_row(row)
            if broken:
                for t in inflight.values():
                    retry(t, "worker process died")
                inflight.clear()
        finally:
            if stop.requested:
                _stop_runs(pool, inflight, on_row)
            pool.shutdown(wait=True, cancel_futures=True)


#: Seconds a stopped sweep waits for the runs in flight to end before killing their workers.
STOP_GRACE_S = 10.0


def _stop_runs(pool: Any, inflight: dict[Any, Task], on_row: OnRow) -> None:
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
                row = f.result()
            except BaseException:  # noqa: BLE001, S112 - a worker stopped or dead on the signal
                continue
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


def run_dask(tasks: Sequence[Task], scheduler: str, on_row: OnRow, stop: StopFlag) -> None:
    """Every task on the Dask cluster at ``scheduler`` (module docstring)."""
    import uuid

    from distributed import Client, as_completed

    try:
        client = Client(scheduler, timeout="10s")
    except (OSError, TimeoutError) as exc:
        from ffotsmc_cli.config import ConfigError

        raise ConfigError(f"--scheduler: cannot reach the Dask scheduler at {scheduler}: {exc}") from None
    tag = uuid.uuid4().hex[:8]
    try:
        by_key: dict[str, Task] = {}
        futures = []
        for t in tasks:
            key = f"ffotsmc-{t.sweep_name}-{tag}-{t.point}-{t.variant}"
            by_key[key] = t
            futures.append(client.submit(run_task, t, key=key, pure=False, retries=1))
        done = as_completed(futures)
        for f in done:
            t = by_key[f.key]
            if f.status == "finished":
                on_row(f.result() | {"attempts": 1})
            else:
                exc = f.exception()
                on_row(failed_row(t, f"{type(exc).__name__}: {exc}"))
            if stop.requested:
                client.cancel([g for g in futures if not g.done()])
                break
    finally:
        client.close()
