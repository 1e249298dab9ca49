"""The 2 ms control loop in lock-step with a simulated plant, and its result.

Each tick k (t = k h): measure (x, xdot), sample the reference, run the
controller, log the tick, apply the torque and advance the plant one period.
A run ends when the samples are done ("completed"), on SIGINT ("interrupted"),
or when the state or torque stops being finite ("diverged"). The log is closed
properly in every case, so it is valid up to the last tick.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime, UTC
from pathlib import Path

import numpy as np

from ffotsmc_cli import __version__
import ffotsmc_cli.config as C
from ffotsmc_cli.analysis.mae import mae_deg_mm
from ffotsmc_cli.run.setup import duration_s, make_backend, make_controller, make_trajectory
from ffotsmc_cli.control.controller import canonical_variant
from ffotsmc_cli.logs import LogWriter, git_revision


@dataclass
class RunResult:
    """What a finished run reports (picklable, for parallel compare)."""

    name: str
    variant: str
    log_path: str
    samples: int
    planned_samples: int
    h: float
    status: str
    reason: str
    wall_s: float
    joint_names: list[str]
    mae: dict[str, float] = field(default_factory=dict)  # row -> deg or mm
    #: Per joint: revolute (MAE in deg) or prismatic (mm).
    revolute: list[bool] = field(default_factory=list)
    #: Loop timing statistics (hardware runs): e.g. jitter_p50_us, missed_deadlines.
    timing: dict[str, float] = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return self.samples * self.h

    @property
    def real_time_factor(self) -> float:
        return self.duration_s / self.wall_s if self.wall_s > 0 else math.inf


class StopFlag:
    """Set by SIGINT (and SIGTERM) while a run is active; restores handlers after."""

    def __init__(self) -> None:
        self.requested: str | None = None
        self._old: dict[int, object] = {}

    def _handler(self, signum, frame) -> None:  # noqa: ANN001
        self.requested = signal.Signals(signum).name

    def __enter__(self) -> StopFlag:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc) -> None:  # noqa: ANN002
        for sig, old in self._old.items():
            signal.signal(sig, old)  # type: ignore[arg-type]


def utc_stamp() -> str:
    return datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")


def default_log_path(exp: C.Experiment, log_dir: str | None = None) -> Path:
    base = Path(log_dir or exp.log.dir) / f"{exp.name}-{utc_stamp()}.mcap"
    path, i = base, 1
    while path.exists():
        path = base.with_name(f"{base.stem}-{i}.mcap")
        i += 1
    return path


class _Progress:
    """A rich progress bar on a terminal; nothing otherwise."""

    def __init__(self, enabled: bool, total: int, label: str) -> None:
        self._bar = None
        if enabled:
            from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

            self._bar = Progress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                TextColumn("{task.completed}/{task.total} samples"),
                TimeRemainingColumn(),
                transient=True,
            )
            self._bar.start()
            self._task = self._bar.add_task(label, total=total)

    def update(self, done: int) -> None:
        if self._bar is not None:
            self._bar.update(self._task, completed=done)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()


def run_metadata(exp: C.Experiment, variant: str, backend, planned: int, config_label: str) -> dict[str, str]:  # noqa: ANN001
    """The ``ffotsmc`` metadata record of a run's log (see ``log.py``)."""
    n = exp.n_joints
    orders = exp.controller.orders_for(variant).per_joint(n)
    meta = {
        "name": exp.name,
        "version": __version__,
        "git_revision": git_revision(Path(__file__).resolve().parent),
        "variant": variant,
        "sample_time_s": repr(exp.run.sample_time_s),
        "n_joints": str(n),
        "joint_names": json.dumps(list(backend.joint_names)),
        "revolute": json.dumps(list(backend.revolute)),
        "plant": exp.plant.type,
        "config": config_label,
        "orders": json.dumps({k: v.tolist() for k, v in orders.items()}),
        "planned_samples": str(planned),
        "started_utc": datetime.now(UTC).isoformat(),
        "python": sys.version.split()[0],
        "pid": str(os.getpid()),
    }
    # A backend may describe itself further (e.g. its URDF, for the 3D replay).
    meta.update({k: str(v) for k, v in getattr(backend, "log_metadata", lambda: {})().items()})
    return meta


def sample_reference(traj, samples: int, h: float):  # noqa: ANN001
    """x_d, xdot_d, xddot_d at t = k h for k < samples, each (samples, n)."""
    n = traj.n_joints
    out = np.empty((3, samples, n))
    for k in range(samples):
        x, v, a = traj.sample(k * h)
        out[0, k], out[1, k], out[2, k] = x, v, a
    return out[0], out[1], out[2]


def run_experiment(
    exp: C.Experiment,
    config_text: str,
    *,
    variant: str | None = None,
    log_path: str | Path | None = None,
    progress: bool | None = None,
    config_label: str = "",
) -> RunResult:
    """Run one simulated experiment, logging every tick; see the module docstring."""
    variant = canonical_variant(variant or exp.controller.variant)
    h = exp.run.sample_time_s
    backend = make_backend(exp)
    try:
        traj = make_trajectory(exp)
        ctrl = make_controller(exp, variant)
        n = exp.n_joints
        planned = round(duration_s(exp, traj) / h)
        path = Path(log_path) if log_path else default_log_path(exp)
        # The reference is sampled up front: the loop then only takes rows, and
        # the desired end-effector path is one batch of forward kinematics.
        ref_x, ref_v, ref_a = sample_reference(traj, planned, h)
        fk = getattr(backend, "forward_kinematics", None)
        has_ee = fk is not None
        ref_ee = fk(ref_x) if has_ee else None
        meta = run_metadata(exp, variant, backend, planned, config_label)
        writer = LogWriter(
            path,
            n_joints=n,
            with_ee=has_ee,
            metadata=meta,
            config_text=config_text,
            start_time_ns=time.time_ns(),
            chunk_size=exp.log.chunk_size_bytes,
        )
    except BaseException:
        backend.close()
        raise
    if progress is None:
        progress = sys.stderr.isatty()
    bar = _Progress(progress, planned, f"{exp.name} {variant}")
    errors = np.zeros((planned, n))
    ee_err = np.zeros((planned, 3)) if has_ee else None
    status, reason, done = "completed", "", 0
    wall0 = time.perf_counter()
    perf = time.perf_counter
    try:
        # Overflow on the way to inf/NaN is detected below; numpy's warnings would
        # only clutter the one-line message the user gets.
        with StopFlag() as stop, np.errstate(over="ignore", invalid="ignore"):
            for k in range(planned):
                if stop.requested:
                    status, reason = "interrupted", f"{stop.requested} after {k} samples"
                    break
                t = k * h
                x, xdot = backend.measure()
                x_d, xdot_d, xddot_d = ref_x[k], ref_v[k], ref_a[k]
                c0 = perf()
                d = ctrl.step(x, xdot, x_d, xddot_d)
                compute = perf() - c0
                if has_ee:
                    ee, ee_d = backend.end_effector(), ref_ee[k]
                else:
                    ee = ee_d = None
                writer.write(
                    k,
                    t,
                    (
                        x,
                        xdot,
                        x_d,
                        xdot_d,
                        xddot_d,
                        d.e,
                        d.s,
                        d.u,
                        d.tau,
                        d.x1_hat,
                        d.x2_hat,
                        d.x3_hat,
                        d.psi_hat,
                    ),
                    ee,
                    ee_d,
                    h,
                    compute,
                    0.0,
                    False,
                )
                if not math.isfinite(float(x.sum() + xdot.sum() + d.tau.sum())):
                    status = "diverged"
                    reason = f"non-finite state or torque at sample {k} (t = {t:.3f} s)"
                    break
                errors[k] = d.e
                if ee_err is not None:
                    np.subtract(ee, ee_d, out=ee_err[k])
                backend.apply(d.tau)
                done = k + 1
                if progress and k % 100 == 0:
                    bar.update(k)
    except KeyboardInterrupt:
        status, reason = "interrupted", f"KeyboardInterrupt after {done} samples"
    except BaseException as exc:
        # Not a normal end: the log must not claim "completed" (and compare will
        # not rank it). The exception goes on to the CLI, which prints one line.
        status, reason = "crashed", f"{type(exc).__name__}: {exc} after {done} samples"
        raise
    finally:
        bar.close()
        wall = perf() - wall0
        mae = mae_deg_mm(
            errors[:done],
            list(backend.revolute),
            list(backend.joint_names),
            None if ee_err is None else ee_err[:done],
        )
        try:
            writer.finish(status, reason, extra={"mae": mae, "wall_s": f"{wall:.6f}"})
        finally:
            backend.close()
    return RunResult(
        name=exp.name,
        variant=variant,
        log_path=str(path),
        samples=done,
        planned_samples=planned,
        h=h,
        status=status,
        reason=reason,
        wall_s=wall,
        joint_names=list(backend.joint_names),
        mae=mae,
        revolute=list(backend.revolute),
    )


def _run_one(args: tuple) -> RunResult:
    exp, text, variant, path, label = args
    return run_experiment(exp, text, variant=variant, log_path=path, progress=False, config_label=label)


def run_variants(
    exp: C.Experiment,
    config_text: str,
    variants: list[str],
    *,
    log_dir: str | Path | None = None,
    jobs: int | None = None,
    config_label: str = "",
) -> list[RunResult]:
    """Run the same experiment once per variant (everything else identical).

    Runs go to parallel processes when more than one core is available; logs go to
    ``<log_dir>/<name>-compare-<stamp>/<VARIANT>.mcap``. Ctrl-C (SIGINT, SIGTERM)
    stops the runs in progress (each closes its log as "interrupted") and starts
    no further one; the results returned are those of the runs that started.
    """
    from concurrent.futures import ProcessPoolExecutor

    variants = list(dict.fromkeys(canonical_variant(v) for v in variants))  # no duplicates
    for v in variants:
        exp.controller.orders_for(v)  # "custom" without orders fails here, before forking
    folder = Path(log_dir or exp.log.dir) / f"{exp.name}-compare-{utc_stamp()}"
    i = 1
    while folder.exists():
        folder = folder.with_name(f"{exp.name}-compare-{utc_stamp()}-{i}")
        i += 1
    tasks = [(exp, config_text, v, folder / f"{v}.mcap", config_label) for v in variants]
    jobs = max(1, jobs or min(len(tasks), os.cpu_count() or 1))
    results: list[RunResult] = []
    if jobs <= 1 or len(tasks) == 1:
        for task in tasks:
            results.append(_run_one(task))
            if results[-1].status == "interrupted":
                break
        return results
    # SIGINT from a terminal reaches the workers too, which close their logs; the
    # parent only stops handing out the runs not yet started.
    with StopFlag() as stop, ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(_run_one, t) for t in tasks]
        while not all(f.done() for f in futures):
            if stop.requested or any(
                f.done()
                and not f.cancelled()
                and f.exception() is None
                and f.result().status == "interrupted"
                for f in futures
            ):
                for f in futures:
                    f.cancel()
                break
            time.sleep(0.05)
        return [f.result() for f in futures if not f.cancelled()]
