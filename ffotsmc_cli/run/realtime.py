"""The 2 ms loop on the wall clock, for a CAN arm (``[plant] type = "can"``).

Before the bus opens
--------------------
The reference is sampled for the whole run and every sample is checked against
``[plant.safety]``: each x_d within [position_min, position_max] and each
|xdot_d| below velocity_limit (:func:`check_reference`; a one-line ConfigError).

Schedule
--------
Release k is at ``t0 + k h`` on the monotonic clock: absolute deadlines, so the
loop never drifts however long a period's work takes. ``t0`` is ``phase_s``
after every joint has sent its first frame. Each period the loop sleeps to
``spin_s`` before the release, then spins to it (``time.sleep`` wakes up
50-100 us late), and then

1. takes the newest feedback of every joint (``CanArm.measure``: drain the queue;
   with synchronous drives, ``[plant.emulate] clock = "sync"``, ``measure_set``
   first waits, at most the watchdog's limit, for every joint's answer to the
   previous command set),
2. checks it (watchdog, drive status, non-finite, position and velocity limits),
3. runs the controller, checks the torque (non-finite, torque limit, DBC range),
4. sends one command frame per joint (never in ``--dry-run``),
5. logs the tick with its period, compute time, feedback age and overrun flag.

A tick is logged when its command was sent (or, dry, would have been): the log's
``tau`` is always what went out. A release that has already passed by more than a
period when the loop gets to it is skipped (``overrun = "skip"``) or the grid slips
to now (``"slip"``); either way each release passed over is one missed deadline,
and the tick that runs instead carries the overrun flag. A tick whose commands
went out after the next release is also flagged, and is one more missed deadline.

Watchdog: each period the age of every joint's newest fresh frame is measured on
the wall clock (``now - rx_time``); older than ``feedback_timeout_periods * h`` (or
``watchdog.max_feedback_age_s`` if that is smaller) stops the run. The logged
``feedback_age_s`` is the same quantity for the stalest joint.

Real time: SCHED_FIFO at ``realtime.priority`` and ``mlockall`` where permitted
(a one-line warning where not), and the garbage collector frozen and disabled for
the run (the loop makes no reference cycles, so nothing is left uncollected).

Stopping
--------
The watchdog, bus errors, a drive fault, non-finite values and the limits of
``[plant.safety]`` end the run with status ``safety_stop`` (at startup too, with
a reason starting ``startup:``); SIGINT and SIGTERM with ``interrupted``; the end
of the trajectory with ``completed``. Whatever the cause, the same orderly stop
follows: if any command went out, ``safety.safe_command`` is sent every period
for ``safety.hold_s`` (``hold_mode = "ramp"``: a ramp from the last torque sent
to it), then one frame per joint with enable = 0 (the drives disable, brakes
on). A run that never sent a command (refused at startup) sends only the
enable = 0 frames: drives it never enabled are not powered now. Then the log is
closed with the reason (and, in-process, any error of the emulated robot) and the
timing statistics in its end record.

Timing statistics: :func:`timing_stats` computes them from the per-tick columns
the log holds (``period_s``, ``k``, ...), so a log read back gives the same
numbers as the run printed (period jitter: :func:`period_jitter`).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import math
import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

import ffotsmc_cli.config as C
from ffotsmc_cli.analysis.mae import mae_deg_mm
from ffotsmc_cli.run.setup import duration_s, make_controller, make_trajectory
from ffotsmc_cli.config.can import CanPlantConfig, RealtimeConfig
from ffotsmc_cli.control.controller import SlidingModeController, canonical_variant
from ffotsmc_cli.logs import LogWriter
from ffotsmc_cli.run.lockstep import RunResult, StopFlag, default_log_path, run_metadata, sample_reference

_MCL_CURRENT, _MCL_FUTURE = 1, 2


# --- real-time setup -------------------------------------------------------------------


@dataclass
class RealtimeState:
    """What the process asked for and got: SCHED_FIFO, locked memory, and why not."""

    fifo: bool = False
    locked: bool = False
    warnings: list[str] = field(default_factory=list)
    #: What was asked for (realtime.priority, realtime.lock_memory).
    priority: int = 0
    lock_requested: bool = False

    def summary(self) -> str:
        """One line: what was requested and what was granted (or why not)."""
        refused = iter(self.warnings)  # in order: SCHED_FIFO's, then mlockall's
        if self.priority <= 0:
            sched = "normal scheduling (realtime.priority = 0)"
        elif self.fifo:
            sched = f"SCHED_FIFO priority {self.priority}"
        else:
            sched = next(refused, f"SCHED_FIFO priority {self.priority} refused")
        if not self.lock_requested:
            mem = "memory not locked (realtime.lock_memory = false)"
        elif self.locked:
            mem = "mlockall"
        else:
            mem = next(refused, "mlockall refused")
        return "; ".join([sched, mem])


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    return ctypes.CDLL(name, use_errno=True) if name else None


@contextmanager
def realtime(cfg: RealtimeConfig, warn: bool = True) -> Iterator[RealtimeState]:
    """SCHED_FIFO, mlockall and no garbage collection for the duration of the block.

    Each thing that is not permitted is a warning (printed on stderr when ``warn``),
    never a failure. Everything is undone on exit.
    """
    st = RealtimeState(priority=cfg.priority, lock_requested=cfg.lock_memory)
    old_policy = None
    if cfg.priority > 0:
        try:
            old_policy = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(cfg.priority))
            st.fifo = True
        except (AttributeError, OSError) as exc:
            old_policy = None
            st.warnings.append(
                f"SCHED_FIFO priority {cfg.priority} not permitted ({_why(exc)}); normal scheduling "
                "(see docs/can.md: rtprio / CAP_SYS_NICE)"
            )
    libc = _libc() if cfg.lock_memory else None
    if cfg.lock_memory:
        if libc is None or libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
            err = ctypes.get_errno() if libc is not None else 0
            st.warnings.append(
                f"mlockall not permitted ({os.strerror(err) if err else 'no libc'}); memory may page "
                "(see docs/can.md: memlock)"
            )
        else:
            st.locked = True
    if warn:
        for w in st.warnings:
            print(f"warning: {w}", file=sys.stderr)
    gc_was_enabled = gc.isenabled()
    # Collect once now, then move every survivor out of the collector's reach:
    # a collection inside the loop costs milliseconds.
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield st
    finally:
        gc.unfreeze()
        if gc_was_enabled:
            gc.enable()
        if st.locked and libc is not None:
            libc.munlockall()
        if old_policy is not None:
            with suppress(OSError):
                os.sched_setscheduler(0, old_policy[0], old_policy[1])


def _why(exc: BaseException) -> str:
    return exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)


# --- timing statistics -----------------------------------------------------------------


def period_jitter(period_s: ArrayLike, k: ArrayLike, h: float) -> np.ndarray:
    """Per tick after the first: |period - its nominal length on the sample grid| (s).

    ``period_s`` is the time from the previous tick's wake-up to this one's (the
    log's column), ``k`` the ticks' sample indexes: a tick that follows skipped
    releases is measured against ``(k_i - k_{i-1}) h``, not against h. The first
    tick has no predecessor and no jitter. For a lock-step log (period = h, k
    consecutive) every value is 0.
    """
    period = np.asarray(period_s, dtype=np.float64).reshape(-1)
    kk = np.asarray(k, dtype=np.float64).reshape(-1)
    if period.size < 2:
        return np.empty(0)
    return np.abs(period[1:] - np.diff(kk) * h)


def timing_stats(
    period_s: ArrayLike,
    k: ArrayLike,
    h: float,
    *,
    wake_lateness_s: ArrayLike | None = None,
    cycle_s: ArrayLike | None = None,
    compute_s: ArrayLike | None = None,
    feedback_age_s: ArrayLike | None = None,
    overrun: ArrayLike | None = None,
) -> dict[str, float]:
    """Timing statistics of a run's ticks, in us unless a count.

    One definition for the run summary (``rt_loop``) and for a log read back
    (``info``): period jitter is :func:`period_jitter`; wake-up latency is the
    wake-up time minus the release it served (``wake_lateness_s``; not in the log);
    cycle is wake-up to the last command frame; ``overrun`` counts flagged ticks.
    Keys whose input is missing or empty are left out (``cycles`` is always there).
    """
    period = np.asarray(period_s, dtype=np.float64).reshape(-1)
    out: dict[str, float] = {"cycles": float(period.size)}
    us = 1e6
    jitter = period_jitter(period, k, h)
    if jitter.size:
        p50, p99 = np.percentile(jitter, [50, 99])
        out.update(jitter_p50_us=p50 * us, jitter_p99_us=p99 * us, jitter_max_us=jitter.max() * us)

    def take(a: ArrayLike | None) -> np.ndarray | None:
        if a is None:
            return None
        v = np.asarray(a, dtype=np.float64).reshape(-1)
        v = v[np.isfinite(v)]
        return v if v.size else None

    lat = take(wake_lateness_s)
    if lat is not None:
        p50, p99 = np.percentile(lat, [50, 99])
        out.update(latency_p50_us=p50 * us, latency_p99_us=p99 * us, latency_max_us=lat.max() * us)
    cyc = take(cycle_s)
    if cyc is not None:
        out.update(cycle_p99_us=float(np.percentile(cyc, 99)) * us, cycle_max_us=cyc.max() * us)
    comp = take(compute_s)
    if comp is not None:
        out["compute_p99_us"] = float(np.percentile(comp, 99)) * us
    age = take(feedback_age_s)
    if age is not None:
        out.update(feedback_age_p50_us=float(np.median(age)) * us, feedback_age_max_us=age.max() * us)
    if overrun is not None:
        out["overrun_ticks"] = float(np.count_nonzero(np.asarray(overrun).reshape(-1)))
    return out


# --- the reference against the limits --------------------------------------------------


def check_reference(
    plant: CanPlantConfig, ref_x: np.ndarray, ref_v: np.ndarray, h: float, label: str = "trajectory"
) -> None:
    """Every sample of the reference inside ``[plant.safety]``, before the arm moves.

    x_d within [position_min, position_max] and |xdot_d| strictly below
    velocity_limit, per joint and sample; otherwise a one-line ConfigError naming
    the joint, the first offending sample's time and value, and the limit.
    """
    s = plant.safety
    names = plant.joint_names
    pmin = np.array(plant.per_joint(s.position_min))
    pmax = np.array(plant.per_joint(s.position_max))
    vl = np.array(plant.per_joint(s.velocity_limit))
    bad = ~((ref_x >= pmin) & (ref_x <= pmax))  # NaN is outside too
    if bad.any():
        k, j = (int(i) for i in np.argwhere(bad)[0])
        raise C.ConfigError(
            f"{label}: {names[j]} is at {ref_x[k, j]:.6g} rad at t = {k * h:.3f} s, outside "
            f"plant.safety.position_min/position_max[{j}] = [{pmin[j]:g}, {pmax[j]:g}]; "
            "the run would stop there"
        )
    bad = ~(np.abs(ref_v) < vl)
    if bad.any():
        k, j = (int(i) for i in np.argwhere(bad)[0])
        raise C.ConfigError(
            f"{label}: {names[j]} moves at {ref_v[k, j]:.6g} rad/s at t = {k * h:.3f} s, not below "
            f"plant.safety.velocity_limit[{j}] = {vl[j]:g} rad/s; the run would stop there"
        )


# --- the loop --------------------------------------------------------------------------


class _Stop(Exception):
    """Ends the loop with a status and a one-line reason."""

    def __init__(self, status: str, reason: str) -> None:
        super().__init__(reason)
        self.status, self.reason = status, reason


def run_hardware(
    exp: C.Experiment,
    config_text: str,
    *,
    variant: str | None = None,
    log_path: str | Path | None = None,
    dry_run: bool = False,
    progress: bool | None = None,
    config_label: str = "",
    controller: SlidingModeController | None = None,
) -> RunResult:
    """Run one experiment on a CAN arm in real time, logging every tick.

    ``controller`` replaces the one built from the config (the tests use it to
    inject a controller that goes non-finite). Raises :class:`ConfigError` for a
    config, reference or bus that cannot be used; every stop after the bus is open
    is a status of the returned :class:`RunResult` (``completed``, ``interrupted``,
    ``safety_stop``), with the reason in the log's end record.
    """
    from ffotsmc_cli.plants.can.arm import CanArm
    from ffotsmc_cli.plants.can.emulator import Emulator

    plant = exp.plant
    if not isinstance(plant, CanPlantConfig):
        raise C.ConfigError(f"plant.type: the real-time loop runs CAN plants, not {plant.type!r}")
    variant = canonical_variant(variant or exp.controller.variant)
    h = exp.run.sample_time_s
    traj = make_trajectory(exp)
    ctrl = controller if controller is not None else make_controller(exp, variant)
    planned = round(duration_s(exp, traj) / h)
    ref = sample_reference(traj, planned, h)
    check_reference(plant, ref[0], ref[1], h)  # before anything is opened, let alone moved
    if progress is None:
        progress = sys.stderr.isatty()
    arm = CanArm(plant, h)
    emulator = writer = None
    try:
        if plant.emulate is not None and plant.emulate.in_process:
            emulator = Emulator.from_config(plant, h)
        path = Path(log_path) if log_path else default_log_path(exp)
        meta = run_metadata(exp, variant, arm, planned, config_label)
        meta.update(
            interface=plant.interface,
            channel=str(plant.channel),
            dry_run=str(dry_run).lower(),
            emulated="in-process" if emulator is not None else "no",
        )
        writer = LogWriter(
            path,
            n_joints=arm.n_joints,
            with_ee=False,
            metadata=meta,
            config_text=config_text,
            start_time_ns=time.time_ns(),
            chunk_size=exp.log.chunk_size_bytes,
        )
        loop = _HardwareLoop(exp, arm, ctrl, ref, planned, writer, dry_run, progress)
        loop.run(emulator)  # closes the log, whatever happens inside
    finally:
        if writer is not None:
            writer.finish("safety_stop", "setup failed before the first sample")  # no-op if closed
        if emulator is not None:
            emulator.stop()
        arm.close()
    return loop.result(str(path), variant, exp.name)


class _HardwareLoop:
    """One run: the schedule, the checks, the stop sequence and the statistics."""

    def __init__(self, exp, arm, ctrl, ref, planned, writer, dry_run, progress) -> None:  # noqa: ANN001
        plant: CanPlantConfig = exp.plant
        self.exp, self.arm, self.ctrl, self.writer = exp, arm, ctrl, writer
        self.ref_x, self.ref_v, self.ref_a = ref
        self.planned, self.dry_run, self.progress = planned, dry_run, progress
        self.h = exp.run.sample_time_s
        n = arm.n_joints
        s = plant.safety
        self.torque_limit = np.array(plant.per_joint(s.torque_limit))
        self.velocity_limit = np.array(plant.per_joint(s.velocity_limit))
        self.position_min = np.array(plant.per_joint(s.position_min))
        self.position_max = np.array(plant.per_joint(s.position_max))
        self.safe_command = np.array(plant.per_joint(s.safe_command))
        self.hold_s = s.hold_s
        self.hold_mode = s.hold_mode
        self.max_start_error = s.max_start_error
        self.wd = plant.watchdog
        # The watchdog's bound on each joint's feedback age (s, wall clock).
        self.wd_limit_s = self.wd.feedback_timeout_periods * self.h
        self.wd_limit_text = f"{self.wd.feedback_timeout_periods} periods = {self.wd_limit_s * 1e3:.4g} ms"
        if self.wd.max_feedback_age_s is not None and self.wd.max_feedback_age_s < self.wd_limit_s:
            self.wd_limit_s = self.wd.max_feedback_age_s
            self.wd_limit_text = f"watchdog.max_feedback_age_s = {self.wd_limit_s * 1e3:.4g} ms"
        self.rt_cfg = plant.realtime
        p = planned
        # Per-tick statistics, preallocated so the loop only stores floats.
        self.k = np.zeros(p, dtype=np.int64)
        self.period = np.zeros(p)
        self.latency = np.zeros(p)
        self.cycle = np.zeros(p)
        self.compute = np.zeros(p)
        self.age = np.zeros(p)
        self.overrun = np.zeros(p, dtype=bool)
        self.late_send = np.zeros(p, dtype=bool)
        self.errors = np.zeros((p, n))
        self.done = 0
        self.skipped = 0
        self.slipped = 0
        self.status, self.reason = "completed", ""
        self.hold_frames = 0
        self.disable_frames = 0
        self.hold_errors = 0
        self.hold_note = ""
        self.emulator_error = ""
        self.rt = RealtimeState()
        self.wall_s = 0.0

    # The run ------------------------------------------------------------------------------

    def run(self, emulator) -> None:  # noqa: ANN001
        wall0 = time.perf_counter()
        end_t = wall0
        try:
            # Overflow on the way to inf/NaN is caught by the checks below; numpy's
            # warnings would only clutter the one-line reason (as in loop.py).
            with (
                StopFlag() as stop,
                realtime(self.rt_cfg) as rt,
                np.errstate(over="ignore", invalid="ignore"),
            ):
                self.rt = rt
                try:
                    if emulator is not None:
                        emulator.start()  # after realtime(): its thread inherits the scheduling
                    t0 = self._startup(stop)
                    self._control(stop, t0)
                except _Stop as s:
                    self.status, self.reason = s.status, s.reason
                except KeyboardInterrupt:  # SIGINT before StopFlag could take it over
                    self.status, self.reason = "interrupted", f"KeyboardInterrupt after {self.done} samples"
                except BaseException as exc:
                    self.status = "safety_stop"
                    self.reason = f"internal error: {type(exc).__name__}: {exc}"
                    raise
                finally:
                    end_t = time.perf_counter()
                    self._safe_stop()
        finally:
            self.wall_s = end_t - wall0
            if emulator is not None:
                # Stopped here, not by the caller, so that its error (if it died)
                # and the commands it got last are in before the log closes.
                try:
                    emulator.stop()
                except Exception as exc:  # noqa: BLE001 - the log must still close
                    emulator.stats.error = emulator.stats.error or f"{type(exc).__name__}: {exc}"
                self._note_emulator(emulator.stats.error)
            self._finish_log()

    def _startup(self, stop: StopFlag) -> float:
        """Wait for every joint, synchronise, check the start; return t0 (perf_counter s).

        Every refusal here is a ``startup:`` safety stop (or ``interrupted``),
        bus errors included; nothing has been sent yet, so the stop only disables.
        """
        from ffotsmc_cli.plants.can.arm import SafetyFault

        arm, h, wd = self.arm, self.h, self.wd
        try:
            silent = arm.wait_for_all(wd.startup_timeout_s)
            if silent:
                raise _Stop(
                    "safety_stop",
                    f"startup: no feedback from {', '.join(silent)} within {wd.startup_timeout_s:g} s",
                )
            if stop.requested:
                raise _Stop("interrupted", f"{stop.requested} before the first sample")
            # Let the drives settle into their cadence (the first frames after a start
            # come late), then put the releases at a fixed phase after it.
            time.sleep(10 * h)
            synced = arm.sync(wd.startup_timeout_s)
        except SafetyFault as exc:
            raise _Stop("safety_stop", f"startup: {exc}") from None
        if synced is None:
            raise _Stop("safety_stop", "startup: feedback stopped during synchronisation")
        if stop.requested:
            raise _Stop("interrupted", f"{stop.requested} before the first sample")
        fj = arm.fault_joint()
        if fj is not None:
            raise _Stop("safety_stop", f"startup: {arm.joint_names[fj]} drive reports FAULT")
        x = arm.x
        if not math.isfinite(float(x.sum() + arm.xdot.sum())):
            raise _Stop("safety_stop", self._which("startup: non-finite feedback", x, arm.xdot))
        gap = np.abs(x - self.ref_x[0])
        j = int(np.argmax(gap))
        if gap[j] > self.max_start_error:
            raise _Stop(
                "safety_stop",
                f"startup: {arm.joint_names[j]} is {math.degrees(gap[j]):.3g} deg from "
                f"the trajectory's start (safety.max_start_error = "
                f"{math.degrees(self.max_start_error):.3g} deg); move the arm there first",
            )
        phase = self.rt_cfg.phase_s if self.rt_cfg.phase_s is not None else h / 2
        return synced + phase

    def _control(self, stop: StopFlag, t0: float) -> None:
        arm, ctrl, writer = self.arm, self.ctrl, self.writer
        h, planned = self.h, self.planned
        n = arm.n_joints
        wd_n = self.wd.feedback_timeout_periods
        wd_s = self.wd_limit_s
        spin = self.rt_cfg.spin_s
        ref_x, ref_v, ref_a = self.ref_x, self.ref_v, self.ref_a
        tl, vl = self.torque_limit, self.velocity_limit
        pmin, pmax = self.position_min, self.position_max
        k_arr, per_arr, lat_arr = self.k, self.period, self.latency
        cyc_arr, comp_arr, age_arr, ovr_arr, lsend_arr, errors = (
            self.cycle,
            self.compute,
            self.age,
            self.overrun,
            self.late_send,
            self.errors,
        )
        dry = self.dry_run
        slip = self.rt_cfg.overrun == "slip"
        check_enabled = not dry and any(jf.enabled_code is not None for jf in arm.codec.joints)
        not_enabled = [0] * n
        stalest = arm.stalest
        sync_fb = arm.sync_feedback
        perf, sleep, wall_ns, wall = time.perf_counter, time.sleep, time.time_ns, time.time
        isfinite = math.isfinite
        prev_wake = t0 - h  # the first period counts from one period before t0
        report = 500 if self.progress else planned + 1
        i = k = 0
        while k < planned:
            deadline = t0 + k * h
            rest = deadline - perf() - spin
            if rest > 0:
                sleep(rest)
            while perf() < deadline:
                pass
            wake = perf()
            if stop.requested:
                raise _Stop("interrupted", f"{stop.requested} after {i} samples")
            late = wake - deadline
            late_raw = late  # the statistics keep the whole lateness, skip or slip
            skipped_now = False
            if late >= h:
                skip = int(late / h)
                skipped_now = True
                if slip:  # move the grid to now: the release runs late, nothing jumps
                    t0 += skip * h
                    self.slipped += skip
                else:  # keep the grid, skip to the current release
                    self.skipped += min(skip, planned - k)
                    k += skip
                    if k >= planned:
                        break
                deadline += skip * h
            # 1. feedback (BusFault -> safety stop). Synchronous drives: wait for the
            # answer to the last command set (bounded by the watchdog's limit).
            try:
                x, xdot = arm.measure_set(wd_s) if sync_fb else arm.measure()
            except Exception as exc:  # noqa: BLE001 - SafetyFault and its BusFault
                raise _Stop("safety_stop", str(exc)) from None
            now_wall = wall()
            # 2. checks on the feedback. Watchdog: the stalest joint's newest fresh
            # frame, on the wall clock (a host stall counts in full).
            j, age = stalest(now_wall)
            if age > wd_s:
                raise _Stop(
                    "safety_stop",
                    f"watchdog: {arm.joint_names[j]} sent no fresh feedback for "
                    f"{age * 1e3:.4g} ms (limit {self.wd_limit_text})",
                )
            fj = arm.fault_joint()
            if fj is not None:
                raise _Stop("safety_stop", f"{arm.joint_names[fj]} drive reports FAULT")
            if check_enabled and i >= wd_n:
                for j in range(n):
                    if arm.enabled(j) is False:
                        not_enabled[j] += 1
                        if not_enabled[j] >= wd_n:
                            raise _Stop(
                                "safety_stop",
                                f"{arm.joint_names[j]} drive not enabled for "
                                f"{not_enabled[j]} periods while commanded "
                                "(emergency stop or drive fault?)",
                            )
                    else:
                        not_enabled[j] = 0
            if not isfinite(float(x.sum() + xdot.sum())):
                raise _Stop("safety_stop", self._which("non-finite feedback", x, xdot))
            if (x < pmin).any() or (x > pmax).any():
                j = int(np.argmax((x < pmin) | (x > pmax)))
                raise _Stop(
                    "safety_stop",
                    f"position limit: {arm.joint_names[j]} at {x[j]:.6g} rad, "
                    f"limits [{pmin[j]:g}, {pmax[j]:g}]",
                )
            if arm.at_rail or (np.abs(xdot) > vl).any():
                raise _Stop("safety_stop", self._velocity_reason(xdot))
            # 3. control
            c0 = perf()
            d = ctrl.step(x, xdot, ref_x[k], ref_a[k])
            compute = perf() - c0
            tau = d.tau
            if not isfinite(float(tau.sum())):
                raise _Stop("safety_stop", self._which("non-finite torque command", tau))
            if (np.abs(tau) > tl).any():
                j = int(np.argmax(np.abs(tau) > tl))
                raise _Stop(
                    "safety_stop",
                    f"torque limit: {arm.joint_names[j]} command {tau[j]:.6g} N m, limit {tl[j]:g}",
                )
            # 4. send
            try:
                if dry:
                    arm.check_command(tau)
                else:
                    arm.send(tau)
            except Exception as exc:  # noqa: BLE001 - SafetyFault and its BusFault
                raise _Stop("safety_stop", str(exc)) from None
            sent = perf()
            # 5. log
            late_send = sent > deadline + h
            overrun = skipped_now or late_send
            writer.write(
                k,
                k * h,
                (
                    x,
                    xdot,
                    ref_x[k],
                    ref_v[k],
                    ref_a[k],
                    d.e,
                    d.s,
                    d.u,
                    tau,
                    d.x1_hat,
                    d.x2_hat,
                    d.x3_hat,
                    d.psi_hat,
                ),
                None,
                None,
                wake - prev_wake,
                compute,
                age,
                overrun,
                wall_ns(),
            )
            k_arr[i] = k
            per_arr[i] = wake - prev_wake
            lat_arr[i] = late_raw
            cyc_arr[i] = sent - wake
            comp_arr[i] = compute
            age_arr[i] = age
            ovr_arr[i] = overrun
            lsend_arr[i] = late_send
            errors[i] = d.e
            i += 1
            self.done = i
            prev_wake = wake
            k += 1
            if i >= report:  # in the slack after the log, never before the send
                report += 500
                sys.stderr.write(f"\r{self.exp.name}: {k * h:7.1f} / {planned * h:.1f} s")
                sys.stderr.flush()
        if self.progress:
            sys.stderr.write("\n")

    def _which(self, what: str, *arrays: np.ndarray) -> str:
        names = self.arm.joint_names
        for a in arrays:
            for j in range(a.size):
                if not math.isfinite(float(a[j])):
                    return f"{what}: {names[j]} = {float(a[j])}"
        return what

    def _velocity_reason(self, xdot: np.ndarray) -> str:
        arm, vl = self.arm, self.velocity_limit
        for j in range(arm.n_joints):
            if arm.velocity_rail[j]:
                sig = arm.codec.joints[j].names.velocity
                return (
                    f"velocity limit: {arm.joint_names[j]} reads {xdot[j]:.6g} rad/s, the rail of "
                    f"{sig} (the true speed is at least that), limit {vl[j]:g}"
                )
        j = int(np.argmax(np.abs(xdot) > vl))
        return f"velocity limit: {arm.joint_names[j]} at {xdot[j]:.6g} rad/s, limit {vl[j]:g}"

    def _safe_stop(self) -> None:
        """The stop sequence (never when dry): the hold, then enable = 0 for every joint.

        No hold when nothing was ever sent with enable = 1: drives this run never
        enabled must not be powered by its stop. ``hold_mode = "constant"`` re-sends
        safe_command each period for hold_s; ``"ramp"`` goes linearly from the last
        torque sent to safe_command over hold_s (the last frame is safe_command).
        """
        if self.dry_run:
            return
        arm, h = self.arm, self.h
        n = arm.n_joints
        if not arm.commanded:
            self.hold_note = "no command had been sent: no hold, only enable = 0"
            periods = 0
        else:
            periods = max(1, math.ceil(self.hold_s / h - 1e-9)) if self.hold_s > 0 else 0
        ramp = self.hold_mode == "ramp"
        start = np.array(arm.last_torque())
        safe = self.safe_command
        t0 = time.perf_counter()
        for m in range(periods):
            delay = t0 + m * h - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            with suppress(Exception):
                arm.poll()  # keep the receive queue short; errors do not matter now
            tau = start + (safe - start) * ((m + 1) / periods) if ramp else safe
            try:
                arm.send(tau, enable=True)
                self.hold_frames += n
            except Exception:  # noqa: BLE001 - a dead bus: keep trying until the hold ends
                self.hold_errors += 1
        try:
            arm.send(np.zeros(n), enable=False)
            self.disable_frames += n
        except Exception:  # noqa: BLE001
            self.hold_errors += 1

    def _note_emulator(self, error: str) -> None:
        """An in-process emulated robot that died: its error joins the stop reason."""
        if not error:
            return
        self.emulator_error = error
        note = f"emulator stopped: {error}"
        self.reason = f"{self.reason}; {note}" if self.reason else note

    # Results ------------------------------------------------------------------------------

    def timing(self) -> dict[str, float]:
        """Loop timing statistics of the ticks run (us unless a count)."""
        i = self.done
        arm = self.arm
        out = timing_stats(
            self.period[:i],
            self.k[:i],
            self.h,
            wake_lateness_s=self.latency[:i],
            cycle_s=self.cycle[:i],
            compute_s=self.compute[:i],
            feedback_age_s=self.age[:i],
            overrun=self.overrun[:i],
        )
        # Missed deadlines: every release passed over (skipped or slipped), plus every
        # tick whose commands went out after the next release. A tick that runs after
        # a skip or slip is flagged in the log but is not counted twice.
        late_sends = int(self.late_send[:i].sum())
        out["missed_deadlines"] = float(late_sends + self.skipped + self.slipped)
        out["late_sends"] = float(late_sends)
        out["skipped_periods"] = float(self.skipped)
        out["slipped_periods"] = float(self.slipped)
        out.update(
            frames_rx=float(arm.frames_rx),
            stale_frames=float(arm.stale_frames),
            error_frames=float(arm.error_frames),
            hold_frames=float(self.hold_frames),
            disable_frames=float(self.disable_frames),
            sched_fifo=float(self.rt.fifo),
            memory_locked=float(self.rt.locked),
        )
        return out

    def mae(self) -> dict[str, float]:
        return mae_deg_mm(self.errors[: self.done], list(self.arm.revolute), list(self.arm.joint_names))

    def _hold_text(self) -> str:
        if self.dry_run:
            return "none (dry run)"
        if self.hold_note:
            return (
                f"{self.hold_frames} safe-command frames: {self.hold_note} "
                f"({self.disable_frames} frames), {self.hold_errors} send error(s)"
            )
        how = "ramp from the last torque sent" if self.hold_mode == "ramp" else "constant"
        return (
            f"{self.hold_frames} safe-command frames over {self.hold_s:g} s ({how}), then "
            f"{self.disable_frames} enable = 0 frames, {self.hold_errors} send error(s)"
        )

    def _finish_log(self) -> None:
        extra = {
            "mae": self.mae(),
            "timing": self.timing(),
            "wall_s": f"{self.wall_s:.6f}",
            "dry_run": str(self.dry_run).lower(),
            "hold": self._hold_text(),
            "realtime": self.rt.summary(),
        }
        if self.emulator_error:
            extra["emulator_error"] = self.emulator_error
        self.writer.finish(self.status, self.reason, extra=extra)

    def result(self, path: str, variant: str, name: str) -> RunResult:
        return RunResult(
            name=name,
            variant=variant,
            log_path=path,
            samples=self.done,
            planned_samples=self.planned,
            h=self.h,
            status=self.status,
            reason=self.reason,
            wall_s=self.wall_s,
            joint_names=list(self.arm.joint_names),
            mae=self.mae(),
            timing=self.timing(),
        )
