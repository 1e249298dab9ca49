"""The actuator and sensor model every simulated arm shares, written once.

A simulated URDF arm (``plants/pybullet.py``, ``plants/mujoco.py``) is a physics
engine between two engine-independent halves, both here in :class:`SimulatedArm`:

    apply(tau):  tau_applied = actuate(tau)         # the drive: torque limit
                 q, ee = engine.advance(tau_joint)  # the engine: one period, tau held
                 sample(q, ee)                      # the sensors: encoder, delay
    measure():   the delayed encoder reading        # what the controller sees

* Drive (:meth:`SimulatedArm._actuate`): the commanded torque is clipped to
  +-torque_limit_j. ``tau_applied`` is what the drive produced (returned by
  ``apply``, logged, fed to the SPO); ``tau_joint`` is the torque acting on the
  joint that the engine integrates. Today they are the same array.
* Sensors (:meth:`SimulatedArm._sample`): positions quantised to counts_per_rev
  per joint revolution (0 = ideal), velocity the backward difference of the
  quantised positions (a drive without a tachometer), and a per-joint
  measurement delay: ``measure()`` at tick k returns the reading of tick
  k - delay_j. ``end_effector()`` is the true (unquantised) end-effector
  position of the same instant (the largest delay, if they differ), so the
  Cartesian rows of a table describe the same samples as the joint rows.
* Rotor inertia, viscous and Coulomb friction are validated here but belong to
  the physics: each engine maps them onto its own model (PyBullet through the
  mass matrix, MuJoCo natively), and ``tests/test_mujoco.py`` checks that the
  two give the same motion.

Where perturbations of the arm go, one place each for both engines: sensor
noise and extra measurement delay in :meth:`_sample` and the ring buffers of
:meth:`_init_model` (or around the plant, for what only changes the signals);
an external torque disturbance in :meth:`_actuate`, added to ``tau_joint``
only (it is not something the drive applied, so ``tau_applied``, and with it
the log and the SPO, stay the drive's); a payload at the end effector changes a
link's inertia, which only the engine can do: a parameter here and one hook per
engine. With a perturbation off, each engine must stay bit-identical to itself.

Each engine implements :meth:`_advance` (hold ``tau_joint`` over one period and
return the true joint positions and end effector of the new state), its own
``reset``, ``forward_kinematics``, ``mass_matrix``, ``true_state``, ``close``
and ``_physics_metadata``. What both do alike when they are built is here too:
:func:`choose_joints` (which URDF joints are actuated), :func:`arm_kwargs` and
:func:`build_arm` (from the ``[plant]`` table to the plant).
"""

from __future__ import annotations

import abc
import contextlib
import json
import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ffotsmc_cli.config.types import ConfigError
from ffotsmc_cli.jit import kernel, warm_up_with
from ffotsmc_cli.plants.base import (
    EXTERNAL_TORQUE,
    KINEMATICS,
    UNQUANTISED_COUNTS_PER_REV,
    Plant,
    StartPosition,
)

#: Stand-in resolution for "no quantisation" (counts_per_rev = 0): 2^50 counts per
#: revolution, 5.6e-15 rad, below what a float64 angle of order 1 resolves anyway.
IDEAL_COUNTS = float(2**50)

ArmT = TypeVar("ArmT", bound="SimulatedArm")


class SensorState(NamedTuple):
    """The simulated encoders' state, for compiled code (:func:`encoder_sample`,
    :func:`encoder_read`): ``pos`` = [newest ring row, samples taken]; the rings of
    quantised positions ``Q``, velocities ``V`` and true end effectors ``E``; the
    quantisation (``q_scale`` counts per rad, ``q_step`` rad per count, ``quantise``);
    1/h; the per-joint delays and the end effector's (samples)."""

    pos: NDArray[np.int64]
    Q: NDArray[np.float64]
    V: NDArray[np.float64]
    E: NDArray[np.float64]
    q_scale: NDArray[np.float64]
    q_step: NDArray[np.float64]
    inv_h: float
    quantise: bool
    delays: NDArray[np.int64]
    ee_delay: int


class DriveState(NamedTuple):
    """The drive's torque limit and the engine's joint-torque array it writes."""

    limit: NDArray[np.float64]
    tau_joint: NDArray[np.float64]


class CompiledArm(NamedTuple):
    """What a simulated arm declares for a compiled lock-step tick (``run/lockstep.py``):
    its sensors and drive as kernel state, and ``advance(tau_joint)``, the engine's
    step over one period returning the true joint positions and end effector."""

    sensors: SensorState
    drive: DriveState
    advance: Callable[[NDArray[np.float64]], tuple[Any, Any]]


@kernel
def sense(k: int, q: NDArray[np.float64], ee: NDArray[np.float64], s: SensorState,
          x: NDArray[np.float64], xdot: NDArray[np.float64], ee_read: NDArray[np.float64]) -> None:
    """The sensors of tick k: the state the engine reached at the end of the last period
    (``q``, ``ee``; at k = 0 the reset filled the rings) sampled, then the delayed
    reading into ``x``, ``xdot``, ``ee_read`` (what :meth:`SimulatedArm.measure` and
    ``end_effector`` give after :meth:`SimulatedArm.apply`)."""
    if k > 0:
        encoder_sample(q, ee, s.pos, s.Q, s.V, s.E, s.q_scale, s.q_step, s.inv_h, s.quantise)
    encoder_read(s.pos, s.Q, s.V, s.E, s.delays, s.ee_delay, x, xdot, ee_read)


@kernel
def drive_clip(tau: NDArray[np.float64], limit: NDArray[np.float64], out: NDArray[np.float64]) -> bool:
    """The drive: ``out`` = tau clipped to +-limit (NaN passes); whether any was clipped."""
    if tau.shape[0] != limit.shape[0] or out.shape[0] != limit.shape[0]:
        raise ValueError("drive: the torque needs one value per joint")
    clipped = False
    for j in range(tau.shape[0]):
        t, lim = tau[j], limit[j]
        if t > lim:
            out[j], clipped = lim, True
        elif t < -lim:
            out[j], clipped = -lim, True
        else:
            out[j] = t
    return clipped


@kernel
def encoder_quantise(
    q: NDArray[np.float64],
    q_scale: NDArray[np.float64],
    q_step: NDArray[np.float64],
    quantise: bool,
    out: NDArray[np.float64],
) -> None:
    """Encoder positions into ``out``: ``q`` rounded to whole counts (``q_scale`` counts
    per rad, ``q_step`` rad per count), or ``q`` itself without quantisation."""
    if q.shape[0] != out.shape[0] or q_scale.shape[0] != out.shape[0]:
        raise ValueError("encoder: one position per joint")
    for j in range(out.shape[0]):
        out[j] = np.rint(q[j] * q_scale[j]) * q_step[j] if quantise else q[j]


@kernel
def encoder_sample(
    q: NDArray[np.float64],
    ee: NDArray[np.float64],
    pos: NDArray[np.int64],
    Q: NDArray[np.float64],
    V: NDArray[np.float64],
    E: NDArray[np.float64],
    q_scale: NDArray[np.float64],
    q_step: NDArray[np.float64],
    inv_h: float,
    quantise: bool,
) -> None:
    """The sensors at the end of a period into the next row of the rings (``pos`` =
    [newest row, samples taken], both moved on): encoder positions (quantised to
    whole counts), their backward difference as the velocity, the true end effector."""
    if q.shape[0] != Q.shape[1] or ee.shape[0] != 3:
        raise ValueError("encoder: one position per joint and a 3-D end effector")
    prev = pos[0]
    w = prev + 1 if prev + 1 < Q.shape[0] else 0
    pos[0] = w
    pos[1] += 1
    encoder_quantise(q, q_scale, q_step, quantise, Q[w])
    for j in range(Q.shape[1]):
        V[w, j] = (Q[w, j] - Q[prev, j]) * inv_h
    for i in range(3):
        E[w, i] = ee[i]


@kernel
def encoder_read(
    pos: NDArray[np.int64],
    Q: NDArray[np.float64],
    V: NDArray[np.float64],
    E: NDArray[np.float64],
    delays: NDArray[np.int64],
    ee_delay: int,
    x: NDArray[np.float64],
    xdot: NDArray[np.float64],
    ee: NDArray[np.float64],
) -> None:
    """What the controller sees now, into ``x``, ``xdot``, ``ee``: joint j's reading of
    ``delays[j]`` periods ago, the end effector of ``ee_delay`` periods ago."""
    if x.shape[0] != Q.shape[1] or xdot.shape[0] != Q.shape[1] or ee.shape[0] != 3:
        raise ValueError("encoder read: one value per joint and a 3-D end effector")
    w, L = pos[0], Q.shape[0]
    for j in range(Q.shape[1]):
        r = (w - delays[j]) % L
        x[j] = Q[r, j]
        xdot[j] = V[r, j]
    r = (w - ee_delay) % L
    for i in range(3):
        ee[i] = E[r, i]


@warm_up_with
def _warm_up() -> None:
    one, ring, pos = np.ones(1), np.ones((2, 1)), np.zeros(2, dtype=np.int64)
    drive_clip(one, one, one)
    encoder_quantise(one, one, one, True, one.copy())
    encoder_sample(one, np.ones(3), pos, ring, ring.copy(), np.ones((2, 3)), one, one, 1.0, True)
    encoder_read(pos, ring, ring, np.ones((2, 3)), np.zeros(1, dtype=np.int64), 0, one, one, np.ones(3))


def per_joint_array(value: ArrayLike, n: int, name: str, dtype: Any = np.float64) -> NDArray:
    """A per-joint parameter as an array of length n; a single value broadcasts."""
    a = np.asarray(value, dtype=dtype)
    a = np.broadcast_to(a, (n,)).copy() if a.ndim == 0 or a.size == 1 else a.copy()
    if a.shape != (n,):
        raise ValueError(f"{name}: expected {n} values, got {a.size}")
    return a


def arm_kwargs(cfg: Any) -> dict[str, Any]:
    """Constructor keywords of a simulated arm from a validated ``UrdfArmConfig``
    table (the keys both engines share, the robot model's defaults filled in)."""
    from ffotsmc_cli.config import per_joint
    from ffotsmc_cli.config.robots import known_robot

    n = cfg.n_joints
    ee = cfg.end_effector_link
    robot = known_robot(cfg.model_path)
    if ee is None and robot is not None:
        ee = robot.end_effector_link
    a = cfg.actuator
    return {
        "joint_names": cfg.actuated_joints,
        "locked_joints": cfg.locked_positions,
        "package_path": list(cfg.package_path),
        "end_effector_link": ee,
        "end_effector_offset_m": tuple(cfg.end_effector_offset_m),
        "initial_position": per_joint(cfg.initial_position, n),
        "gravity_m_s2": cfg.gravity_m_s2,
        "substeps": cfg.substeps,
        "rotor_inertia": per_joint(a.rotor_inertia, n),
        "viscous": per_joint(a.viscous, n),
        "coulomb": per_joint(a.coulomb, n),
        "torque_limit": per_joint(a.torque_limit, n),
        "counts_per_rev": per_joint(a.encoder_counts_per_rev, n),
        "delay_samples": per_joint(a.delay_samples, n),
        "expected_joints": n,
    }


def choose_joints(
    joints: Sequence[tuple[str, str]], joint_names: Sequence[str] | None, expected: int | None, urdf: str
) -> list[int]:
    """The actuated joints: their indexes in ``joints``, the engine's joints in URDF
    order as (name, kind), kind "revolute", "fixed" or another word.

    Named joints must exist, be revolute and come in the URDF's order; unnamed,
    every revolute joint is actuated (``expected`` of them). Every movable joint
    the engine has must be actuated: the locked ones are fixed joints by then
    (``robot_model.prepared_urdf``), and one that is neither would swing freely
    under the arm (and the PyBullet plant's armature correction, which spans
    every movable joint, would be wrong). Each refusal is one ConfigError line.
    """
    names = [name for name, _ in joints]
    movable = [i for i, (_, kind) in enumerate(joints) if kind != "fixed"]
    if joint_names is None:
        chosen = [i for i in movable if joints[i][1] == "revolute"]
        if expected is not None and len(chosen) != expected:
            raise ConfigError(
                f"plant.joint_names: the URDF has {len(chosen)} revolute joints "
                f"({', '.join(names[i] for i in chosen)}); name the {expected} to control"
            )
    else:
        by_name = {name: i for i, name in enumerate(names)}
        missing = [nm for nm in joint_names if nm not in by_name]
        if missing:
            raise ConfigError(
                f"plant.joint_names: no joint {missing[0]!r} in {urdf}; it has {', '.join(names)}"
            )
        chosen = [by_name[nm] for nm in joint_names]
    for i in chosen:
        if joints[i][1] != "revolute":
            raise ConfigError(f"plant.joint_names: joint {names[i]!r} is not revolute")
    if chosen != sorted(chosen):
        raise ConfigError("plant.joint_names: list the joints in the URDF's order")
    extra = [names[i] for i in movable if i not in chosen]
    if extra:
        raise ConfigError(
            "plant.joint_names: the model has movable joints that are neither actuated nor locked: "
            f"{', '.join(extra)}"
        )
    return chosen


def build_arm(cls: type[ArmT], cfg: Any, h: float, **engine: Any) -> ArmT:
    """``cls`` built from a validated ``UrdfArmConfig`` table plus the engine's own
    keywords; a bad value is one :class:`ConfigError` line."""
    try:
        arm = cls(cfg.model_path, h, **engine, **arm_kwargs(cfg))
        try:
            arm.set_inertial(cfg.payload_kg, cfg.link_mass_scale)
        except BaseException:
            arm.close()
            raise
        return arm
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"plant: {exc}") from None


class SimulatedArm(Plant):
    """A lock-step URDF arm: the shared drive and sensor model around an engine.

    Subclasses set ``n_joints``, ``joint_names``, ``revolute``, ``h``,
    ``position_min``/``position_max``, ``urdf``, ``end_effector_link``,
    ``ee_offset``, ``substeps``, call :meth:`_init_model` once, and implement
    :meth:`_advance` (module docstring).
    """

    capabilities = frozenset({KINEMATICS, EXTERNAL_TORQUE})

    #: The true arm's deviation from its URDF (``set_inertial``): a point mass at the
    #: end-effector link's centre of mass (kg), and a factor on every link's mass
    #: and inertia. The controller's Mo is not told.
    payload_kg: float = 0.0
    link_mass_scale: float = 1.0
    #: External torque (N m) added on the joints (``set_external_torque``); None: none.
    _ext: NDArray[np.float64] | None = None

    urdf: str
    #: Joints held fixed (name -> rad or m) and the package folders of the model's meshes.
    locked_joints: dict[str, float] = {}  # noqa: RUF012 (replaced per instance)
    package_path: list[str] = []  # noqa: RUF012
    end_effector_link: str
    ee_offset: tuple[float, float, float]
    substeps: int
    position_min: NDArray[np.float64]
    position_max: NDArray[np.float64]

    @classmethod
    def start_position(cls, cfg: Any) -> StartPosition:
        """``plant.initial_position``, known to one count of the joint encoder
        (``plant.actuator.encoder_counts_per_rev``; an encoder without counts, 0, is
        taken as :data:`UNQUANTISED_COUNTS_PER_REV`)."""
        from ffotsmc_cli.config import per_joint

        n = cfg.n_joints
        counts = per_joint(cfg.actuator.encoder_counts_per_rev, n)
        return StartPosition(
            "plant.initial_position",
            [float(v) for v in per_joint(cfg.initial_position, n)],
            [2.0 * math.pi / (c if c > 0 else UNQUANTISED_COUNTS_PER_REV) for c in counts],
        )

    # --- construction -------------------------------------------------------------

    def _init_model(
        self,
        rotor_inertia: ArrayLike,
        viscous: ArrayLike,
        coulomb: ArrayLike,
        torque_limit: ArrayLike,
        counts_per_rev: ArrayLike,
        delay_samples: ArrayLike,
        tau_joint: NDArray[np.float64] | None = None,
    ) -> None:
        """Validate the per-joint parameters and build the drive's and sensors' buffers.

        ``tau_joint``: the engine's own array for the torque on the joints (a view
        into its buffers), if it wants the drive to write there; else one is made.
        """
        n = self.n_joints
        self.rotor_inertia = per_joint_array(rotor_inertia, n, "rotor_inertia")
        self.viscous = per_joint_array(viscous, n, "viscous")
        self.coulomb = per_joint_array(coulomb, n, "coulomb")
        self.torque_limit = per_joint_array(torque_limit, n, "torque_limit")
        self.counts_per_rev = per_joint_array(counts_per_rev, n, "counts_per_rev", np.int64)
        self.delay_samples = per_joint_array(delay_samples, n, "delay_samples", np.int64)
        if np.any(self.rotor_inertia < 0) or np.any(self.viscous < 0) or np.any(self.coulomb < 0):
            raise ValueError("rotor_inertia, viscous and coulomb must be >= 0")
        if (
            np.any(self.torque_limit <= 0)
            or np.any(self.counts_per_rev < 0)
            or np.any(self.delay_samples < 0)
        ):
            raise ValueError("torque_limit must be > 0, counts_per_rev and delay_samples >= 0")
        # Drive.
        self._hi = self.torque_limit.copy()
        self._tau_joint = np.zeros(n) if tau_joint is None else tau_joint
        # Encoder.
        counts = np.where(self.counts_per_rev > 0, self.counts_per_rev.astype(np.float64), IDEAL_COUNTS)
        self._q_scale = counts / (2.0 * math.pi)
        self._q_step = (2.0 * math.pi) / counts
        self._quantise = bool(np.any(self.counts_per_rev > 0))
        self._inv_h = 1.0 / self.h
        # Delay: ring buffers of the encoder reading, its velocity and the true end effector
        # (joint j reads row newest - delay_j, encoder_read), and what measure() hands out.
        d = self.delay_samples
        self._L = int(d.max()) + 1
        self._ee_delay = int(d.max())
        self._Q = np.zeros((self._L, n))
        self._V = np.zeros((self._L, n))
        self._E = np.zeros((self._L, 3))
        # (end_effector() reads its ring row itself: it is asked for on its own too.)
        self._x, self._xdot, self._ee_read = np.zeros(n), np.zeros(n), np.zeros(3)
        #: [newest ring row, samples taken]: an array, so that a compiled loop moves it on.
        self._pos = np.zeros(2, dtype=np.int64)

    def _initial_position(self, initial_position: ArrayLike | None) -> NDArray[np.float64]:
        """q0 (rad, length n), refused with one line when outside the URDF limits."""
        n = self.n_joints
        q0 = (
            np.zeros(n)
            if initial_position is None
            else np.broadcast_to(np.asarray(initial_position, dtype=np.float64), (n,)).copy()
        )
        out = (q0 < self.position_min) | (q0 > self.position_max)
        if out.any():
            j = int(np.argmax(out))
            raise ConfigError(
                f"plant.initial_position: joint {j + 1} ({self.joint_names[j]}) at {q0[j]:.6g} rad is "
                f"outside the URDF limits [{self.position_min[j]:.6g}, {self.position_max[j]:.6g}]"
            )
        return q0

    # --- the shared model -----------------------------------------------------------

    def _actuate(self, tau: NDArray[np.float64]) -> NDArray[np.float64]:
        """The drive: clip ``tau`` to the torque limit into ``_tau_joint``; return the
        torque applied (NaN passes, so a diverging controller is seen as diverged):
        ``tau`` itself when nothing was clipped.

        With an external torque the joint torque is the drive's plus the external
        one, and only the drive's is returned (what the SPO (16) is told was applied)."""
        tc = self._tau_joint
        if self._ext is None:
            # Unclipped, the torque applied is the one commanded: hand back the caller's
            # own array, which tells the controller (``applied``) and the log so at once.
            return tc if drive_clip(tau, self._hi, tc) else tau
        a = self._applied
        drive_clip(tau, self._hi, a)
        np.add(a, self._ext, out=tc)
        return a

    def set_external_torque(self, tau_ext: NDArray[np.float64]) -> None:
        """Add ``tau_ext`` (N m) to the joint torque from the next period on (EXTERNAL_TORQUE)."""
        if self._ext is None:
            self._ext = np.zeros(self.n_joints)
            self._applied = np.zeros(self.n_joints)
        self._ext[:] = tau_ext

    def set_inertial(self, payload_kg: float = 0.0, link_mass_scale: float = 1.0) -> None:
        """Make the true arm differ from its URDF: every link's mass and inertia times
        ``link_mass_scale``, then ``payload_kg`` added as a point mass at the
        end-effector link's centre of mass (a compact tool at the flange; no
        rotational inertia of its own, the same on every engine). Nothing changes
        when both are at their defaults, so an unperturbed arm stays bit-identical."""
        if not (payload_kg >= 0 and link_mass_scale > 0):
            raise ValueError(
                f"payload_kg must be >= 0 and link_mass_scale > 0, got {payload_kg}, {link_mass_scale}"
            )
        if payload_kg == 0.0 and link_mass_scale == 1.0:
            return
        self.payload_kg, self.link_mass_scale = float(payload_kg), float(link_mass_scale)
        self._change_inertial(self.payload_kg, self.link_mass_scale)

    def _change_inertial(self, payload_kg: float, link_mass_scale: float) -> None:
        """The engine's part of :meth:`set_inertial`."""
        raise NotImplementedError(f"{type(self).__name__} cannot change its links' inertia")

    def _reset_sensors(self, q: Sequence[float] | NDArray[np.float64], ee: ArrayLike) -> None:
        """Fill the sensor history with the reading of the state (q, ee), at rest."""
        self._pos[:] = 0
        q0 = self._Q[0]
        encoder_quantise(np.asarray(q, dtype=np.float64), self._q_scale, self._q_step, self._quantise, q0)
        self._Q[:] = q0
        self._V[:] = 0.0
        self._E[:] = ee

    def _sample(self, q: Sequence[float] | NDArray[np.float64], ee: ArrayLike) -> None:
        """The sensors at the end of a period: encoder sample and end effector into the ring."""
        if type(q) is not np.ndarray or type(ee) is not np.ndarray:  # PyBullet's lists
            q, ee = np.asarray(q, dtype=np.float64), np.asarray(ee, dtype=np.float64)
        Q, V, E = self._Q, self._V, self._E
        encoder_sample(q, ee, self._pos, Q, V, E, self._q_scale, self._q_step, self._inv_h, self._quantise)

    @property
    def _k(self) -> int:
        """Samples taken since the reset (periods advanced)."""
        return int(self._pos[1])

    def compiled_part(self) -> CompiledArm | None:
        """The arm's part of a compiled lock-step tick (``run/lockstep.py``): the same
        sensors (:func:`sense`), drive (:func:`drive_clip`) and engine step that
        :meth:`apply` and :meth:`measure` run. None when the drive does more than clip
        (an external torque is on). A subclass that changes :meth:`apply`,
        :meth:`measure` or what they call must change this too, or return None."""
        if self._ext is not None:
            return None
        return CompiledArm(self.sensor_state(), DriveState(self._hi, self._tau_joint), self._advance)

    def sensor_state(self) -> SensorState:
        """The sensors as kernel state (:func:`sense`), views of the arm's own buffers."""
        return SensorState(
            self._pos,
            self._Q,
            self._V,
            self._E,
            self._q_scale,
            self._q_step,
            self._inv_h,
            self._quantise,
            self.delay_samples,
            self._ee_delay,
        )

    @abc.abstractmethod
    def _advance(self, tau_joint: NDArray[np.float64]) -> tuple[Any, Any]:
        """Hold ``tau_joint`` over one period; the true joint positions and end
        effector (m) of the new state."""

    # --- Plant interface -----------------------------------------------------------

    def measure(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Encoder positions and velocities, delayed (arrays valid until the next call)."""
        x, xdot, ee = self._x, self._xdot, self._ee_read
        encoder_read(self._pos, self._Q, self._V, self._E, self.delay_samples, self._ee_delay, x, xdot, ee)
        return x, xdot

    def end_effector(self) -> NDArray[np.float64]:
        """True end-effector position (m) at the instant of the measurement."""
        return self._E[(int(self._pos[0]) - self._ee_delay) % self._L]

    def apply(self, tau: NDArray[np.float64]) -> NDArray[np.float64]:
        """Limit ``tau``, advance one period with it held, sample the sensors; return
        the torque applied (valid until the next call)."""
        applied = self.actuate(tau)
        q, ee = self._advance(self._tau_joint)
        self.sampled(q, ee)
        return applied

    # The two halves of apply() around the engine's period, for a loop that steps
    # the engines of many arms at once (``run/batch.py``): ``actuate``, then the
    # engine holds ``joint_torque`` over one period, then ``sampled`` with the state
    # it reached.

    def actuate(self, tau: NDArray[np.float64]) -> NDArray[np.float64]:
        """The first half of :meth:`apply`: the drive (the torque applied is returned,
        the torque on the joints is in :attr:`joint_torque`)."""
        return self._actuate(tau)

    def sampled(self, q: Sequence[float] | NDArray[np.float64], ee: ArrayLike) -> None:
        """The second half of :meth:`apply`: the sensors at the end of the period, given
        the true joint positions and end effector the engine reached."""
        self._sample(q, ee)

    @property
    def joint_torque(self) -> NDArray[np.float64]:
        """The torque on the joints the engine holds over the next period (N m)."""
        return self._tau_joint

    def joint_limits(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """URDF position limits (rad), each length n (inf where the URDF has none)."""
        return self.position_min.copy(), self.position_max.copy()

    # --- metadata -----------------------------------------------------------------

    def _physics_metadata(self) -> dict[str, Any]:
        """The engine's part of the ``physics`` metadata (engine name, time step, ...)."""
        return {"time_step_s": self.h / self.substeps, "substeps": self.substeps}

    def _actuator_metadata(self) -> dict[str, Any]:
        extra = {}
        if self.payload_kg or self.link_mass_scale != 1.0:
            extra = {"payload_kg": self.payload_kg, "link_mass_scale": self.link_mass_scale}
        return {
            **extra,
            "rotor_inertia": self.rotor_inertia.tolist(),
            "viscous": self.viscous.tolist(),
            "coulomb": self.coulomb.tolist(),
            "torque_limit": self.torque_limit.tolist(),
            "encoder_counts_per_rev": self.counts_per_rev.tolist(),
            "delay_samples": self.delay_samples.tolist(),
        }

    def log_metadata(self) -> dict[str, str]:
        """What a replay tool needs to draw the robot, plus the physics and actuator model."""
        meta = {
            "urdf": self.urdf,
            "urdf_joint_names": json.dumps(self.joint_names),
            "end_effector_link": self.end_effector_link,
            "end_effector_offset_m": json.dumps(list(self.ee_offset)),
            "physics": json.dumps(self._physics_metadata()),
            "actuator": json.dumps(self._actuator_metadata()),
        }
        if self.locked_joints:
            meta["locked_joints"] = json.dumps(self.locked_joints)
        # The URDF the viewers draw (Foxglove's /robot_description, Rerun's replay):
        # locked joints fixed where they are held, meshes as file URIs. Without it
        # the viewers read the file named by "urdf", as before.
        with contextlib.suppress(ValueError):
            meta["robot_description"] = self.robot_description()
        return meta

    def robot_description(self) -> str:
        """A URDF of this arm for the viewers (module docstring of ``robot_model.py``)."""
        from ffotsmc_cli.robot_model import prepared_urdf_text

        return prepared_urdf_text(self.urdf, self.locked_joints, self.package_path, uris=True)
