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

Two forms of the same tick. A simulated arm (``plants/arm_model.py``, no external
torque) driven by the SPO controller, both with their classes' own methods
(:func:`compiled_tick_parts`), runs each tick as one compiled call,
:func:`_arm_tick` (sensors, controller, check, drive), then the record and the
engine's physics step; any other plant or controller runs the generic loop of
Python calls through the ``Plant`` and controller interfaces. Both call the same
kernels in the same order and write the same log to the bit
(``tests/test_jit.py``); the compiled form exists because, on a 7-joint arm,
Python's cost per call decides the speed (``ffotsmc_cli/jit.py``,
``benchmarks/bench_sim7.py``).
"""

from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np

from ffotsmc_cli.analysis.mae import mae_deg_mm, peak_deg_mm
from ffotsmc_cli.control.controller import applied_input, control_step
from ffotsmc_cli.jit import kernel, warm_up_with
from ffotsmc_cli.plants.arm_model import drive_clip, encoder_read, encoder_sample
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


@kernel
def _arm_tick(
    k: int,
    q: np.ndarray,
    ee_true: np.ndarray,
    sense: tuple,
    ctrl: tuple,
    check: tuple,
    drive: tuple,
    ref3: np.ndarray,
    ref_ee: np.ndarray,
    sig: np.ndarray,
    row_ee: np.ndarray,
    row_ee_d: np.ndarray,
) -> int:
    """Tick k of a simulated arm with the SPO controller, compiled whole: the steps of
    the generic loop below in its order, through the same kernels, up to the
    physics. The sensors take the state the engine reached at the end of the last
    period (``q``, ``ee_true``; at k = 0 the reset filled them), the controller reads
    them and the reference into the log row ``sig`` (JOINT_SIGNALS, n), the tick is
    checked (and its errors recorded), and the drive clips the torque into the
    engine's joint-torque array, the controller hearing of a clipped one. Returns
    0, or the check's NOT_FINITE / OUT_OF_LIMITS (the torque is then not applied)."""
    pos, Q, V, E, q_scale, q_step, inv_h, quantise, delays, ee_delay = sense
    if k > 0:
        encoder_sample(q, ee_true, pos, Q, V, E, q_scale, q_step, inv_h, quantise)
    x, xdot = sig[0], sig[1]
    encoder_read(pos, Q, V, E, delays, ee_delay, x, xdot, row_ee)
    par, mem, w_past, buf, gl_pos, flags, h, spo_par, spo_z, u_slot, out = ctrl
    control_step(
        x, xdot, ref3[k, 0], ref3[k, 2], par, mem, w_past, buf, gl_pos, flags, h, spo_par, spo_z, u_slot, out
    )
    for i in range(3):
        for j in range(x.shape[0]):
            sig[2 + i, j] = ref3[k, i, j]
        row_ee_d[i] = ref_ee[k, i]
    bounds, errors, ee_errors = check
    bad = check_tick(k, x, xdot, out[3], out[0], bounds, errors, row_ee, ref_ee, ee_errors)
    if bad:
        return bad
    limit, tau_joint = drive
    if drive_clip(out[3], limit, tau_joint):
        applied_input(tau_joint, out[3], par, mem, u_slot)
        for j in range(x.shape[0]):
            out[3, j] = tau_joint[j]
    return 0


def compiled_tick_parts(session: Session) -> tuple[Any, Any] | None:
    """The plant's and the controller's parts of :func:`_arm_tick`, or None where the
    compiled tick would not do what the generic loop does; those run the generic
    loop. It needs a simulated arm (no external torque) whose measure / apply /
    end_effector and drive and sensors are :class:`SimulatedArm`'s own, and the SPO
    controller writing into the log row with :class:`SlidingModeController`'s own
    step and applied (a subclass or an instance that replaces them, as tests inject
    a diverging controller, goes through its own methods)."""
    from ffotsmc_cli.control.controller import SlidingModeController
    from ffotsmc_cli.plants.arm_model import SimulatedArm

    plant, ctrl = session.plant, session.bound
    if not isinstance(plant, SimulatedArm) or ctrl is None or session.row_ee is None:
        return None
    own = all(
        getattr(type(obj), name) is getattr(base, name) and name not in vars(obj)
        for obj, base, names in (
            (ctrl, SlidingModeController, ("step", "applied")),
            (plant, SimulatedArm, ("measure", "apply", "end_effector", "_actuate", "_sample")),
        )
        for name in names
    )
    parts = plant.compiled_parts() if own else None
    return None if parts is None else (parts, ctrl.kernel_args)


@warm_up_with
def _warm_up() -> None:
    one, z3 = np.ones(1), np.zeros(3)
    pos, ring, ering = np.zeros(2, dtype=np.int64), np.zeros((2, 1)), np.zeros((2, 3))
    sense = (pos, ring, ring.copy(), ering, one, one, 1.0, True, np.zeros(1, dtype=np.int64), 0)
    from ffotsmc_cli.control.controller import VARIANTS, Gains, SlidingModeController

    ctrl = SlidingModeController(VARIANTS["FFOTSMCSPO"], Gains(one, one, one, one, one, one, one), 0.002)
    sig = np.zeros((13, 1))
    ctrl.bind_output(sig[5:13])
    check = (np.ones((3, 1)), np.zeros((1, 1)), np.zeros((1, 3)))
    _arm_tick(
        0, one, z3, sense, ctrl.kernel_args, check, (one, one.copy()), np.zeros((1, 3, 1)), np.zeros((1, 3)),
        sig, z3.copy(), z3.copy(),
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
    ref_x, ref_a, has_ee = session.ref_x, session.ref_a, session.ref_ee is not None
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
        d = step(x, xdot, ref_x[k], ref_a[k])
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
    """The same loop for a simulated arm and the SPO controller: per tick one compiled
    call (:func:`_arm_tick`: sensors, controller, check, drive), the record, the
    physics. ``compute_s`` is then the compiled call's time (sensors and drive
    included)."""
    (sense, drive), ctrl_args = compiled
    plant, h, n = session.plant, session.h, session.plant.n_joints
    bounds, errors, ee_ref, ee_errors = limits.check_args(errors, session.ref_ee, ee_err)
    check = (bounds, errors, ee_errors)
    sig, row_ee, row_ee_d, row = session.row_signals, session.row_ee, session.row_ee_d, session.row
    # (planned, 3, n): x_d, xdot_d, xddot_d per tick, as the log row holds them.
    ref3 = np.ascontiguousarray(np.stack([session.ref_x, session.ref_v, session.ref_a], axis=1))
    write_row, after_tick, advance = session.writer.write_row, session.after_tick, plant._advance
    tau_joint, diag, perf, tick = drive[1], session.bound.diag, time.perf_counter, _arm_tick
    q, ee_true = np.zeros(n), np.zeros(3)  # not read at k = 0: the reset filled the sensors
    ndarray, asarray = np.ndarray, np.asarray
    for k in range(session.planned):
        if stop.requested:
            return "interrupted", f"{stop.requested} after {k} samples"
        c0 = perf()
        bad = tick(k, q, ee_true, sense, ctrl_args, check, drive, ref3, ee_ref, sig, row_ee, row_ee_d)
        compute = perf() - c0
        write_row(k, k * h, row, h, compute, 0.0, False)
        if after_tick is not None:
            after_tick(k, sig[0], diag, sig[8], row_ee, h, compute, 0.0)
        if bad:
            return "diverged", _why_diverged(bad, k, h, limits, sig[0], sig[5])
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
