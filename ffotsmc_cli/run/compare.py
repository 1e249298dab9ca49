"""One config, several variants: the runs of a Table-2 comparison, in worker processes.

Each run is a forked worker process of its own (at most ``jobs`` at once) that
sends its :class:`RunResult` back through a pipe. Not ``ProcessPoolExecutor``:
what a measurement tool needs of its workers is what that pool does not give
(``tests/test_trust_compare_signals.py`` checks each, with real processes and
signals):

* a stop reaches every worker. SIGINT or SIGTERM to the parent is passed on
  (SIGTERM) to the workers still running ``GROUP_GRACE_S`` later -- a signal to
  the whole process group (Ctrl-C in a terminal) has reached them already, and a
  second one while a worker closes its log would cut the log short. Each closes
  its log as "interrupted" within a tick, and no further run starts. A worker that
  has not ended ``STOP_GRACE_S`` after that is killed;
* workers die with their parent, even when the parent is SIGKILLed: each asks the
  kernel for SIGTERM when its parent dies (``prctl(PR_SET_PDEATHSIG)``, Linux),
  and where that is not available a thread watches the parent's pid. They do not
  keep the parent's handlers: before and after its run's loop, SIGINT or SIGTERM
  raises KeyboardInterrupt once (a run that has started ends "interrupted", with
  its log closed), and the result is sent with both signals ignored;
* a worker that dies (killed, out of memory) is one "crashed" result with the
  signal as its reason; the others' results stand (the pool's BrokenProcessPool
  lost them all).

Progress (runs done, which are running, elapsed time) goes to stderr through rich
when it is a terminal.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

import ffotsmc_cli.config as C
from ffotsmc_cli.run.controllers import resolve
from ffotsmc_cli.plants.base import plant_class
from ffotsmc_cli.run import run_experiment
from ffotsmc_cli.run.setup import RunResult, StopFlag, utc_stamp, warm_up_for

#: Seconds the parent waits, after a stop, for workers that had the signal too.
GROUP_GRACE_S = 0.5
#: Seconds a worker has to close its log after the stop reached it before it is killed.
STOP_GRACE_S = 5.0
_PR_SET_PDEATHSIG = 1


@dataclass
class Comparison:
    """The runs of a comparison and how it ended."""

    results: list[RunResult] = field(default_factory=list)
    #: "SIGINT" or "SIGTERM" when a signal stopped it, else None.
    stopped_by: str | None = None
    #: Variants never started (after a stop).
    not_run: list[str] = field(default_factory=list)


def die_with_parent(parent: int, sig: int = signal.SIGTERM) -> None:
    """``sig`` to this process when ``parent`` exits: the kernel's PR_SET_PDEATHSIG on
    Linux, else a thread that watches the parent's pid (one of the two, never both:
    a second SIGTERM while the run closes its log would cut the log short). Also the
    sweep's pool workers (``sweep/runner.py``), with SIGKILL."""
    armed = False
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        armed = libc.prctl(_PR_SET_PDEATHSIG, sig, 0, 0, 0) == 0
    if os.getppid() != parent:  # died before prctl took effect
        os.kill(os.getpid(), sig)
        return
    if armed:
        return

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os.kill(os.getpid(), sig)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _interrupt_once(signum: int, frame: object) -> None:
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    raise KeyboardInterrupt(signal.Signals(signum).name)


def _run(exp: C.Experiment, text: str, variant: str, path: Path, label: str, view: Any) -> RunResult:
    """One run of the comparison; ``view`` (a live view) gets a recording of its own."""
    view = None if view is None else view.for_variant(variant)
    return run_experiment(
        exp, text, variant=variant, log_path=path, progress=False, config_label=label, view=view
    )


def _worker(conn: Connection, parent: int, task: tuple | list[tuple]) -> None:
    """One run (a task), or a batch of runs (a list of tasks, ``run/batch.py``, one thread)."""
    # Not the parent's handlers (module docstring); the run's StopFlag replaces these
    # while its loop runs.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _interrupt_once)
    die_with_parent(parent)
    try:
        if isinstance(task, list):
            msg: tuple = ("batch", _run_batch(task))
        else:
            exp, text, variant, path, label, view = task
            msg = ("ok", _run(exp, text, variant, path, label, view))
    except BaseException as exc:  # noqa: BLE001 - reported to the parent as a failed run
        msg = ("error", f"{type(exc).__name__}: {exc}")
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)  # the run is over: nothing left to stop
    with contextlib.suppress(OSError, EOFError):  # the parent may be gone (then so is the pipe)
        conn.send(msg)
    conn.close()


def _run_batch(tasks: list[tuple]) -> list[tuple[str, Any]]:
    """The tasks as one batch on one thread: per task ("ok", its RunResult) or ("error",
    why it could not start or crashed)."""
    from ffotsmc_cli.run.batch import BatchRun, run_batch

    done = run_batch([BatchRun(*t[:5]) for t in tasks], threads=1)
    return [
        ("error", f"{type(r).__name__}: {r}") if isinstance(r, BaseException) else ("ok", r) for r in done
    ]


def _failed(exp: C.Experiment, variant: str, path: Path, status: str, reason: str) -> RunResult:
    return RunResult(
        name=exp.name,
        variant=variant,
        log_path=str(path),
        samples=0,
        planned_samples=0,
        h=exp.run.sample_time_s,
        status=status,
        reason=reason,
        wall_s=0.0,
        joint_names=[],
    )


class _Progress:
    """Runs done / total on stderr (rich), with the variants running; nothing if disabled."""

    def __init__(self, enabled: bool, total: int) -> None:
        self._bar = None
        if enabled:
            from rich.console import Console
            from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

            self._bar = Progress(
                SpinnerColumn(),
                TextColumn("compare"),
                BarColumn(),
                TextColumn("{task.completed}/{task.total} runs"),
                TimeElapsedColumn(),
                TextColumn("{task.description}"),
                console=Console(stderr=True),
                transient=True,
            )
            self._bar.start()
            self._task = self._bar.add_task("", total=total)

    def update(self, done: int, running: list[str]) -> None:
        if self._bar is not None:
            self._bar.update(self._task, completed=done, description=", ".join(running))

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()


def run_variants(
    exp: C.Experiment,
    config_text: str,
    variants: list[str],
    *,
    log_dir: str | Path | None = None,
    jobs: int | None = None,
    config_label: str = "",
    progress: bool | None = None,
    view: Any = None,
    batch: bool | None = None,
) -> Comparison:
    """Run the same experiment once per variant (everything else identical).

    Logs go to ``<log_dir>/<name>-compare-<stamp>/<VARIANT>.mcap``. Runs go to worker
    processes (module docstring), one after the other for a wall-clock plant (one
    arm: never two runs on its bus at once) or with ``jobs = 1``. ``progress``:
    None = when stderr is a terminal. ``view``: a live view (``viewer.live.LiveViewSpec``),
    one recording per run. ``batch`` (None: where the plant batches): a MuJoCo
    config's runs are shared among ``jobs`` worker processes, each running its share
    as one batch on one thread (``run/batch.py``; the same logs and numbers, with the
    guarantees above per worker), or with ``jobs = 1`` as one batch in this process;
    False: a worker process per run. ``benchmarks/bench_batch.py`` times both.
    """
    from ffotsmc_cli.run.batch import batch_refusal

    variants = list(dict.fromkeys(resolve(exp, v)[1] for v in variants))  # checked before forking
    folder = _claim_folder(Path(log_dir or exp.log.dir), f"{exp.name}-compare-{utc_stamp()}")
    tasks = [(exp, config_text, v, folder / f"{v}.mcap", config_label, view) for v in variants]
    jobs = max(1, jobs or min(len(tasks), os.cpu_count() or 1))
    if batch is not False and batch_refusal(exp, view) is None:
        return run_batched(tasks, jobs=jobs, progress=progress)
    return run_tasks(tasks, jobs=jobs, progress=progress)


#: The most runs one worker's batch takes in :func:`run_batched` (each run holds its
#: reference, arm and log writer in memory; a sweep's batches have the same bound).
BATCH_MAX = 20


def run_batched(tasks: list[tuple], *, jobs: int, progress: bool | None = None) -> Comparison:
    """Tasks of one MuJoCo arm (``run.batch.batch_refusal`` is None for each) in batches
    (``run/batch.py``): shared among ``jobs`` worker processes, one batch of at most
    :data:`BATCH_MAX` runs each at a time, with the guarantees of the module
    docstring per worker; with ``jobs = 1`` one batch in this process. The same logs
    and numbers as :func:`run_tasks`. A batch's runs share their worker: one that dies
    (killed, out of memory) is a "crashed" result for each run of its batch."""
    from ffotsmc_cli.run.batch import split

    if jobs <= 1 or len(tasks) == 1 or "fork" not in mp.get_all_start_methods():
        return _in_batch(tasks, 1)
    warm_up_for(tasks[0][0])  # the workers inherit the compiled kernels
    groups = split([1] * len(tasks), max(jobs, -(-len(tasks) // BATCH_MAX)))
    bar = _Progress(sys.stderr.isatty() if progress is None else progress, len(tasks))
    try:
        return _parallel(tasks, jobs, bar.update, groups)
    finally:
        bar.close()


def _in_batch(tasks: list[tuple], threads: int | None) -> Comparison:
    """The tasks as one batch in this process (``run/batch.py``), on ``threads`` threads;
    a run that could not start or crashed is a "crashed" result, as a worker's is."""
    from ffotsmc_cli.run.batch import BatchRun, run_batch

    out = Comparison()
    with StopFlag() as stop:
        done = run_batch([BatchRun(*t[:5]) for t in tasks], threads=threads, stop=stop)
    for (exp, _, v, path, _, _), res in zip(tasks, done, strict=True):
        if isinstance(res, BaseException):
            res = _failed(exp, v, path, "crashed", f"{type(res).__name__}: {res}")
        out.results.append(res)
    out.stopped_by = stop.requested
    _like_siblings(out.results)
    return out


def _like_siblings(results: list[RunResult]) -> None:
    """A run that never started or whose worker died never said what its plant is: the
    same as its siblings' (joint names, revolute joints, planned samples)."""
    model = next((r for r in results if r.joint_names), None)
    for r in results:
        if model is not None and not r.joint_names:
            r.joint_names, r.revolute = model.joint_names, model.revolute
            r.planned_samples = model.planned_samples


def _claim_folder(parent: Path, name: str) -> Path:
    """A new folder ``parent/name`` (``name-1``, ``name-2``, ... if taken), created here:
    ``mkdir`` claims it atomically, so two compares started in the same second never
    share one (an existence check before creating it let them, and their logs collided)."""
    parent.mkdir(parents=True, exist_ok=True)
    for i in range(10_000):
        folder = parent / (name if i == 0 else f"{name}-{i}")
        try:
            folder.mkdir()
            return folder
        except FileExistsError:
            continue
    raise FileExistsError(17, "no free compare folder name", str(parent / name))


def run_tasks(tasks: list[tuple], *, jobs: int, progress: bool | None = None) -> Comparison:
    """Run prepared tasks ``(exp, config_text, variant, log_path, label, view)`` with the
    guarantees of the module docstring; one after the other when any task's plant runs
    on the wall clock (one arm) or ``jobs = 1``. Also ``compare`` of several configs
    (``tune/compare.py``), where every task has its own experiment."""
    wall = any(plant_class(t[0].plant.type).clock == "wall" for t in tasks)
    bar = _Progress(sys.stderr.isatty() if progress is None else progress, len(tasks))
    try:
        if wall or jobs <= 1 or len(tasks) == 1 or "fork" not in mp.get_all_start_methods():
            return _serial(tasks, bar.update)
        warm_up_for(tasks[0][0])  # the workers inherit the compiled kernels
        return _parallel(tasks, jobs, bar.update)
    finally:
        bar.close()


def _serial(tasks: list[tuple], update: Callable[[int, list[str]], None]) -> Comparison:
    """In this process: each run's own stop flag ends it; none starts after a stop."""
    out = Comparison()
    with StopFlag() as stop:
        for n, (exp, text, v, path, label, view) in enumerate(tasks):
            if stop.requested:
                out.stopped_by = stop.requested
                out.not_run = [t[2] for t in tasks[n:]]
                break
            update(n, [v])
            res = _run(exp, text, v, path, label, view)
            out.results.append(res)
            update(n + 1, [])
            if res.status == "interrupted":
                out.stopped_by = "SIGTERM" if res.reason.startswith("SIGTERM") else "SIGINT"
                out.not_run = [t[2] for t in tasks[n + 1 :]]
                break
    return out


def _parallel(
    tasks: list[tuple],
    jobs: int,
    update: Callable[[int, list[str]], None],
    groups: list[list[int]] | None = None,
) -> Comparison:
    """The tasks in worker processes, at most ``jobs`` at once: each task a worker of its
    own, or with ``groups`` (lists of task indices) each group one worker that runs its
    tasks as one batch (``run/batch.py``)."""
    ctx = mp.get_context("fork")
    parent = os.getpid()
    out = Comparison()
    done: dict[int, RunResult] = {}  # by task index: a variant may run more than once (repeats)
    units = [[i] for i in range(len(tasks))] if groups is None else [list(g) for g in groups]
    pending = [(ids, tasks[ids[0]] if groups is None else [tasks[i] for i in ids]) for ids in units]
    running: dict[Connection, tuple[mp.process.BaseProcess, list[int], Any]] = {}
    stop_seen_at: float | None = None  # when the parent saw the stop
    stop_sent_at: float | None = None  # when it passed the stop on

    def one(i: int, kind: str, payload: Any, proc: mp.process.BaseProcess) -> None:
        task = tasks[i]
        v, path = task[2], task[3]
        if kind == "ok":
            done[i] = payload
            if payload.status == "interrupted" and not stop.requested:
                # A signal to the whole group (Ctrl-C in a terminal) reached this worker first.
                stop.requested = "SIGTERM" if payload.reason.startswith("SIGTERM") else "SIGINT"
        elif kind == "error":
            # KeyboardInterrupt before the run's loop began: a stop, not a failure.
            status = (
                "interrupted" if stop.requested and payload.startswith("KeyboardInterrupt") else "crashed"
            )
            done[i] = _failed(task[0], v, path, status, payload)
        else:
            code = proc.exitcode
            how = f"killed by {signal.Signals(-code).name}" if code and code < 0 else f"exit code {code}"
            # Killed by the stop (before its run had a stop flag, or after the grace time).
            status = "interrupted" if stop.requested else "crashed"
            done[i] = _failed(task[0], v, path, status, f"worker process died ({how})")

    def finish(conn: Connection) -> None:
        proc, ids, _ = running.pop(conn)
        try:
            kind, payload = conn.recv()
        except (EOFError, OSError):
            kind, payload = "died", None
        conn.close()
        proc.join(timeout=STOP_GRACE_S)
        if kind == "batch":
            for i, (k, p) in zip(ids, payload, strict=True):
                one(i, k, p, proc)
        else:  # one run's result, or what ended the worker (for each of its runs)
            for i in ids:
                one(i, kind, payload, proc)

    def names(unit: Any) -> list[str]:
        return [t[2] for t in unit] if isinstance(unit, list) else [unit[2]]

    with StopFlag() as stop:
        while pending or running:
            now = time.monotonic()
            if stop.requested and stop_seen_at is None:
                out.stopped_by = stop.requested
                out.not_run = [v for _, u in pending for v in names(u)]
                pending.clear()
                stop_seen_at = now
            if stop_seen_at is not None and stop_sent_at is None and now - stop_seen_at >= GROUP_GRACE_S:
                stop_sent_at = now
                for proc, _, _ in running.values():
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(proc.pid, signal.SIGTERM)
            while pending and len(running) < jobs and not stop.requested:
                ids, unit = pending.pop(0)
                recv, send = ctx.Pipe(duplex=False)
                name = f"compare-{'+'.join(names(unit))}"
                proc = ctx.Process(target=_worker, args=(send, parent, unit), name=name)
                proc.start()
                send.close()
                running[recv] = (proc, ids, unit)
            update(len(done), [v for _, _, u in running.values() for v in names(u)])
            for conn in wait(list(running), timeout=0.1):
                finish(conn)  # type: ignore[arg-type]
            if stop_sent_at is not None and time.monotonic() - stop_sent_at > STOP_GRACE_S:
                for proc, _, _ in running.values():
                    proc.kill()
    update(len(done), [])
    out.results = [done[i] for i in range(len(tasks)) if i in done]
    _like_siblings(out.results)
    return out
