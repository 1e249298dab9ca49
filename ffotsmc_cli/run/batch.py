"""Many lock-step runs of one MuJoCo model at once, on ``mujoco.batch.Batch``.

A study (a comparison's variants, a sweep's points, a tuning's trials) is many
runs of the same arm that differ in the controller, its gains and orders, and
the perturbation draw. Run one after the other, each pays MuJoCo's physics on
one core; ``mujoco.batch.Batch`` steps the simulations of one model on a thread
pool in C, bit-identical to a loop over one ``MjData`` per simulation at any
thread count. This module runs N such runs in lock-step in one process:

    sessions = [prepare(run) for run in runs]       # as `ffotsmc run` prepares each
    batch = Batch(model, N, threads, persistent)    # each simulation on its own model
    every tick k:
        for each simulation still running:
            the first half of its tick              # sensors, controller, check, drive
        batch.step(running, substeps, mjSTAGE_VEL)  # the engines' period, all at once
        for each simulation still running:
            the second half                         # the state reached, into its sensors

Exactly the numbers of a single run. Every simulation is a :class:`Session`
made by ``run.setup.prepare`` (its plant, controller, reference, perturbation
and log writer), and its ticks are the single run's (``run/lockstep.py``): the
steps of the compiled tick ``_arm_tick`` where the controller declares a compiled
part (with the perturbation part a perturbed arm adds), else the generic loop's
calls, with ``apply`` in its two halves (``SimulatedArm.actuate`` / ``sampled``,
which ``apply`` itself is made of). Only the engine's period moves into the
batch: the torque the drive wrote into the arm's ``qfrc_applied`` is copied into
the simulation's state row, and the joint positions and end effector come back
from the batch. The batch keeps one
``MjData`` per simulation (``persistent=True``) and each period is
``mj_step`` once per sub-step followed by the position and velocity stages of
the new state: the single run's ``mj_step2``, (``mj_step1``, ``mj_step2``) per
further sub-step, ``mj_step1``, in the same order on the same numbers. Each
simulation runs on its own arm's compiled model (``Batch.set_models``), so
whatever the config changes in the model (payload, link-mass scale, friction,
rotor inertia) is that simulation's own, and its state starts as the arm's reset
left it (``mj_getState``). ``tests/test_batch.py`` checks every logged signal
and the tables against single runs, to the bit, for several controllers,
perturbations, batch sizes 1 and 6 and 1 and 2 threads.

A perturbed arm (``plants/perturbed.py``) without extra delay runs compiled too
(``_arm_tick``'s perturbation part): its noise draws and external torque are drawn at
set-up from the plant's own generators in the order its ``measure`` and
``apply`` would draw them, and the tick adds them where the wrapper does. Extra
measurement delay keeps the generic tick.

Each simulation ends on its own, with the status and reason of a single run:
``completed``; ``diverged`` (the tick check: not finite, ``[limits]``); ``crashed``
(an exception in its tick, or MuJoCo raising in its step; the others go on);
``interrupted`` (SIGINT or SIGTERM ends all of them, each log closed). Every log
is closed with its end, as a single run's is.

A study's run needs its tables, not its ticks: ``BatchRun.log_ticks = False``
(a sweep or tuning without ``--keep-logs``) skips the per-tick records, and the log
holds the run's metadata and end only. The tables come from the tick check's
errors, as a single run's do, so they are the same.

What batches (:func:`batch_refusal`): a MuJoCo plant on the lock-step clock,
with no live view. Runs whose models differ in layout or sub-steps (the URDF,
the joints, ``plant.substeps``) go in separate batches, one after the other.
Wall-clock plants and the other engines keep the per-run path.

The simulations that tick compiled do so in one kernel call per tick and
controller type (:func:`_ticks`, over a numba typed List of their states), which
also reads the batch's state, writes its torques and copies each tick's log row
into the simulation's block of rows. Every ``ROWS_BLOCK`` ticks (and at its end) a
simulation's block goes to its log in one ``LogWriter.write_rows`` per tick with
Foxglove topics (:meth:`_Sim.write_rows`), the same bytes as the single run's
records written tick by tick. The generic ticks are Python calls per simulation.
The numbers are in ``benchmarks/bench_batch.py``.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numba.typed import List

import ffotsmc_cli.config as C
from ffotsmc_cli.analysis.mae import mae_deg_mm, peak_deg_mm
from ffotsmc_cli.control.base import plain
from ffotsmc_cli.jit import kernel
from ffotsmc_cli.linalg import matvec
from ffotsmc_cli.plants.arm_model import CompiledArm, DriveState
from ffotsmc_cli.run.lockstep import (
    CheckState,
    PerturbationState,
    _arm_tick,
    _why_diverged,
    compiled_tick_parts,
    no_perturbation,
)
from ffotsmc_cli.run.safety import run_limits
from ffotsmc_cli.run.setup import (
    RunResult,
    Session,
    StopFlag,
    make_trajectory,
    planned_samples,
    prepare,
    sample_reference,
)

#: The ``plant.type`` whose runs batch.
BATCH_PLANT = "mujoco"
#: Ticks whose log rows a simulation holds before they are written (``_Sim.write_rows``).
ROWS_BLOCK = 240


@dataclass(frozen=True)
class BatchRun:
    """One simulation of a batch: what ``run.run_experiment`` is given for a single run."""

    exp: C.Experiment
    config_text: str
    variant: str | None = None
    log_path: str | Path | None = None
    config_label: str = ""
    overwrite: bool = False
    #: Write every tick to the log (False: the log holds the run's metadata and its end
    #: only; the tables come from the tick check, not the log, so they are the same).
    log_ticks: bool = True
    #: Metrics of ``analysis/metrics.py`` to report in ``RunResult.metrics`` for a
    #: completed run, computed as from its log (``run_rows``): from the errors and
    #: torques the tick kernel records, or, for a run on the generic tick, from its
    #: log, whose ticks are then written.
    metrics: tuple[str, ...] = ()


def batch_refusal(exp: C.Experiment, view: Any = None) -> str | None:
    """Why runs of ``exp`` cannot go in a batch (one line), or None when they can."""
    if exp.plant.type != BATCH_PLANT:
        return f'plant.type {exp.plant.type!r}: only plant.type = "{BATCH_PLANT}" runs in a batch'
    if view is not None:
        return "a live view watches one run at a time"
    return None


def default_threads(nsim: int) -> int:
    """The threads when none are asked for: one. The studies share the cores among worker
    processes instead (sweep, tune, compare: one batch on one thread per worker); a
    caller with the machine to itself asks for one per core, and gets that many
    batches side by side (``benchmarks/bench_batch.py``: 151x on two threads against
    82x on one, for the assembly task)."""
    return 1


def _arm_of(plant: Any) -> Any:
    """The MuJoCo arm inside a plant (a perturbed one wraps it)."""
    from ffotsmc_cli.plants.mujoco import MuJoCoArm

    arm = getattr(plant, "inner", plant) if not isinstance(plant, MuJoCoArm) else plant
    if not isinstance(arm, MuJoCoArm):
        raise C.ConfigError(f"plant: {type(plant).__name__} is not a MuJoCo arm; it cannot run in a batch")
    return arm


def _layout(arm: Any) -> tuple[Any, ...]:
    """What simulations of one batch share: the model's layout and the period's sub-steps."""
    m = arm.model
    return (arm.urdf, tuple(arm.joint_names), m.nq, m.nv, m.nbody, arm.substeps, arm.integrator)


# --- the compiled ticks of a batch -----------------------------------------------------------


@kernel
def _ticks(
    k: int,
    items: Any,
    active: np.ndarray,
    bad: np.ndarray,
    qpos: np.ndarray,
    xpos: np.ndarray,
    xmat: np.ndarray,
    qfrc: np.ndarray,
) -> int:
    """Tick k of every active simulation in ``items`` (one kernel state type each,
    :meth:`_Sim.kernel_item`): the state the batch reached (joint positions, and the
    end effector as ``MuJoCoArm._advance`` computes it: body position, plus the
    rotated offset summed in ``matvec``'s order), ``run/lockstep.py``'s ``_arm_tick``, and the
    joint torque into the batch's ``qfrc_applied``, and the tick's log row into the
    simulation's block of rows where it logs in blocks. A tick that ends its run
    leaves its code in ``bad`` and no torque; returns how many did."""
    nbad = 0
    for item in items:
        i = item[12]
        if not active[i]:
            continue
        body, off, has_off, ee, sig, taus = item[13], item[14], item[15], item[16], item[6], item[17]
        n = sig.shape[1]
        q = qpos[i, :n]
        pos = xpos[i, body]
        if has_off:
            matvec(xmat[i, body].reshape((3, 3)), off, ee)
            for j in range(3):
                ee[j] = ee[j] + pos[j]
        else:
            for j in range(3):
                ee[j] = pos[j]
        b = _arm_tick(
            k, q, ee, item[0], item[1], item[2], item[3], item[4], item[5], sig, item[7], item[8], item[9],
            item[10], item[11],
        )  # fmt: skip
        if taus.shape[0] > 0:  # the logged torque of the tick (run_rows' "tau")
            tau = sig[item[8]]
            for j in range(n):
                taus[k, j] = tau[j]
        rows = item[19]
        if rows.shape[0] > 0:  # the tick's log row, written in blocks (_Sim.write_rows)
            row, dst = item[18], rows[k % rows.shape[0]]
            for j in range(row.shape[0]):
                dst[j] = row[j]
            item[20][0] = k + 1
        if b:
            bad[i] = b
            nbad += 1
        else:
            tau_joint = item[2][1]
            for j in range(n):
                qfrc[i, j] = tau_joint[j]
    return nbad


def perturbation_state(plant: Any, planned: int) -> PerturbationState | None:
    """The compiled form of a ``PerturbedPlant``'s perturbation for ``planned`` ticks, or
    None where there is none or it has extra delay (that runs the generic tick). Every
    random number is drawn here, from the plant's own generators in the order its
    ``measure`` and ``apply`` draw them, so the run sees the same values."""
    from ffotsmc_cli.plants.perturbed import PerturbedPlant

    if not isinstance(plant, PerturbedPlant) or plant.cfg.delay_samples:
        return None
    n = plant.n_joints
    noisy = bool(plant._noisy)
    noise = np.zeros((0, 2, n))
    if noisy:
        noise = np.empty((planned, 2, n))
        rng = plant._rng
        for k in range(planned):  # measure(): the position's draws, then the velocity's
            noise[k, 0] = rng.standard_normal(n)
            noise[k, 1] = rng.standard_normal(n)
    torque = plant._torque
    ext = np.zeros((0, n))
    if torque is not None:
        ext = np.empty((planned, n))
        ext[0] = plant.inner._ext  # connect() set tau_ext(0); apply() sets the next one
        for k in range(1, planned):
            ext[k] = torque.at(k)
    return PerturbationState(
        noise, plant._pos_std, plant._vel_std, noisy, ext, torque is not None, np.zeros(n)
    )


@kernel
def _items_of(first: Any) -> Any:
    """A typed List of kernel items holding ``first``. Made in compiled code, which numba
    caches: a typed List made in Python compiles its methods anew in every process."""
    out = List()
    out.append(first)
    return out


@kernel
def _add_item(items: Any, item: Any) -> None:
    items.append(item)


# --- one simulation of the batch ----------------------------------------------------------


class _Sim:
    """One run of the batch: its session and the single run's tick, split at the engine.

    :meth:`before` is the tick up to the drive (the torque the engine holds is then
    in the arm's ``joint_torque``); :meth:`after` takes the state the engine reached.
    ``status`` is None while it runs."""

    def __init__(self, session: Session, log_ticks: bool = True, metrics: Sequence[str] = ()) -> None:
        self.session = session
        self.log_ticks = log_ticks
        self.metrics = tuple(m for m in metrics if m != "mae")
        plant = session.plant
        self.arm = _arm_of(plant)
        self.n = n = plant.n_joints
        planned = session.planned
        self.errors = np.zeros((planned, n))
        self.ee_err = np.zeros((planned, 3)) if session.ref_ee is not None else None
        self.limits = run_limits(session.exp, plant)
        self.status: str | None = None
        self.reason = ""
        self.done = 0
        self.wall_s = 0.0
        self.error: BaseException | None = None
        #: The batch it ran in, for the log's end record.
        self.note = "not started"
        arm = self.arm
        self._ee_body, self._off, self._has_offset = arm._ee, arm._off, arm._has_offset
        self._ee_buf = np.empty(3)
        self._pert = None
        self.compiled = compiled_tick_parts(session)
        if self.compiled is None:
            self.compiled = self._perturbed_parts()
        #: The applied torque of every tick, where the kernel records it for the metrics.
        self.taus = np.zeros((0, n))
        #: The log rows of the last ticks (a ring of ROWS_BLOCK), where the kernel writes
        #: them for :meth:`write_rows`; ``_rows_to[0]`` is one past the last one and
        #: ``_written`` the ticks written to the log, ``_compute`` the ticks' compute times.
        self.rows = np.zeros((0, 0))
        self._rows_to = np.zeros(1, dtype=np.int64)
        self._written = 0
        self._compute: np.ndarray | None = None
        if self.compiled is not None:
            self._init_compiled()
            if self.metrics and not log_ticks:
                self.taus = np.zeros((planned, n))
        else:
            self.log_ticks = log_ticks or bool(self.metrics)  # the metrics come from its log
            self._init_generic()

    def _perturbed_parts(self) -> tuple[Any, Any] | None:
        """The compiled parts of a perturbed arm (``_arm_tick`` with a perturbation), or None."""
        s = self.session
        ctrl = s.bound
        if ctrl is None or s.row_ee is None:
            return None
        state = ctrl.compiled_part()
        pert = perturbation_state(s.plant, s.planned) if state is not None else None
        if pert is None:
            return None
        self._pert = plain(pert)
        arm = self.arm  # the arm's own compiled part, which an external torque turns off
        return (CompiledArm(arm.sensor_state(), DriveState(arm._hi, arm.joint_torque), arm._advance), state)

    # The engine's side of the period.

    def bind(self, i: int, qpos: np.ndarray, xpos: np.ndarray, xmat: np.ndarray) -> None:
        """This simulation's rows (``i``) of the batch's live arrays."""
        self._q = qpos[i, : self.n]
        self._xpos = xpos[i, self._ee_body]
        self._xrot = xmat[i, self._ee_body].reshape(3, 3)

    def unbind(self) -> None:
        """Let go of the batch's arrays, so that the batch is freed when its run ends
        (a batch's thread pool left to the garbage collector would be freed in a forked
        child, where its threads do not exist, and hang it)."""
        self._q = self._xpos = self._xrot = None  # type: ignore[assignment]

    def reached(self) -> tuple[np.ndarray, np.ndarray]:
        """The true joint positions and end effector of the state the batch reached: what
        ``MuJoCoArm._advance`` returns (the same offset arithmetic, ``_true_ee``)."""
        if self._has_offset:
            matvec(self._xrot, self._off, self._ee_buf)  # fixed order, not BLAS (ffotsmc_cli/linalg.py)
            self._ee_buf += self._xpos
            return self._q, self._ee_buf
        return self._q, self._xpos

    # The compiled tick (run/lockstep.py, _compiled_ticks).

    def _init_compiled(self) -> None:
        s = self.session
        arm, ctrl = self.compiled
        bounds, errors, ee_ref, ee_errors = self.limits.check_args(self.errors, s.ref_ee, self.ee_err)
        self._check = plain(CheckState(bounds, errors, ee_errors))
        self._ee_ref = ee_ref
        self._ctrl = plain(ctrl)
        names = s.writer.joint_signals
        self._e_row, self._tau_row = names.index("e"), names.index("tau")
        self._sensors, self._drive = plain(arm.sensors), plain(arm.drive)
        if self.log_ticks:  # in blocks (a batch has no live view to feed tick by tick)
            self.rows = np.empty((ROWS_BLOCK, s.writer.row_size))
            self._x_at, self._ee_at = names.index("x") * self.n, len(names) * self.n
        if self._pert is None:  # nothing to add: the single run's tick, step for step
            self._pert = plain(no_perturbation(self.n))

    def kernel_item(self, i: int) -> tuple[Any, ...]:
        """This simulation (row ``i`` of the batch) for :func:`_ticks`."""
        s = self.session
        return (
            self._sensors, self._check, self._drive, self._pert, s.ref3, self._ee_ref, s.row_signals,
            self._e_row, self._tau_row, s.row_ee, s.row_ee_d, self._ctrl, i, self._ee_body,
            np.asarray(self._off, dtype=np.float64), self._has_offset, self._ee_buf, self.taus, s.row,
            self.rows, self._rows_to,
        )  # fmt: skip

    def write_rows(self) -> None:
        """The records of the ticks the kernel has put in :attr:`rows` since the last
        call: what ``run/lockstep.py``'s ``_compiled_ticks`` writes tick by tick (the
        tick records, and the log's Foxglove topics after their ticks), in the same
        order through ``LogWriter.write_rows``, so the same bytes. Called every
        ROWS_BLOCK ticks and at the end; ticks that fail to be written are not
        written again."""
        k0, k1 = self._written, int(self._rows_to[0])
        if k1 <= k0 or self._compute is None:
            return
        self._written = k1
        s, j0, n = self.session, k0 - k0 % ROWS_BLOCK, self.n
        rows, compute, w, h = self.rows, self._compute, s.writer, s.h
        topics = s.topics
        if topics is None:
            w.write_rows(k0, rows[k0 - j0 : k1 - j0], h, compute[k0 - j0 : k1 - j0])
            return
        # Tick by tick, a tick's topics follow its record: the records up to each tick
        # with topics, then its messages (all of the block's made in one call).
        every = topics.every
        ticks = np.arange(-(-k0 // every) * every, k1, every)
        times = w.log_times(k0, k1, h)
        stamps = times[ticks - k0]
        at = rows[ticks - j0]
        ee = ee_d = None
        if s.ref_ee is not None:
            ee, ee_d = at[:, self._ee_at : self._ee_at + 3], s.ref_ee[ticks]
        msgs = topics.arm.ticks(stamps, at[:, self._x_at : self._x_at + n], s.ref_x[ticks], ee, ee_d)
        k = k0
        for t, ts, m in zip(ticks.tolist(), stamps.tolist(), msgs, strict=True):
            a, b = k - j0, t + 1 - j0
            w.write_rows(k, rows[a:b], h, compute[a:b], times[k - k0 : t + 1 - k0])
            topics.write(t, ts, m)
            k = t + 1
        if k < k1:
            w.write_rows(k, rows[k - j0 : k1 - j0], h, compute[k - j0 : k1 - j0], times[k - k0 :])

    def diverged(self, bad: int, k: int) -> None:
        sig = self.session.row_signals
        self.status = "diverged"
        self.reason = _why_diverged(bad, k, self.session.h, self.limits, sig[0], sig[self._e_row])

    # The generic loop (run/lockstep.py, _generic_ticks), apply in its two halves.

    def _init_generic(self) -> None:
        s = self.session
        self._check_fn = self.limits.tick_check(self.errors, s.ref_ee, self.ee_err)
        self.before = self._before_generic
        self.after = self._after_generic

    def _before_generic(self, k: int) -> None:
        s, plant, perf = self.session, self.session.plant, time.perf_counter
        x, xdot = plant.measure()
        s.row_x[:] = x
        s.row_xdot[:] = xdot
        x, xdot = s.row_x, s.row_xdot
        c0 = perf()
        d = s.controller.step(x, xdot, s.ref_x[k], s.ref_v[k], s.ref_a[k])
        self._compute = perf() - c0
        ee = None
        if s.ref_ee is not None:
            s.row_ee[:] = plant.end_effector()
            ee = s.row_ee
        self._d, self._ee = d, ee
        bad = self._check_fn(k, x, xdot, d.tau, d.e, ee)
        if bad:
            self._log(k, x, xdot, d, d.tau, ee)
            self.status, self.reason = "diverged", _why_diverged(bad, k, s.h, self.limits, x, d.e)
            return
        try:
            self._tau = plant.actuate(d.tau)
        except BaseException:
            self._log(k, x, xdot, d, d.tau, ee)  # as commanded: the plant failed on it
            raise

    def _log(self, k: int, x: Any, xdot: Any, d: Any, tau: Any, ee: Any) -> None:
        if self.log_ticks:
            self.session.log(k, x, xdot, d, tau, ee, self.session.h, self._compute)

    def _after_generic(self, k: int) -> None:
        s, d = self.session, self._d
        q, ee = self.reached()
        s.plant.sampled(q, ee)
        s.controller.applied(self._tau)
        self._log(k, s.row_x, s.row_xdot, d, self._tau, self._ee)
        self.done = k + 1

    # The end (run/lockstep.py, run_lockstep).

    def finish(self) -> RunResult:
        """Close the log with the simulation's end and report it as a single run does."""
        s, plant, done = self.session, self.session.plant, self.done
        status, reason = self.status or "completed", self.reason
        ee_err = self.ee_err
        mae = mae_deg_mm(
            self.errors[:done],
            list(plant.revolute),
            list(plant.joint_names),
            None if ee_err is None else ee_err[:done],
        )
        try:
            s.finish(status, reason, extra={"mae": mae, "wall_s": f"{self.wall_s:.6f}", "batch": self.note})
        finally:
            plant.close()
        peak = peak_deg_mm(
            self.errors[:done], list(plant.revolute), None if ee_err is None else ee_err[:done]
        )
        res = s.result(status, reason, done, self.wall_s, mae, peak=peak)
        if self.metrics and status == "completed":
            res.metrics = self._metrics(done)
        return res

    def _metrics(self, done: int) -> dict[str, dict[str, float | None]]:
        """The metrics of the completed run: ``analysis.metrics.run_rows`` of its log, or
        the same function of the arrays that log would hold (``rows_of``)."""
        from ffotsmc_cli.analysis.metrics import rows_of, run_rows

        s = self.session
        if self.taus.shape[0] == 0:
            from ffotsmc_cli.logs import read_log

            return run_rows(read_log(s.log_path), self.metrics)
        ee_err, ref_ee = self.ee_err, s.ref_ee
        return rows_of(
            self.errors[:done], self.taus[:done], s.ref_x[:done],
            None if ee_err is None else ee_err[:done], None if ref_ee is None else ref_ee[:done],
            s.h, list(s.plant.revolute), self.metrics,
        )  # fmt: skip


# --- the batch ------------------------------------------------------------------------------


def run_batch(
    runs: Sequence[BatchRun], *, threads: int | None = None, stop: StopFlag | None = None
) -> list[RunResult | BaseException]:
    """Run ``runs`` as batches (module docstring); one result per run, in order: its
    :class:`RunResult`, or the exception that kept it from starting (a ConfigError, a
    log file that exists) or ended it (status "crashed"; the log says so too).

    ``threads``: the batch's threads (default :func:`default_threads`). ``stop``: an
    active :class:`StopFlag` to honour (a new one is entered otherwise)."""
    out: list[RunResult | BaseException | None] = [None] * len(runs)
    sims: list[tuple[int, _Sim]] = []
    references: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    try:
        for i, r in enumerate(runs):
            refusal = batch_refusal(r.exp)
            if refusal is not None:
                out[i] = C.ConfigError(refusal)
                continue
            try:
                session = prepare(
                    r.exp,
                    r.config_text,
                    r.variant,
                    log_path=r.log_path,
                    config_label=r.config_label,
                    overwrite=r.overwrite,
                    reference=_shared_reference(r.exp, references),
                )
            except Exception as exc:  # noqa: BLE001 - this run's failure; the others run
                out[i] = exc
                continue
            try:
                sims.append((i, _Sim(session, r.log_ticks, r.metrics)))
            except BaseException as exc:
                session.finish("crashed", f"setup: {type(exc).__name__}: {exc}")
                session.plant.close()
                if not isinstance(exc, Exception):
                    raise
                out[i] = exc
        groups: dict[tuple[Any, ...], list[tuple[int, _Sim]]] = {}
        for i, sim in sims:
            groups.setdefault(_layout(sim.arm), []).append((i, sim))
        flag = stop if stop is not None else StopFlag()
        with flag if stop is None else contextlib.nullcontext(), np.errstate(over="ignore", invalid="ignore"):
            for group in groups.values():
                _run_group([sim for _, sim in group], threads, flag)
    finally:
        # Every session is closed with how it ended, whatever ended this call.
        for i, sim in sims:
            if out[i] is None:
                if sim.status is None and sim.error is None:
                    sim.status = "interrupted"
                    sim.reason = sim.reason or f"KeyboardInterrupt after {sim.done} samples"
                try:  # the records still in its block, before its end
                    sim.write_rows()
                except Exception as exc:  # noqa: BLE001 - its log failed: it crashed
                    sim.error = sim.error or exc
                try:
                    out[i] = sim.finish() if sim.error is None else _crashed(sim)
                except Exception as exc:  # noqa: BLE001 - its log could not be closed
                    out[i] = exc
    return out  # type: ignore[return-value]


def _shared_reference(
    exp: C.Experiment, seen: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sampled reference of ``exp`` (``run.setup.sample_reference``, as ``prepare``
    samples it), computed once per trajectory and duration in a batch: a study's runs
    mostly share one. Each run gets its own copy; ``prepare`` checks it as it checks
    its own."""
    key = exp.trajectory.model_dump_json() + "|" + exp.run.model_dump_json() + f"|{exp.n_joints}"
    ref = seen.get(key)
    if ref is None:
        traj = make_trajectory(exp)
        ref = seen[key] = sample_reference(traj, planned_samples(exp, traj), exp.run.sample_time_s)
    return (ref[0].copy(), ref[1].copy(), ref[2].copy())


def _crashed(sim: _Sim) -> BaseException:
    """A simulation that raised: its log closed as "crashed", the exception returned."""
    exc = sim.error
    assert exc is not None
    sim.status = "crashed"
    sim.reason = f"{type(exc).__name__}: {exc} after {sim.done} samples"
    sim.finish()
    return exc


def split(planned: Sequence[int], parts: int) -> list[list[int]]:
    """The indices of runs of ``planned`` ticks each in ``parts`` groups of about equal
    work (longest first, each to the least loaded group; ties to the first), each
    group in index order; no group is empty."""
    parts = max(1, min(parts, len(planned)))
    load = [0] * parts
    groups: list[list[int]] = [[] for _ in range(parts)]
    for i in sorted(range(len(planned)), key=lambda i: (-planned[i], i)):
        g = min(range(parts), key=lambda g: (load[g], g))
        groups[g].append(i)
        load[g] += planned[i]
    return [sorted(g) for g in groups if g]


def _run_group(sims: list[_Sim], threads: int | None, stop: StopFlag) -> None:
    """Simulations of one layout, stepped until each has ended: with one thread one
    ``Batch`` in this thread; with T threads T batches of about equal work side by
    side, each on one thread of its own with its own controllers' kernels (which,
    like the batch's step, run without the GIL). The controllers of a tick then run
    in parallel as the physics does, where one batch on T threads would step the
    physics on T threads and the controllers on one, in turn; each simulation's
    arithmetic is the same either way."""
    threads = threads or default_threads(len(sims))
    parts = split([s.session.planned for s in sims], threads)
    if len(parts) == 1:
        _run_batch(sims, stop, "")
        return
    import threading

    errors: list[BaseException | None] = [None] * len(parts)

    def run(g: int) -> None:
        try:  # numpy's error state is per thread: as the calling thread's (run_batch)
            with np.errstate(over="ignore", invalid="ignore"):
                _run_batch([sims[i] for i in parts[g]], stop, f", one of {len(parts)} batches side by side")
        except BaseException as exc:  # noqa: BLE001 - raised again below, in the calling thread
            errors[g] = exc

    workers = [threading.Thread(target=run, args=(g,), name=f"ffotsmc-batch-{g}") for g in range(len(parts))]
    for w in workers:
        w.start()
    try:
        for w in workers:
            while w.is_alive():  # a timeout, so that this thread still takes SIGINT and SIGTERM
                w.join(0.1)
    except BaseException:  # stopped from outside while they run: they end too, logs closed
        if stop.requested is None:
            stop.requested = "SIGINT"
        for w in workers:
            w.join()
        raise
    raised = next((exc for exc in errors if exc is not None), None)
    if raised is not None:  # a KeyboardInterrupt or the like (_run_batch keeps the rest)
        raise raised


def _run_batch(sims: list[_Sim], stop: StopFlag, note: str) -> None:
    """One ``Batch`` of one thread for ``sims``, stepped until each has ended. An
    exception of the batch itself (not of one simulation's tick, which ends that one)
    ends those not yet ended as "crashed"; the batches beside it go on."""
    try:
        _step_batch(sims, stop, note)
    except Exception as exc:  # noqa: BLE001 - the batch itself failed: its runs crashed
        for s in sims:
            if s.status is None and s.error is None:
                s.error = exc


def _step_batch(sims: list[_Sim], stop: StopFlag, note: str) -> None:
    import mujoco
    from mujoco.batch import Batch

    nsim = len(sims)
    arms = [s.arm for s in sims]
    for s in sims:
        s.note = f"{nsim} simulation{'s' if nsim > 1 else ''} on 1 thread (mujoco.batch){note}"
    batch = Batch(arms[0].model, nsim, 1, persistent=True)
    batch.set_models([a.model for a in arms])
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = batch.state
    for i, a in enumerate(arms):  # each simulation starts as its arm's reset left it
        mujoco.mj_getState(a.model, a.data, state[i], spec)
    del state
    batch.forward(None, mujoco.mjtStage.mjSTAGE_VEL)  # the arm's reset ended with mj_step1
    qpos, qfrc = batch.bind("qpos"), batch.bind("qfrc_applied")
    xpos, xmat = batch.bind("xpos"), batch.bind("xmat")
    for i, s in enumerate(sims):
        s.bind(i, qpos, xpos, xmat)
    try:
        _step_group(sims, batch, (qpos, xpos, xmat, qfrc), arms[0].substeps, stop)
    finally:
        for s in sims:
            s.unbind()
        del qpos, qfrc, xpos, xmat, batch


def _step_group(
    sims: list[_Sim], batch: Any, arrays: tuple[np.ndarray, ...], substeps: int, stop: StopFlag
) -> None:
    """Tick after tick until every simulation of the batch has ended (module docstring).
    ``arrays``: the batch's bound qpos, xpos, xmat and qfrc_applied. The compiled
    simulations tick in one kernel call per state type (:func:`_ticks`), the others
    one after the other through their Python methods; each simulation's own steps
    keep the single run's order (tick, record, engine)."""
    import mujoco
    import numba
    from mujoco.batch import SimulationError

    vel = mujoco.mjtStage.mjSTAGE_VEL  # the period ends with mj_step1's stages
    nsim = len(sims)
    qpos, xpos, xmat, qfrc = arrays
    kinds: dict[Any, Any] = {}
    for i, s in enumerate(sims):
        if s.compiled is not None:
            item = s.kernel_item(i)
            key = numba.typeof(item)
            if key in kinds:
                _add_item(kinds[key], item)
            else:
                kinds[key] = _items_of(item)
    groups = list(kinds.values())
    compiled = [i for i, s in enumerate(sims) if s.compiled is not None]
    blocks = [i for i in compiled if sims[i].rows.shape[0]]
    compute_s = np.zeros(ROWS_BLOCK)
    for i in blocks:
        sims[i]._compute = compute_s
    generic = [i for i, s in enumerate(sims) if s.compiled is None]
    active = np.ones(nsim, dtype=np.uint8)
    bad = np.zeros(nsim, dtype=np.int64)
    ends: dict[int, list[int]] = {}
    for i, s in enumerate(sims):
        ends.setdefault(s.session.planned, []).append(i)
    planned = max(ends)
    left = nsim
    none = np.zeros(nsim, dtype=np.uint8)
    for items in groups:  # compiled (or loaded) before the first tick: nothing is active
        _ticks(0, items, none, bad, qpos, xpos, xmat, qfrc)
    perf = time.perf_counter
    wall0 = perf()

    def end(i: int, done: int, status: str | None = None, reason: str = "") -> None:
        nonlocal left
        s = sims[i]
        if status is not None:
            s.status, s.reason = status, reason
        s.done, s.wall_s = done, perf() - wall0
        active[i] = 0
        left -= 1

    for k in range(planned + 1):
        for i in ends.get(k, ()):
            if active[i]:
                end(i, k, "completed")
        if not left:
            return
        if stop.requested:
            for i in np.flatnonzero(active).tolist():
                end(i, k, "interrupted", f"{stop.requested} after {k} samples")
            return
        c0 = perf()
        nbad = 0
        for items in groups:
            nbad += _ticks(k, items, active, bad, qpos, xpos, xmat, qfrc)
        compute = (perf() - c0) / max(1, len(compiled))  # each simulation's share
        compute_s[k % ROWS_BLOCK] = compute
        if (k + 1) % ROWS_BLOCK == 0:
            for i in blocks:
                if active[i]:
                    try:
                        sims[i].write_rows()
                    except Exception as exc:  # noqa: BLE001 - this run's log failed; the others go on
                        sims[i].error = exc
                        bad[i] = 0
                        end(i, k)
        if nbad:
            for i in np.flatnonzero(bad).tolist():
                code, bad[i] = int(bad[i]), 0
                if active[i]:
                    sims[i].diverged(code, k)
                    end(i, k)
        for i in generic:
            if not active[i]:
                continue
            s = sims[i]
            try:
                s.before(k)
            except KeyboardInterrupt:
                raise
            except BaseException as exc:  # noqa: BLE001 - this simulation crashed; the others go on
                s.error = exc
            if s.status is not None or s.error is not None:
                end(i, k)
            else:
                qfrc[i, : s.n] = s.arm.joint_torque
        if not left:
            return
        ids = None if left == nsim else np.flatnonzero(active).astype(np.int32)
        try:
            batch.step(ids, substeps, vel)
        except SimulationError as exc:
            for i in exc.ids.tolist():
                sims[i].error = RuntimeError(f"MuJoCo: {batch.error(i)}")
                end(i, k)
        for i in generic:
            if active[i]:
                try:
                    sims[i].after(k)
                except KeyboardInterrupt:
                    raise
                except BaseException as exc:  # noqa: BLE001
                    sims[i].error = exc
                    end(i, k)
