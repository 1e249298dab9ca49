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

Two forms of the same tick. Where the plant and the controller both declare
compiled parts (a simulated arm, ``plants/arm_model.py``, with no external
torque; the built-in controllers, ``control/base.py``), each tick is one compiled
call, :func:`_arm_tick` (sensors, controller, check, drive), then the record and
the engine's physics step; any other plant or controller runs the generic loop
of Python calls through the ``Plant`` and ``Controller`` interfaces. Both call the same
kernels in the same order and write the same log to the bit
(``tests/test_jit.py``); the compiled form exists because, on a 7-joint arm,
Python's cost per call decides the speed (``ffotsmc_cli/jit.py``,
``benchmarks/bench_sim7.py``).
"""

from __future__ import annotations

import sys
import time
from typing import Any, NamedTuple

import numpy as np

from ffotsmc_cli.analysis.mae import mae_deg_mm, peak_deg_mm
from ffotsmc_cli.control.base import controller_applied, controller_step, plain
from ffotsmc_cli.jit import kernel, warm_up_with
from ffotsmc_cli.plants.arm_model import DriveState, SensorState, drive_clip, sense
from ffotsmc_cli.run.safety import NOT_FINITE, check_tick, run_limits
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


class CheckState(NamedTuple):
    """The tick check's state (:func:`check_tick`): bounds, and where it records the errors."""

    bounds: np.ndarray
    errors: np.ndarray
    ee_errors: np.ndarray


class PerturbationState(NamedTuple):
    """A ``[perturbation]`` without extra delay, as :func:`_arm_tick` adds it
    (``plants/perturbed.py``; ``run/batch.py`` draws it): the noise draws of every
    tick (planned, 2, n: position, velocity) and their standard deviations, whether
    there is noise; the external torque of every period (planned, n) and whether
    there is one; where the drive's own torque goes when there is."""

    noise: np.ndarray
    pos_std: np.ndarray
    vel_std: np.ndarray
    noisy: bool
    ext: np.ndarray
    has_ext: bool
    applied: np.ndarray


def no_perturbation(n: int) -> PerturbationState:
    """The perturbation of a plain arm: nothing is added."""
    return PerturbationState(
        np.zeros((0, 2, n)), np.zeros(n), np.zeros(n), False, np.zeros((0, n)), False, np.zeros(n)
    )


@kernel
def _arm_tick(
    k: int,
    q: np.ndarray,
    ee_true: np.ndarray,
    sensors: Any,
    check: Any,
    drive: Any,
    pert: Any,
    ref3: np.ndarray,
    ref_ee: np.ndarray,
    sig: np.ndarray,
    e_row: int,
    tau_row: int,
    row_ee: np.ndarray,
    row_ee_d: np.ndarray,
    ctrl: Any,
) -> int:
    """Tick k of a simulated arm, compiled whole: the steps of the generic loop below
    (the state arguments are the plain forms of :class:`SensorState`, :class:`CheckState`,
    :class:`DriveState` and the controller's compiled part: ``control.base.plain``;
    ``e_row``, ``tau_row``: where the controller's e and tau are in ``sig``)
    in its order, through the same kernels, up to the physics. The sensors take the
    state the engine reached at the end of the last period (``q``, ``ee_true``), the
    controller (whichever registered its kernels, ``control/base.py``) reads them and
    the reference and writes its signals into the log row ``sig`` (joint signals, n),
    the tick is checked (and its errors recorded), and the drive clips the torque
    into the engine's joint-torque array, the controller hearing of a clipped one.
    Returns 0, or the check's NOT_FINITE / OUT_OF_LIMITS (the torque is then not
    applied).

    ``pert`` (the plain form of a :class:`PerturbationState`) adds a perturbed arm's
    steps where ``plants/perturbed.py`` adds them on the generic loop (no extra
    delay): white noise on the reading (``x += z * std``, the draws of tick k) before
    the controller, and with an external torque the joint torque = the drive's +
    tau_ext(k), the controller told of the drive's torque (which the log records).
    :func:`no_perturbation` adds nothing, and the tick is the plain arm's."""
    sensors, check = SensorState(*sensors), CheckState(*check)
    drive, pert = DriveState(*drive), PerturbationState(*pert)
    x, xdot = sig[0], sig[1]
    n = x.shape[0]
    sense(k, q, ee_true, sensors, x, xdot, row_ee)
    if pert.noisy:
        z = pert.noise[k]
        for j in range(n):
            x[j] = x[j] + z[0, j] * pert.pos_std[j]
        for j in range(n):
            xdot[j] = xdot[j] + z[1, j] * pert.vel_std[j]
    ref = ref3[k]
    for i in range(3):
        for j in range(n):
            sig[2 + i, j] = ref[i, j]
        row_ee_d[i] = ref_ee[k, i]
    controller_step(x, xdot, ref[0], ref[1], ref[2], ctrl)
    tau = sig[tau_row]
    bad = check_tick(k, x, xdot, tau, sig[e_row], check.bounds, check.errors, row_ee, ref_ee, check.ee_errors)
    if bad:
        return bad
    tau_joint = drive.tau_joint
    if pert.has_ext:
        a = pert.applied
        drive_clip(tau, drive.limit, a)
        controller_applied(a, tau, ctrl)
        for j in range(n):
            tau[j] = a[j]
            tau_joint[j] = a[j] + pert.ext[k, j]
    elif drive_clip(tau, drive.limit, tau_joint):
        controller_applied(tau_joint, tau, ctrl)
        for j in range(n):
            tau[j] = tau_joint[j]
    return 0


def compiled_tick_parts(session: Session) -> tuple[Any, Any] | None:
    """The plant's and the controller's declared parts of :func:`_arm_tick`
    (``Plant.compiled_part``, ``Controller.compiled_part``), or None where either
    declares none; those run the generic loop. The controller must write into the
    log row (``Session.bound``) and the run must have an end effector."""
    ctrl = session.bound
    if ctrl is None or session.row_ee is None:
        return None
    arm, state = session.plant.compiled_part(), ctrl.compiled_part()
    if arm is None or state is None:
        return None
    return arm, state


@warm_up_with
def _warm_up() -> None:
    from ffotsmc_cli.control.adrc import ADRCController
    from ffotsmc_cli.control.controller import VARIANTS, Gains, SlidingModeController
    from ffotsmc_cli.control.pid import PIDController

    one, z3 = np.ones(1), np.zeros(3)
    pos, ring, ering = np.zeros(2, dtype=np.int64), np.zeros((2, 1)), np.zeros((2, 3))
    sensors = SensorState(pos, ring, ring.copy(), ering, one, one, 1.0, True, np.zeros(1, dtype=np.int64), 0)
    check = CheckState(np.ones((3, 1)), np.zeros((1, 1)), np.zeros((1, 3)))
    for ctrl in (
        SlidingModeController(VARIANTS["FFOTSMCSPO"], Gains(one, one, one, one, one, one, one), 0.002),
        PIDController(one, one, one, one, one, one, 0.002),
        ADRCController(one, one, one, one, 0.002),
    ):
        sig = np.zeros((5 + len(ctrl.signals), 1))
        ctrl.bind_output(sig[5:])
        names = tuple(ctrl.signals)
        _arm_tick(
            0, one, z3, plain(sensors), plain(check), plain(DriveState(one, one.copy())),
            plain(no_perturbation(1)), np.zeros((1, 3, 1)), np.zeros((1, 3)), sig, 5 + names.index("e"),
            5 + names.index("tau"), z3.copy(), z3.copy(), plain(ctrl.compiled_part()),
        )  # fmt: skip


def run_lockstep(session: Session, *, progress: bool | None = None, compiled_tick: bool = True) -> RunResult:
    """Run a prepared session on a lock-step plant, logging every tick; see the module docstring.

    ``compiled_tick=False`` runs the generic loop where the compiled tick would run
    (``tests/test_jit.py`` checks that both write the same log)."""
    plant, planned, n = session.plant, session.planned, session.plant.n_joints
    has_ee = session.ref_ee is not None
    if progress is None:
        progress = sys.stderr.isatty()
    bar = _Progress(progress, planned, f"{session.name} {session.variant}")
    errors = np.zeros((planned, n))
    ee_err = np.zeros((planned, 3)) if has_ee else None
    status, reason, done = "completed", "", 0
    perf = time.perf_counter
    wall0 = perf()
    limits = run_limits(session.exp, plant)
    compiled = compiled_tick_parts(session) if compiled_tick else None
    count = [0]  # ticks done, for the exception paths
    try:
        # Overflow on the way to inf/NaN is detected below; numpy's warnings would
        # only clutter the one-line message the user gets.
        with StopFlag() as stop, np.errstate(over="ignore", invalid="ignore"):
            common = (errors, ee_err, stop, bar, progress, count)
            if compiled is not None:
                status, reason = _compiled_ticks(session, limits, compiled, *common)
            else:
                status, reason = _generic_ticks(session, limits, *common)
        done = count[0]
    except KeyboardInterrupt:
        done = count[0]
        status, reason = "interrupted", f"KeyboardInterrupt after {done} samples"
    except BaseException as exc:
        done = count[0]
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


def _generic_ticks(
    session: Session,
    limits: Any,
    errors: np.ndarray,
    ee_err: np.ndarray | None,
    stop: StopFlag,
    bar: _Progress,
    progress: bool,
    count: list[int],
) -> tuple[str, str]:
    """The loop for any lock-step plant and controller: measure, step, check, apply,
    applied, log. Returns (status, reason); ``count[0]`` is the ticks done."""
    plant, ctrl, h = session.plant, session.controller, session.h
    ref_x, ref_v, ref_a, has_ee = session.ref_x, session.ref_v, session.ref_a, session.ref_ee is not None
    log, measure, apply, step, applied = session.log, plant.measure, plant.apply, ctrl.step, ctrl.applied
    end_effector, perf = plant.end_effector, time.perf_counter
    row_x, row_xdot, row_ee = session.row_x, session.row_xdot, session.row_ee
    ee = row_ee if has_ee else None
    check = limits.tick_check(errors, session.ref_ee, ee_err)
    for k in range(session.planned):
        if stop.requested:
            return "interrupted", f"{stop.requested} after {k} samples"
        # Into the log row (copies: a plant's sensor buffers move on when it applies the torque).
        x, xdot = measure()
        row_x[:] = x
        row_xdot[:] = xdot
        x, xdot = row_x, row_xdot
        c0 = perf()
        d = step(x, xdot, ref_x[k], ref_v[k], ref_a[k])
        compute = perf() - c0
        if has_ee:
            row_ee[:] = end_effector()
        bad = check(k, x, xdot, d.tau, d.e, ee)  # and errors[k], ee_err[k] for the tables
        if bad:  # not finite, or [limits]: it no longer tracks
            log(k, x, xdot, d, d.tau, ee, h, compute)
            return "diverged", _why_diverged(bad, k, h, limits, x, d.e)
        try:
            tau = apply(d.tau)
        except BaseException:
            log(k, x, xdot, d, d.tau, ee, h, compute)  # as commanded: the plant failed on it
            raise
        applied(tau)
        log(k, x, xdot, d, tau, ee, h, compute)
        count[0] = k + 1
        if progress and k % 100 == 0:
            bar.update(k)
    return "completed", ""


def _compiled_ticks(
    session: Session,
    limits: Any,
    compiled: Any,
    errors: np.ndarray,
    ee_err: np.ndarray | None,
    stop: StopFlag,
    bar: _Progress,
    progress: bool,
    count: list[int],
) -> tuple[str, str]:
    """The same loop for a plant and controller that declare compiled parts: per tick
    one compiled call (:func:`_arm_tick`: sensors, controller, check, drive), the
    record, the engine's step. ``compute_s`` is then the compiled call's time (sensors
    and drive included)."""
    arm, ctrl = compiled
    h, n = session.h, session.plant.n_joints
    bounds, errors, ee_ref, ee_errors = limits.check_args(errors, session.ref_ee, ee_err)
    check = plain(CheckState(bounds, errors, ee_errors))
    ctrl = plain(ctrl)
    sig, row_ee, row_ee_d, row = session.row_signals, session.row_ee, session.row_ee_d, session.row
    names = session.writer.joint_signals
    e_row, tau_row = names.index("e"), names.index("tau")
    ref3 = session.ref3
    write_row, after_tick, advance = session.writer.write_row, session.after_tick, arm.advance
    sensors, drive = plain(arm.sensors), plain(arm.drive)
    tau_joint, diag, perf, tick = arm.drive.tau_joint, session.bound.diag, time.perf_counter, _arm_tick
    pert = plain(no_perturbation(n))
    q, ee_true = np.zeros(n), np.zeros(3)  # not read at k = 0: the reset filled the sensors
    ndarray, asarray = np.ndarray, np.asarray
    tau_now, e_now = sig[tau_row], sig[e_row]
    for k in range(session.planned):
        if stop.requested:
            return "interrupted", f"{stop.requested} after {k} samples"
        c0 = perf()
        bad = tick(
            k, q, ee_true, sensors, check, drive, pert, ref3, ee_ref, sig, e_row, tau_row, row_ee, row_ee_d,
            ctrl,
        )  # fmt: skip
        compute = perf() - c0
        write_row(k, k * h, row, h, compute, 0.0, False)
        if after_tick is not None:
            after_tick(k, sig[0], diag, tau_now, row_ee, h, compute, 0.0)
        if bad:
            return "diverged", _why_diverged(bad, k, h, limits, sig[0], e_now)
        q, ee_true = advance(tau_joint)
        if type(q) is not ndarray or type(ee_true) is not ndarray:  # PyBullet's lists
            q, ee_true = asarray(q, dtype=np.float64), asarray(ee_true, dtype=np.float64)
        count[0] = k + 1
        if progress and k % 100 == 0:
            bar.update(k)
    return "completed", ""


def _why_diverged(bad: int, k: int, h: float, limits: Any, x: np.ndarray, e: np.ndarray) -> str:
    if bad == NOT_FINITE:
        return f"non-finite state or torque at sample {k} (t = {k * h:.3f} s)"
    return limits.violation(k, h, x, e)
