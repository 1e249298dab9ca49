"""One place prepares a run: from a validated config to a :class:`Session`.

``prepare(exp, config_text, variant)`` builds everything a loop needs, in an order
that refuses bad input before anything moves: the reference (sampled up front, so
the loop only takes rows), the controller, the safety check of the reference
against a wall-clock plant's limits (before its bus is opened), the plant (from the
registry, ``plants/base.py``), the desired end-effector path (one batch of forward
kinematics, where the plant has them), the metadata and the log writer. The loop
is then chosen by the plant's clock (``run/__init__.py``), never by ``plant.type``.

Every loop writes a tick with :meth:`Session.log` and ends with
:meth:`Session.finish`; both loops, ``identify`` and ``compare`` go through here.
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
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, ClassVar, NamedTuple

import numpy as np
from numpy.typing import NDArray

import ffotsmc_cli.config as C
from ffotsmc_cli import __version__
from ffotsmc_cli.control.base import Controller
from ffotsmc_cli.control.trajectory import ConstantReference, SineReference, Trajectory
from ffotsmc_cli.jit import warm_up
from ffotsmc_cli.logs import LogWriter, git_revision
from ffotsmc_cli.logs.provenance import machine_provenance
from ffotsmc_cli.plants.base import KINEMATICS, Plant, make_plant, plant_class
from ffotsmc_cli.plants.perturbed import perturbed
from ffotsmc_cli.run.controllers import make_controller, resolve
from ffotsmc_cli.run.inputs import attachments_for

# --- the parts of a run, from the config ---------------------------------------------


def make_trajectory(exp: C.Experiment) -> Trajectory:
    n = exp.n_joints
    tr = exp.trajectory
    if isinstance(tr, C.ConstantTrajectory):
        return ConstantReference(np.array(C.per_joint(tr.position, n)))
    if isinstance(tr, C.SineTrajectory):
        return SineReference(
            C.per_joint(tr.amplitude, n), C.per_joint(tr.frequency_hz, n), C.per_joint(tr.offset, n)
        )
    from ffotsmc_cli.config.trajectory_files import from_config

    return from_config(tr, n)


class NominalModel(NamedTuple):
    """The identified diagonal model of eq. (2) a config gives, per joint (kg m^2, N m s/rad),
    and its torque limit (N m; inf where none)."""

    mo: NDArray[np.float64]
    co: NDArray[np.float64]
    torque_limit: NDArray[np.float64]


def nominal_model(exp: C.Experiment) -> NominalModel:
    """Mo, Co and the torque limit of a built-in ``[controller]`` table."""
    c, n = exp.controller, exp.n_joints
    if not isinstance(c, C.ControllerConfig):
        raise C.ConfigError(f"controller.type {c.type!r}: this needs a built-in controller's Mo and Co")
    return NominalModel(
        np.array(C.per_joint(c.Mo, n)),
        np.array(C.per_joint(c.Co, n)),
        np.array(C.per_joint(c.torque_limit, n, default=np.inf)),
    )


def duration_s(exp: C.Experiment, trajectory: Trajectory) -> float:
    if exp.run.duration_s is not None:
        return exp.run.duration_s
    if trajectory.duration_s is not None:
        return trajectory.duration_s
    return 5.0


#: Most samples a run may plan (its reference is sampled up front): 1e7, 5.6 h at 2 ms.
MAX_SAMPLES = 10_000_000


def planned_samples(exp: C.Experiment, trajectory: Trajectory) -> int:
    """Samples of the run; more than :data:`MAX_SAMPLES` per joint (the reference a run
    holds: three signals of 8 bytes per sample and joint, 240 MB at the bound) is a
    ConfigError before any is sampled. ``validate`` and ``run`` ask the same."""
    d, h, n = duration_s(exp, trajectory), exp.run.sample_time_s, exp.n_joints
    if not d / h <= MAX_SAMPLES / n:
        per = "" if n == 1 else f" of {n} joints ({MAX_SAMPLES / n:.4g} samples)"
        raise C.ConfigError(
            f"run: {d:g} s at sample_time_s = {h:g} s is {d / h:.4g} samples; at most {MAX_SAMPLES:.0e}"
            + (f" joint-samples{per}" if per else "")
        )
    return round(d / h)


#: Samples of the reference that ``validate`` holds at once.
CHUNK_SAMPLES = 65_536


def reference_chunks(traj: Trajectory, samples: int, h: float, chunk: int = CHUNK_SAMPLES):  # noqa: ANN201
    """(k0, x_d, xdot_d, xddot_d) for the samples k0 <= k < k0 + chunk, in order, up to
    ``samples``: the reference of :func:`sample_reference` in pieces of bounded size."""
    for k0 in range(0, samples, chunk):
        n = min(chunk, samples - k0)
        many = getattr(traj, "sample_many", None)
        if many is not None:
            out = many((k0 + np.arange(n)) * h)
            yield k0, out[0], out[1], out[2]
            continue
        out = np.empty((3, n, traj.n_joints))
        for k in range(n):
            out[0, k], out[1, k], out[2, k] = traj.sample((k0 + k) * h)
        yield k0, out[0], out[1], out[2]


def sample_reference(traj: Trajectory, samples: int, h: float) -> tuple[NDArray, NDArray, NDArray]:
    """x_d, xdot_d, xddot_d at t = k h for k < samples, each (samples, n)."""
    many = getattr(traj, "sample_many", None)
    if many is not None:  # all at once (PiecewiseQuintic)
        out = many(np.arange(samples) * h)
        return out[0], out[1], out[2]
    n = traj.n_joints
    out = np.empty((3, samples, n))
    for k in range(samples):
        x, v, a = traj.sample(k * h)
        out[0, k], out[1, k], out[2, k] = x, v, a
    return out[0], out[1], out[2]


def make_lockstep_plant(exp: C.Experiment) -> Plant:
    """The config's plant, for work that drives it in lock-step (identification)."""
    cls = _plant_class(exp)
    if cls.clock != "lockstep":
        raise C.ConfigError(
            f"plant.type: {exp.plant.type!r} runs on the wall clock; this needs a simulated plant"
        )
    return make_plant(exp.plant, exp.run.sample_time_s)


#: The modules whose kernels a run may call (each registers its warm-up, ``jit.warm_up_with``).
KERNEL_MODULES = (
    "ffotsmc_cli.jit",
    "ffotsmc_cli.control.fractional",
    "ffotsmc_cli.control.controller",
    "ffotsmc_cli.control.pid",
    "ffotsmc_cli.control.adrc",
    "ffotsmc_cli.plants.arm_model",
    "ffotsmc_cli.run.safety",
    "ffotsmc_cli.run.lockstep",
    "ffotsmc_cli.logs.schema",
    "ffotsmc_cli.logs.writer",
    "ffotsmc_cli.viewer.urdf_kinematics",
    "ffotsmc_cli.viewer.foxglove_topics",
)


def warm_up_for(exp: C.Experiment) -> None:
    """Compile or load, in this process, every kernel a run of ``exp`` uses
    (``ffotsmc_cli/jit.py``): those of :data:`KERNEL_MODULES` and of the plant's and the
    controller's own modules. A process that forks run workers calls it first, so
    that each worker inherits them instead of loading them again."""
    import importlib

    for name in KERNEL_MODULES:
        importlib.import_module(name)
    _plant_class(exp)  # imports the plant's module, with its kernels
    resolve(exp)  # and the controller's
    warm_up()


def _plant_class(exp: C.Experiment) -> type[Plant]:
    try:
        return plant_class(exp.plant.type)
    except ValueError as exc:
        raise C.ConfigError(f"plant.type: {exc}") from None


# --- what a run reports ----------------------------------------------------------------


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
    #: Loop timing statistics (wall-clock runs): e.g. jitter_p50_us, missed_deadlines.
    timing: dict[str, float] = field(default_factory=dict)
    #: Largest |e| per row, deg or mm (lock-step runs).
    peak: dict[str, float] = field(default_factory=dict)
    #: metric -> row -> value, where the loop computed metrics (``run/batch.py``).
    metrics: dict[str, dict[str, float | None]] = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return self.samples * self.h

    @property
    def real_time_factor(self) -> float:
        return self.duration_s / self.wall_s if self.wall_s > 0 else math.inf


class StopFlag:
    """Set by SIGINT (and SIGTERM) while a run is active; restores handlers after.

    Flags nest: a flag entered while an outer one is active (a comparison's runs, one
    after the other) starts with the outer one's request, so a signal that came while
    a run was being set up still stops that run's loop, and a signal during the inner
    one's life sets both."""

    _active: ClassVar[list[StopFlag]] = []

    def __init__(self) -> None:
        self.requested: str | None = None
        self._old: dict[int, object] = {}

    def _handler(self, signum: int, frame: object) -> None:
        name = signal.Signals(signum).name
        for flag in (*StopFlag._active, self):
            if flag.requested is None:
                flag.requested = name

    @property
    def signum(self) -> int | None:
        """The number of the signal that asked for the stop (None: none did)."""
        return None if self.requested is None else int(signal.Signals[self.requested])

    def __enter__(self) -> StopFlag:
        outer = next((f.requested for f in reversed(StopFlag._active) if f.requested), None)
        if self.requested is None:
            self.requested = outer
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
            StopFlag._active.append(self)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)  # type: ignore[arg-type]
        if self in StopFlag._active:
            StopFlag._active.remove(self)


def utc_stamp() -> str:
    return datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")


def default_log_path(exp: C.Experiment, log_dir: str | None = None) -> Path:
    base = Path(log_dir or exp.log.dir) / f"{exp.name}-{utc_stamp()}.mcap"
    path, i = base, 1
    while path.exists():
        path = base.with_name(f"{base.stem}-{i}.mcap")
        i += 1
    return path


def run_metadata(
    exp: C.Experiment, controller: Any, plant: Plant, planned: int, config_label: str
) -> dict[str, str]:
    """The ``ffotsmc`` metadata record of a run's log (see ``logs/``): ``variant`` is the
    controller's label (a variant, a baseline, a plug-in's name), ``controller`` its type."""
    n = exp.n_joints
    meta = {
        "name": exp.name,
        "version": __version__,
        "git_revision": git_revision(Path(__file__).resolve().parent),
        "variant": controller.label,
        "controller": f"{type(controller).__module__}:{type(controller).__qualname__}",
        "sample_time_s": repr(exp.run.sample_time_s),
        "n_joints": str(n),
        "joint_names": json.dumps(list(plant.joint_names)),
        "revolute": json.dumps(list(plant.revolute)),
        "plant": exp.plant.type,
        "config": config_label,
        "planned_samples": str(planned),
        "started_utc": datetime.now(UTC).isoformat(),
        "python": sys.version.split()[0],
        "pid": str(os.getpid()),
    }
    if hasattr(controller, "metadata"):
        meta.update({k: str(v) for k, v in controller.metadata().items()})
    meta.update({k: str(v) for k, v in plant.log_metadata().items()})
    meta["provenance"] = json.dumps(machine_provenance())
    return meta


# --- the session -----------------------------------------------------------------------


@dataclass
class Session:
    """A prepared run: the plant, controller, sampled reference, metadata and log writer."""

    exp: C.Experiment
    #: The controller's label (a variant, a baseline, a plug-in's name).
    variant: str
    plant: Plant
    controller: Controller
    ref_x: NDArray[np.float64]
    ref_v: NDArray[np.float64]
    ref_a: NDArray[np.float64]
    #: Desired end-effector path (planned, 3) in m, where the plant has kinematics.
    ref_ee: NDArray[np.float64] | None
    writer: LogWriter
    log_path: Path
    metadata: dict[str, str]
    #: The log's Foxglove topics (/tf ...; ``viewer/foxglove_topics.py``) and the live view
    #: (``viewer/live.py``), each called after the tick is written; None when off.
    topics: Any = None
    view: Any = None
    #: Why the Foxglove topics are off, for the end record ('' when on or not applicable).
    topics_note: str = ""

    @property
    def h(self) -> float:
        return self.exp.run.sample_time_s

    @property
    def planned(self) -> int:
        return self.ref_x.shape[0]

    @property
    def name(self) -> str:
        return self.exp.name

    def __post_init__(self) -> None:
        # The log row of the tick being written (LogWriter.write_row): the loop and the
        # controller write into it where they can (row_x, row_xdot, row_ee and the
        # controller's signals, bound below), and log() fills in the rest. Its joint
        # signals are the writer's, by name: the loop's, then the controller's.
        n, w = self.plant.n_joints, self.writer
        names = w.joint_signals
        self.row = np.full(w.row_size, math.nan)
        #: The row's joint signals (len(joint_signals), n), its end effector and reference (3 each).
        self.row_signals = signals = self.row[: n * len(names)].reshape(len(names), n)
        at = {name: i for i, name in enumerate(names)}
        self.row_x, self.row_xdot = signals[at["x"]], signals[at["xdot"]]
        self._row_ref = signals[at["x_d"] : at["xddot_d"] + 1]
        #: The controller's signals (its declared order), and their e and tau rows.
        self.row_controller = signals[at["xddot_d"] + 1 :]
        self.row_e, self.row_tau = signals[at["e"]], signals[at["tau"]]
        self.row_ee = self.row[n * len(names) :][:3] if w.with_ee else None
        self.row_ee_d = self.row[n * len(names) :][3:6] if w.with_ee else None
        #: (planned, 3, n): x_d, xdot_d, xddot_d per tick, as the row holds them (built
        #: on first use, by a loop that takes the reference a tick at a time).
        self._ref3: NDArray[np.float64] | None = None
        #: The controller whose signals are written straight into the row (else None: a
        #: stand-in that only has step and applied, whose signals log() copies).
        self.bound: Controller | None = None
        if isinstance(self.controller, Controller):
            self.controller.bind_output(self.row_controller)
            self.bound = self.controller
        #: Called after each tick's record (topics, live view), or None when there is neither.
        self.after_tick = self._after_tick if (self.topics is not None or self.view is not None) else None

    @property
    def ref3(self) -> NDArray[np.float64]:
        """The reference as (planned, 3, n): rows x_d, xdot_d, xddot_d of each tick."""
        if self._ref3 is None or self._ref3.shape[0] != self.ref_x.shape[0]:
            self._ref3 = np.ascontiguousarray(np.stack([self.ref_x, self.ref_v, self.ref_a], axis=1))
        return self._ref3

    def log(
        self,
        k: int,
        x: NDArray[np.float64],
        xdot: NDArray[np.float64],
        d: Any,
        tau: NDArray[np.float64],
        ee: NDArray[np.float64] | None,
        period_s: float,
        compute_s: float,
        feedback_age_s: float = 0.0,
        overrun: bool = False,
        log_time_ns: int | None = None,
    ) -> None:
        """Write tick k: state, reference, the controller's signals and the applied ``tau``.

        What the loop already wrote into :attr:`row` (x into ``row_x``, ee into
        ``row_ee``, the bound controller's diagnostics) is not copied again. Call it
        after the controller's ``applied``: the row's tau becomes the applied torque."""
        if x is not self.row_x:
            self.row_x[:] = x
        if xdot is not self.row_xdot:
            self.row_xdot[:] = xdot
        ref = self._row_ref  # from ref_x, ref_v, ref_a, which identify replaces after set-up
        ref[0], ref[1], ref[2] = self.ref_x[k], self.ref_v[k], self.ref_a[k]
        if self.bound is None or d is not self.bound.diag:
            rc = self.row_controller
            for i, a in enumerate(d):
                rc[i] = a
        if tau is not self.row_tau:
            self.row_tau[:] = tau
        if self.row_ee is not None:
            if ee is not self.row_ee:
                self.row_ee[:] = math.nan if ee is None else ee
            self.row_ee_d[:] = self.ref_ee[k]
        self.writer.write_row(
            k, k * self.h, self.row, period_s, compute_s, feedback_age_s, overrun, log_time_ns
        )
        if self.after_tick is not None:
            self.after_tick(k, x, d, tau, ee, period_s, compute_s, feedback_age_s)

    def _after_tick(
        self,
        k: int,
        x: NDArray[np.float64],
        d: Any,
        tau: NDArray[np.float64],
        ee: NDArray[np.float64] | None,
        period_s: float,
        compute_s: float,
        feedback_age_s: float,
    ) -> None:
        """What follows a tick's record: the log's Foxglove topics and the live view."""
        if self.topics is not None:
            self.topics.tick(k, x, self.ref_x[k], ee, None if ee is None else self.ref_ee[k])
        if self.view is not None:
            self.view(k, x, d, tau, ee, period_s, compute_s, feedback_age_s)

    def finish(self, status: str, reason: str, extra: dict[str, Any] | None = None) -> None:
        """Close the live view, then the log with how the run ended (idempotent)."""
        extra = dict(extra or {})
        if self.view is not None:
            extra["live_view"] = self.view.close()
        if self.topics_note:
            extra["foxglove_topics"] = self.topics_note
        self.writer.finish(status, reason, extra=extra)

    def result(
        self,
        status: str,
        reason: str,
        samples: int,
        wall_s: float,
        mae: dict[str, float],
        timing: dict[str, float] | None = None,
        peak: dict[str, float] | None = None,
    ) -> RunResult:
        return RunResult(
            name=self.name,
            variant=self.variant,
            log_path=str(self.log_path),
            samples=samples,
            planned_samples=self.planned,
            h=self.h,
            status=status,
            reason=reason,
            wall_s=wall_s,
            joint_names=list(self.plant.joint_names),
            mae=mae,
            revolute=list(self.plant.revolute),
            timing=timing or {},
            peak=peak or {},
        )


def prepare(
    exp: C.Experiment,
    config_text: str,
    variant: str | None = None,
    *,
    log_path: str | Path | None = None,
    config_label: str = "",
    controller: Any = None,
    extra_metadata: dict[str, str] | None = None,
    overwrite: bool = False,
    view: Any = None,
    reference: tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]] | None = None,
) -> Session:
    """Everything a loop needs for one run (module docstring). The plant is connected;
    on any failure here it is closed again and nothing is left open. An existing
    log file is never replaced unless ``overwrite`` (FileExistsError, before the
    plant is built). ``view``: a ``viewer.live.LiveViewSpec`` to watch the run live.

    ``variant`` is the label of the controller to run (None: the config's own;
    ``run/controllers.py``). ``controller`` replaces the one built from the config: a
    :class:`Controller`, or a stand-in with ``step``, ``applied`` and the ``signals``
    and ``label`` of the controller it stands for (tests inject faults this way).
    ``reference`` (x_d, xdot_d, xddot_d, each (samples, n)) replaces the config's
    trajectory (identification's excitation); it is checked as the trajectory is."""
    from ffotsmc_cli.run.safety import check_reference, check_reference_limits, run_limits

    h = exp.run.sample_time_s
    cls = _plant_class(exp)
    if controller is not None:
        ctrl, variant = controller, controller.label
    else:
        ctrl = make_controller(exp, variant)
        variant = ctrl.label
    if reference is None:
        traj = make_trajectory(exp)
        planned = planned_samples(exp, traj)
        ref_x, ref_v, ref_a = sample_reference(traj, planned, h)
    else:
        ref_x, ref_v, ref_a = (np.ascontiguousarray(r, dtype=np.float64) for r in reference)
        planned = ref_x.shape[0]
    if cls.clock == "wall":  # the arm's limits, before its bus is even opened
        check_reference(exp.plant, ref_x, ref_v, h)
    check_reference_limits(run_limits(exp), ref_x, ref_v, ref_a, h)  # [limits]
    path = Path(log_path) if log_path else default_log_path(exp)
    if not overwrite and (path.exists() or path.is_symlink()):
        raise FileExistsError(17, "log file exists (use --force to replace it)", str(path))
    plant = make_plant(exp.plant, h)
    live = writer = None
    try:
        plant = perturbed(plant, exp.perturbation)  # on failure the plant itself is closed below
        plant.connect()
        check_reference_limits(run_limits(exp, plant), ref_x, ref_v, ref_a, h)  # and the plant's
        ref_ee = plant.forward_kinematics(ref_x) if KINEMATICS in plant.capabilities else None
        meta = run_metadata(exp, ctrl, plant, planned, config_label)
        attachments, inputs = attachments_for(exp)
        meta["inputs"] = json.dumps(inputs)
        meta.update(extra_metadata or {})
        live = _live_view(view, exp, variant, plant, meta, ref_x, ref_ee, ("x", "xdot", "x_d", *ctrl.signals))
        writer = LogWriter(
            path,
            n_joints=plant.n_joints,
            with_ee=ref_ee is not None,
            metadata=meta,
            config_text=config_text,
            start_time_ns=time.time_ns(),
            chunk_size=exp.log.chunk_size_bytes,
            overwrite=overwrite,
            attachments=attachments,
            controller_signals=ctrl.signals,
        )
        topics, note = _foxglove_topics(writer, meta, plant, h)
        warm_up_for(exp)  # every compiled kernel ready before the first tick (ffotsmc_cli/jit.py)
    except BaseException as exc:
        if writer is not None:  # the Foxglove topics failed (a write error): the file says so
            writer.finish("crashed", f"setup: {type(exc).__name__}: {exc}")
        if live is not None:
            live.close()
        plant.close()
        raise
    return Session(
        exp, variant, plant, ctrl, ref_x, ref_v, ref_a, ref_ee, writer, path, meta, topics, live, note
    )


def _foxglove_topics(writer: LogWriter, meta: dict[str, str], plant: Plant, h: float) -> tuple[Any, str]:
    """/robot_description, /tf_static, /tf and the end-effector points, where the plant names
    a URDF (``viewer/foxglove_topics.py``); a URDF they cannot use only turns them off."""
    from ffotsmc_cli.viewer.foxglove_topics import TF_RATE_HZ, FoxgloveTopics, kinematics_from_metadata
    from ffotsmc_cli.viewer.urdf_kinematics import UrdfError

    try:
        kin = kinematics_from_metadata(meta, list(plant.joint_names))
    except UrdfError as exc:
        return None, f"off: {exc}"
    if kin is None:
        return None, ""
    return FoxgloveTopics(writer, kin, round(1.0 / (TF_RATE_HZ * h))), ""


def _live_view(
    spec: Any,
    exp: C.Experiment,
    variant: str,
    plant: Plant,
    meta: dict[str, str],
    ref_x: Any,
    ref_ee: Any,
    signals: Any,
) -> Any:
    if spec is None:
        return None
    from ffotsmc_cli.viewer.live import LiveView

    return LiveView(
        spec,
        name=exp.name,
        variant=variant,
        joint_names=list(plant.joint_names),
        revolute=list(plant.revolute),
        h=exp.run.sample_time_s,
        wall_clock=plant.clock == "wall",
        metadata=meta,
        ref_x=ref_x,
        ref_ee=ref_ee,
        signals=tuple(signals),
    ).start()
