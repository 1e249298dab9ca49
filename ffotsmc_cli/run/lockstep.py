"""The 2 ms control loop in lock-step with a simulated plant.

Each tick k (t = k h): measure (x, xdot), run the controller on the sampled
reference, apply the torque (the plant advances one period and says what it
applied), hand the applied torque back to the controller for the SPO, log the
tick. A run ends when the samples are done ("completed"), on SIGINT or SIGTERM
("interrupted"), when the state or torque stops being finite or the run stops
tracking ("diverged": |e| above ``limits.tracking_error_max`` or x outside the
position limits, ``run/safety.py``), or on an exception ("crashed", never
ranked). The log is closed properly in every case, so it is valid up to the last
tick.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from ffotsmc_cli.analysis.mae import mae_deg_mm, peak_deg_mm
from ffotsmc_cli.run.safety import NOT_FINITE, run_limits
from ffotsmc_cli.run.setup import RunResult, Session, StopFlag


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


def run_lockstep(session: Session, *, progress: bool | None = None) -> RunResult:
    """Run a prepared session on a lock-step plant, logging every tick; see the module docstring."""
    plant, ctrl = session.plant, session.controller
    h, planned, n = session.h, session.planned, plant.n_joints
    ref_x, ref_a = session.ref_x, session.ref_a
    has_ee = session.ref_ee is not None
    ref_ee = session.ref_ee
    if progress is None:
        progress = sys.stderr.isatty()
    bar = _Progress(progress, planned, f"{session.name} {session.variant}")
    errors = np.zeros((planned, n))
    ee_err = np.zeros((planned, 3)) if has_ee else None
    status, reason, done = "completed", "", 0
    perf = time.perf_counter
    wall0 = perf()
    log, measure, apply, step, applied = session.log, plant.measure, plant.apply, ctrl.step, ctrl.applied
    end_effector = plant.end_effector
    row_x, row_xdot, row_ee = session.row_x, session.row_xdot, session.row_ee
    ee = row_ee if has_ee else None
    limits = run_limits(session.exp, plant)
    check = limits.tick_check(errors, ref_ee, ee_err)
    try:
        # Overflow on the way to inf/NaN is detected below; numpy's warnings would
        # only clutter the one-line message the user gets.
        with StopFlag() as stop, np.errstate(over="ignore", invalid="ignore"):
            for k in range(planned):
                if stop.requested:
                    status, reason = "interrupted", f"{stop.requested} after {k} samples"
                    break
                # Into the log row (copies: a plant's sensor buffers move on when it applies the torque).
                x, xdot = measure()
                row_x[:] = x
                row_xdot[:] = xdot
                x, xdot = row_x, row_xdot
                c0 = perf()
                d = step(x, xdot, ref_x[k], ref_a[k])
                compute = perf() - c0
                if has_ee:
                    row_ee[:] = end_effector()
                bad = check(k, x, xdot, d.tau, d.e, ee)  # and errors[k], ee_err[k] for the tables
                if bad:  # not finite, or [limits]: it no longer tracks
                    log(k, x, xdot, d, d.tau, ee, h, compute)
                    status = "diverged"
                    if bad == NOT_FINITE:
                        reason = f"non-finite state or torque at sample {k} (t = {k * h:.3f} s)"
                    else:
                        reason = limits.violation(k, h, x, d.e)
                    break
                try:
                    tau = apply(d.tau)
                except BaseException:
                    log(k, x, xdot, d, d.tau, ee, h, compute)  # as commanded: the plant failed on it
                    raise
                applied(tau)
                log(k, x, xdot, d, tau, ee, h, compute)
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
            list(plant.revolute),
            list(plant.joint_names),
            None if ee_err is None else ee_err[:done],
        )
        try:
            session.finish(status, reason, extra={"mae": mae, "wall_s": f"{wall:.6f}"})
        finally:
            plant.close()
    peak = peak_deg_mm(errors[:done], list(plant.revolute), None if ee_err is None else ee_err[:done])
    return session.result(status, reason, done, wall, mae, peak=peak)
