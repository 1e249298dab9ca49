"""A torque-controlled URDF arm in PyBullet with a per-joint actuator model.

Physics
-------
PyBullet in DIRECT mode (GUI on request), gravity on, fixed base, link inertias
from the URDF file (``URDF_USE_INERTIA_FROM_FILE``), time step h / substeps, one
``stepSimulation`` per sub-step. The default velocity motors of the actuated
joints are disabled (``VELOCITY_CONTROL`` with zero force) and the torque is
commanded with ``TORQUE_CONTROL`` every step (PyBullet clears applied torques
after each step). The URDF's joint damping and PyBullet's default link damping
are switched off: the actuator model below is the only friction.

PyBullet's step is semi-implicit Euler with qdd = M(q)^-1 (tau' - b(q, qd)),
where b = C qd + G is what ``calculateInverseDynamics(q, qd, 0)`` returns
(``tests/test_pybullet.py`` checks that identity).

Actuator model, per joint j (see docs/sim-iiwa.md for the defaults)
--------------------------------------------------------------------
* reflected rotor inertia Ja_j (N^2 J_rotor), viscous friction cv_j and
  Coulomb friction Fc_j. PyBullet has no armature, and adding Ja to a link's
  inertia would be wrong (it would also load every joint upstream and couple
  through the link's rotation, N times more than a real rotor does). The exact
  diagonal-armature model (the one MuJoCo's ``armature`` implements) is

      (M + diag(Ja)) qdd = tau - b - cv qd - f_c,

  so each step the backend computes that acceleration and hands PyBullet the
  torque that produces it, tau' = b + M qdd: PyBullet's own step then yields
  qdd exactly. The viscous term is taken at the end-of-step velocity
  (qd + h qdd), i.e. implicitly, by adding h cv to the diagonal: with the
  small link inertias of a wrist (1e-3 kg m^2) an explicit cv = 0.56 N m s/rad
  would already sit at h cv / M = 1.1, next to the explicit stability limit.
  Coulomb friction is the torque that would stop the joint within this step,
  bounded by Fc (stiction and sliding in one rule, as a constraint solver
  would treat it): f_j = clip(qd_free_j / (h [A^-1]_jj), -Fc_j, Fc_j) with
  qd_free the end-of-step velocity without it and A = M + diag(Ja + h cv).
  That is one Jacobi sweep of the friction problem: exact for one sticking
  joint and for sliding ones, with a small creep when coupled joints stick
  together.
  Cost per physics step: one inverse dynamics call (b) and one (2n x 3n)
  matrix product with [b, tau, qd]; the matrices are rebuilt from M(q) (one
  mass matrix, one n x n inverse) every ``mass_matrix_period`` control
  periods, since M changes little in 20 ms (the docs give the measured effect).
  With Ja = cv = Fc = 0 none of this runs and tau goes to PyBullet directly.
* torque limit, encoder (quantisation, backward-difference velocity) and
  measurement delay: the model both simulated arms share,
  ``plants/arm_model.py`` (:class:`~ffotsmc_cli.plants.arm_model.SimulatedArm`).

The URDF is loaded as ``robot_model.prepared_urdf`` gives it: the locked joints
(``plant.locked_joints`` and every movable joint not actuated) are fixed joints
at their positions, so every movable joint PyBullet sees is actuated, and mesh
names (``package://`` URIs included) are absolute paths.

Forward kinematics of a whole trajectory runs on a second DIRECT client with
the same URDF, so it never disturbs the simulation.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ffotsmc_cli.config.types import ConfigError
from ffotsmc_cli.linalg import inverse, matmul, matvec
from ffotsmc_cli.plants.arm_model import SimulatedArm, build_arm, choose_joints
from ffotsmc_cli.robot_model import ModelError, prepared_urdf_text


def _import_pybullet():  # noqa: ANN202
    """Import pybullet without the "pybullet build time" line it writes to the
    C-level stderr on import (noise before every run's output)."""
    import sys

    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            import pybullet
    finally:
        os.dup2(saved, 2)
        os.close(saved)
    return pybullet


p = _import_pybullet()


@contextlib.contextmanager
def _c_stdout_silenced():  # noqa: ANN202
    """PyBullet's URDF parser prints its errors with C printf on fd 1, before the
    exception that says the same; the user gets our one line instead."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _load(
    client: int, urdf: str, locked: dict[str, float] | None = None, package_path: Sequence[str] = ()
) -> int:
    """Load the URDF as ``robot_model.prepared_urdf`` gives it (locked joints fixed,
    meshes by absolute path, ``package://`` resolved), from a temporary copy."""
    try:
        text = prepared_urdf_text(urdf, locked, package_path)
    except ModelError as exc:
        raise ConfigError(f"plant.urdf: {exc}") from None
    fd, tmp = tempfile.mkstemp(suffix=".urdf", prefix="ffotsmc-")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        with _c_stdout_silenced():
            return p.loadURDF(
                tmp, useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client
            )
    except p.error as exc:
        raise ConfigError(f"plant.urdf: PyBullet cannot load {urdf}: {exc}") from None
    finally:
        os.unlink(tmp)


def _scale_links(client: int, body: int, ee: int, payload_kg: float, scale: float) -> None:
    """Every moving link's mass and inertia times ``scale``; ``payload_kg`` added to
    link ``ee`` at its centre of mass (PyBullet's link frame is the inertial frame)."""
    for j in range(p.getNumJoints(body, physicsClientId=client)):
        info = p.getDynamicsInfo(body, j, physicsClientId=client)
        mass, inertia = info[0], info[2]
        p.changeDynamics(
            body,
            j,
            mass=mass * scale + (payload_kg if j == ee else 0.0),
            localInertiaDiagonal=[v * scale for v in inertia],
            physicsClientId=client,
        )


class PyBulletArm(SimulatedArm):
    """A URDF arm as a lock-step :class:`~ffotsmc_cli.plants.base.Plant` (see module docstring)."""

    def __init__(
        self,
        urdf: str,
        h: float,
        *,
        joint_names: list[str] | None = None,
        locked_joints: dict[str, float] | None = None,
        package_path: Sequence[str] = (),
        end_effector_link: str | None = None,
        end_effector_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
        initial_position: NDArray[np.float64] | list[float] | None = None,
        gravity_m_s2: float = 9.81,
        substeps: int = 1,
        gui: bool = False,
        rotor_inertia: NDArray[np.float64] | list[float] | float = 0.0,
        viscous: NDArray[np.float64] | list[float] | float = 0.0,
        coulomb: NDArray[np.float64] | list[float] | float = 0.0,
        torque_limit: NDArray[np.float64] | list[float] | float = math.inf,
        counts_per_rev: NDArray[np.int64] | list[int] | int = 0,
        delay_samples: NDArray[np.int64] | list[int] | int = 0,
        mass_matrix_period: int = 1,
        expected_joints: int | None = None,
    ) -> None:
        if not h > 0:
            raise ValueError(f"sample time h must be > 0, got {h}")
        self.h = float(h)
        self.urdf = str(Path(urdf).resolve())
        self.locked_joints = {k: float(v) for k, v in (locked_joints or {}).items()}
        self.package_path = [str(d) for d in package_path]
        self.substeps = int(substeps)
        #: The second difference of the position over a period sees this share of
        #: the torque held in the latest period (the rest: the one before). For
        #: semi-implicit Euler with n sub-steps it is (n + 1) / (2 n); 1/2 for exact
        #: integration. Identification pairs torque and motion with it.
        self.torque_weight = (self.substeps + 1) / (2.0 * self.substeps)
        self.gui = bool(gui)
        self._closed = True
        self._fk_client: int | None = None
        if gui and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
            raise ConfigError("plant.gui: no display (DISPLAY is not set); run without --gui")
        self._c = p.connect(p.GUI if gui else p.DIRECT)
        if self._c < 0:
            raise ConfigError("plant.gui: cannot open the PyBullet GUI" if gui else "cannot start PyBullet")
        self._closed = False
        try:
            self._setup(joint_names, end_effector_link, expected_joints)
            n = self.n_joints
            self.ee_offset = tuple(float(v) for v in end_effector_offset_m)
            self._has_offset = any(v != 0.0 for v in self.ee_offset)
            c = self._c
            p.setGravity(0.0, 0.0, -float(gravity_m_s2), physicsClientId=c)
            p.setTimeStep(self.h / self.substeps, physicsClientId=c)
            self._init_actuator(
                n,
                rotor_inertia,
                viscous,
                coulomb,
                torque_limit,
                counts_per_rev,
                delay_samples,
                mass_matrix_period,
            )
            self.reset(self._initial_position(initial_position))
        except BaseException:
            self.close()
            raise

    # --- construction -------------------------------------------------------------

    def _setup(self, joint_names: list[str] | None, ee_link: str | None, expected: int | None) -> None:
        c = self._c
        body = _load(c, self.urdf, self.locked_joints, self.package_path)
        self._body = body
        infos = [
            p.getJointInfo(body, j, physicsClientId=c) for j in range(p.getNumJoints(body, physicsClientId=c))
        ]
        kinds = {p.JOINT_REVOLUTE: "revolute", p.JOINT_FIXED: "fixed"}
        chosen = [
            infos[i]
            for i in choose_joints(
                [(info[1].decode(), kinds.get(info[2], "other")) for info in infos],
                joint_names,
                expected,
                self.urdf,
            )
        ]
        idx = [info[0] for info in chosen]
        self._idx = idx
        self.n_joints = len(idx)
        self.joint_names = [info[1].decode() for info in chosen]
        self.revolute = [True] * self.n_joints
        self.position_min = np.array([info[8] for info in chosen], dtype=np.float64)
        self.position_max = np.array([info[9] for info in chosen], dtype=np.float64)
        # A URDF without limits reports lower > upper (continuous joint): no limit.
        nolim = self.position_min >= self.position_max
        self.position_min[nolim], self.position_max[nolim] = -np.inf, np.inf
        links = {info[12].decode(): info[0] for info in infos}
        if ee_link is None:
            ee_link = chosen[-1][12].decode()
        if ee_link not in links:
            raise ConfigError(
                f"plant.end_effector_link: no link {ee_link!r} in {self.urdf}; it has {', '.join(links)}"
            )
        self.end_effector_link = ee_link
        self._ee = links[ee_link]
        for j in range(-1, len(infos)):
            p.changeDynamics(body, j, linearDamping=0.0, angularDamping=0.0, physicsClientId=c)
        for j in idx:
            p.changeDynamics(body, j, jointDamping=0.0, physicsClientId=c)
        # Disable the default velocity motors, which would otherwise brake the joints.
        p.setJointMotorControlArray(body, idx, p.VELOCITY_CONTROL, forces=[0.0] * len(idx), physicsClientId=c)

    def _init_actuator(
        self,
        n,
        rotor_inertia,
        viscous,
        coulomb,
        torque_limit,
        counts_per_rev,
        delay_samples,
        mass_matrix_period,
    ) -> None:  # noqa: ANN001
        # z = [b | tau_c | qd]: one matrix product of it gives the plant torque; the
        # drive of the shared model writes the limited torque tau_c into it.
        self._z = np.zeros(3 * n)
        self._init_model(
            rotor_inertia, viscous, coulomb, torque_limit, counts_per_rev, delay_samples, self._z[n : 2 * n]
        )
        if mass_matrix_period < 1:
            raise ValueError(f"mass_matrix_period must be >= 1, got {mass_matrix_period}")
        self.mass_matrix_period = int(mass_matrix_period)
        self._refresh_every = self.mass_matrix_period * int(self.substeps)
        self._neg_coulomb = -self.coulomb
        self._modelled = bool(
            np.any(self.rotor_inertia > 0) or np.any(self.viscous > 0) or np.any(self.coulomb > 0)
        )
        self._has_coulomb = bool(np.any(self.coulomb > 0))
        dt = self.h / self.substeps
        self._dt = dt
        # A = M + diag(Ja + dt cv): armature plus the implicit part of viscous friction.
        self._diag = np.diag(self.rotor_inertia + dt * self.viscous)
        self._zeros = [0.0] * n
        self._eye = np.eye(n)
        self._W = np.zeros((2 * n if self._has_coulomb else n, 3 * n))
        # Work arrays of the fixed-order kernels (ffotsmc_cli/linalg.py).
        self._P = np.zeros((n, n))
        self._Ainv = np.zeros((n, n))
        self._y = np.zeros(self._W.shape[0])
        self._pf = np.zeros(n)

    # --- state ------------------------------------------------------------------

    def reset(self, q0: NDArray[np.float64], qd0: NDArray[np.float64] | None = None) -> None:
        """Put the arm at ``q0`` (rad), moving at ``qd0`` (rad/s, default at rest),
        and fill the sensor history with that reading (zero measured velocity)."""
        c, body = self._c, self._body
        qd0 = np.zeros(self.n_joints) if qd0 is None else qd0
        for j, qj, vj in zip(self._idx, q0, qd0, strict=True):
            p.resetJointState(body, j, float(qj), float(vj), physicsClientId=c)
        self._read_true()
        self._reset_sensors(self._q_list, self._true_ee())
        self._factor_age = self._refresh_every  # refresh on the first step
        self._wall0 = time.perf_counter()

    def _read_true(self) -> None:
        st = p.getJointStates(self._body, self._idx, physicsClientId=self._c)
        self._q_list = [s[0] for s in st]
        self._v_list = [s[1] for s in st]

    def _true_ee(self) -> tuple[float, float, float]:
        st = p.getLinkState(self._body, self._ee, computeForwardKinematics=1, physicsClientId=self._c)
        if self._has_offset:
            return p.multiplyTransforms(st[4], st[5], self.ee_offset, (0.0, 0.0, 0.0, 1.0))[0]
        return st[4]

    @classmethod
    def from_config(cls, cfg: Any, h: float) -> PyBulletArm:
        return from_config(cfg, h)

    # --- the engine's period -------------------------------------------------------

    def _advance(self, tc: NDArray[np.float64]) -> tuple[list[float], tuple[float, float, float]]:
        """Hold the limited torque ``tc`` (a view into z) over the period's sub-steps."""
        c, body, idx = self._c, self._body, self._idx
        step, set_torque, states, TORQUE = (
            p.stepSimulation,
            p.setJointMotorControlArray,
            p.getJointStates,
            p.TORQUE_CONTROL,
        )
        for _ in range(self.substeps):
            forces = self._plant_torque() if self._modelled else tc.tolist()
            set_torque(body, idx, TORQUE, forces=forces, physicsClientId=c)
            step(physicsClientId=c)
            st = states(body, idx, physicsClientId=c)
            self._q_list = [s[0] for s in st]
            self._v_list = [s[1] for s in st]
        if self.gui:
            # Lock-step at wall-clock pace so a person can watch.
            lag = (self._k + 1) * self.h - (time.perf_counter() - self._wall0)
            if lag > 0:
                time.sleep(lag)
        return self._q_list, self._true_ee()

    def _change_inertial(self, payload_kg: float, link_mass_scale: float) -> None:
        """``set_inertial`` on the simulated body (and on the kinematics client, whose
        ``mass_matrix`` must describe the same arm)."""
        clients = [(self._c, self._body)]
        if self._fk_client is not None:
            clients.append((self._fk_client, self._fk_body))
        for c, body in clients:
            _scale_links(c, body, self._ee, payload_kg, link_mass_scale)
        self._factor_age = self._refresh_every  # the armature model's matrices: rebuild next step

    def _refresh(self) -> None:
        """Rebuild the matrices of the actuator model from M(q) (module docstring).

        With A = M + diag(Ja + dt cv), P = M A^-1 and z = [b, tau_c, qd]:
        tau' = b + P (tau_c - b - cv qd - f) = [I - P, P, -P diag(cv)] z - P f,
        and the end-of-step velocity without Coulomb friction is
        qd_free = [-dt A^-1, dt A^-1, I - dt A^-1 diag(cv)] z.
        """
        n, dt, cv = self.n_joints, self._dt, self.viscous
        M = np.array(
            p.calculateMassMatrix(self._body, self._q_list, physicsClientId=self._c), dtype=np.float64
        )
        # The inverse and the product in a fixed order of operations, not by LAPACK/BLAS,
        # whose last bits depend on the CPU's kernel (ffotsmc_cli/linalg.py).
        Ainv, P = self._Ainv, self._P
        if not inverse(M + self._diag, Ainv):
            raise FloatingPointError(f"singular mass matrix at q = {self._q_list}")
        matmul(M, Ainv, P)
        W = self._W
        np.subtract(self._eye, P, out=W[:n, :n])
        W[:n, n : 2 * n] = P
        np.multiply(P, -cv, out=W[:n, 2 * n :])
        if self._has_coulomb:
            dA = Ainv  # (overwritten: the next refresh inverts into it again)
            dA *= dt
            np.negative(dA, out=W[n:, :n])
            W[n:, n : 2 * n] = dA
            np.multiply(dA, -cv, out=W[n:, 2 * n :])
            W[n:, 2 * n :] += self._eye
            # Rows n.. give the stopping torque qd_free / (dt [A^-1]_jj) directly.
            W[n:] /= np.diagonal(dA)[:, None]
        self._factor_age = 0

    def _plant_torque(self) -> list[float]:
        """tau' = b + M qdd with (M + Ja + dt cv) qdd = tau_c - b - cv qd - f_c."""
        if self._factor_age >= self._refresh_every:
            self._refresh()
        self._factor_age += 1
        n, z, q, v = self.n_joints, self._z, self._q_list, self._v_list
        z[:n] = p.calculateInverseDynamics(self._body, q, v, self._zeros, physicsClientId=self._c)
        z[2 * n :] = v
        y = self._y
        matvec(self._W, z, y)
        if not self._has_coulomb:
            return y.tolist()
        f = y[n:]  # the torque that would stop each joint in this step ...
        np.minimum(f, self.coulomb, out=f)  # ... bounded by Coulomb friction
        np.maximum(f, self._neg_coulomb, out=f)
        pf = self._pf
        matvec(self._P, f, pf)
        return (y[:n] - pf).tolist()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            with contextlib.suppress(p.error):
                p.disconnect(physicsClientId=self._c)
        if self._fk_client is not None:
            with contextlib.suppress(p.error):
                p.disconnect(physicsClientId=self._fk_client)
            self._fk_client = None

    # --- extras -------------------------------------------------------------------

    def forward_kinematics(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """End-effector positions (N, 3) in m, base frame, for joint positions (N, n).

        Runs on a separate DIRECT client, so the simulation is not disturbed.
        """
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        if q.shape[1] != self.n_joints:
            raise ValueError(
                f"forward_kinematics: expected (N, {self.n_joints}) joint positions, got {q.shape}"
            )
        if self._fk_client is None:
            self._fk_client = p.connect(p.DIRECT)
            self._fk_body = _load(self._fk_client, self.urdf, self.locked_joints, self.package_path)
            if self.payload_kg or self.link_mass_scale != 1.0:
                _scale_links(self._fk_client, self._fk_body, self._ee, self.payload_kg, self.link_mass_scale)
        c, body, idx, ee = self._fk_client, self._fk_body, self._idx, self._ee
        out = np.empty((q.shape[0], 3))
        off, has_off = self.ee_offset, self._has_offset
        for k, row in enumerate(q.tolist()):
            p.resetJointStatesMultiDof(body, idx, [[v] for v in row], physicsClientId=c)
            st = p.getLinkState(body, ee, computeForwardKinematics=1, physicsClientId=c)
            out[k] = p.multiplyTransforms(st[4], st[5], off, (0.0, 0.0, 0.0, 1.0))[0] if has_off else st[4]
        return out

    def true_state(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The simulator's exact joint positions and velocities now (for tests)."""
        return np.array(self._q_list), np.array(self._v_list)

    def mass_matrix(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """M(q) of the rigid links plus diag(rotor_inertia): the arm's true inertia."""
        c = self._fk_client
        if c is None:
            self.forward_kinematics(np.zeros((1, self.n_joints)))
            c = self._fk_client
        M = np.array(p.calculateMassMatrix(self._fk_body, [float(v) for v in q], physicsClientId=c))
        return M + np.diag(self.rotor_inertia)

    def _physics_metadata(self) -> dict[str, Any]:
        return {"engine": "pybullet", **super()._physics_metadata()}

    def _actuator_metadata(self) -> dict[str, Any]:
        return {**super()._actuator_metadata(), "mass_matrix_period": self.mass_matrix_period}


def from_config(plant_cfg: Any, h: float) -> PyBulletArm:
    """The plant of a validated ``[plant] type = "pybullet"`` section."""
    cfg = plant_cfg
    return build_arm(PyBulletArm, cfg, h, gui=cfg.gui, mass_matrix_period=cfg.mass_matrix_period)
