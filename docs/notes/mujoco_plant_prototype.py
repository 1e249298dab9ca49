"""Prototype MuJoCo plant (research for the MuJoCo issue; not part of the package, not tested by CI).

See docs/notes/mujoco-engine.md. To become ffotsmc_cli/plants/mujoco.py: subclass plants.base.Plant,
share the sensor model with plants/pybullet.py, add a config model and register "mujoco".
"""
"""A torque-controlled URDF arm in MuJoCo with the PyBullet plant's actuator model.

Prototype of a second physics backend next to ``ffotsmc_cli/plants/pybullet.py``
(``PyBulletArm``): same constructor keywords, same sensor (quantised, delayed
encoder with backward-difference velocity), same end-effector convention, same
torque limit. What differs is only where the actuator model lives:

* reflected rotor inertia Ja -> ``dof_armature`` (MuJoCo adds it to the diagonal
  of M in ``mj_crb``: exactly the (M + diag(Ja)) qdd = ... model the PyBullet plant
  emulates through the mass matrix);
* viscous friction cv -> ``dof_damping``. With the Euler or implicitfast
  integrator MuJoCo takes it at the end-of-step velocity, (M + h diag(cv)) qdd =
  ..., as the PyBullet plant does;
* Coulomb friction Fc -> ``dof_frictionloss``, a constraint solved by MuJoCo's
  Newton solver with |f_j| <= Fc_j. MuJoCo's default solver parameters make it
  soft (a stuck joint creeps, its velocity decaying with a ~10 ms time constant,
  and only 90 % of the stopping force is produced). ``friction="hard"`` (default)
  sets solref = (2 dt, 1), solimp = (0.9999, 0.9999, ...) on those rows, which
  asks the solver to stop a stuck joint within one physics step, bounded by Fc:
  the PyBullet plant's rule, but solved for all joints together instead of by
  one Jacobi sweep. ``friction="mujoco"`` keeps MuJoCo's defaults.

Physics step dt = h / substeps; the torque is held over the ``substeps`` steps of
a period (``qfrc_applied``, which MuJoCo does not clear between steps). Contacts
are disabled: the PyBullet plant loads the URDF without self-collision and has
no other body, so it never has a contact either. URDF joint limits stay active
(MuJoCo soft limits, PyBullet's hard ones; neither acts inside the range).

The step is split as ``mj_step2`` (uses the torque) ... ``mj_step1`` (kinematics
of the new state), so the end effector of the new state costs nothing extra.
Forward kinematics and the mass matrix run on a second ``MjData``.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from xml.sax.saxutils import quoteattr

import mujoco
import numpy as np
from numpy.typing import NDArray

#: Stand-in resolution for "no quantisation" (counts_per_rev = 0), as in the PyBullet plant.
_IDEAL_COUNTS = float(2**50)

_INTEGRATORS = {
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
    "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
    "rk4": mujoco.mjtIntegrator.mjINT_RK4,
}


class PlantError(ValueError):
    """A configuration problem (one-line message); ConfigError in the repo."""


def urdf_to_mjcf_text(urdf: str | Path) -> str:
    """The URDF's text with a ``<mujoco><compiler .../></mujoco>`` block that makes
    MuJoCo resolve mesh paths relative to the URDF's folder (strippath="false" and
    an absolute meshdir, so the result loads from a string and from any cwd), keep
    every URDF link as a body (fusestatic="false", so any link can be the end
    effector) and skip the visual meshes (discardvisual="true": this is a plant, not
    a viewer; the collision meshes are loaded, contacts are disabled later)."""
    path = Path(urdf).resolve()
    text = path.read_text(encoding="utf-8")
    if re.search(r"<mujoco[\s>]", text):
        raise PlantError(f"{path}: the URDF already has a <mujoco> block; merge it by hand")
    block = (
        "<mujoco><compiler strippath=\"false\" meshdir="
        + quoteattr(str(path.parent))
        + " fusestatic=\"false\" discardvisual=\"true\"/></mujoco>"
    )
    out, n = re.subn(r"(<robot\b[^>]*>)", lambda mo: mo.group(1) + block, text, count=1)
    if n != 1:
        raise PlantError(f"{path}: no <robot> element")
    return out


def load_model(urdf: str | Path) -> mujoco.MjModel:
    try:
        return mujoco.MjModel.from_xml_string(urdf_to_mjcf_text(urdf))
    except ValueError as exc:  # mujoco raises ValueError with the compiler's message
        raise PlantError(f"plant.urdf: MuJoCo cannot load {urdf}: {exc}") from None


class MujocoArm:
    """A URDF arm as a ``ffotsmc_cli.plants.base.Backend`` (see module docstring).

    Keywords and their meaning are those of ``PyBulletArm``; ``mass_matrix_period``
    and ``gui`` have no counterpart (MuJoCo uses M(q) of every step). Extra:
    ``integrator`` ("implicitfast", "euler", "implicit", "rk4") and ``friction``.
    The class attributes are those of the repo's ``plants.base.Plant`` (working tree).
    """

    clock = "lockstep"
    capabilities = frozenset({"kinematics"})
    config_model = None

    def __init__(
        self,
        urdf: str,
        h: float,
        *,
        joint_names: list[str] | None = None,
        end_effector_link: str | None = None,
        end_effector_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
        initial_position: NDArray[np.float64] | list[float] | None = None,
        gravity_m_s2: float = 9.81,
        substeps: int = 1,
        rotor_inertia: NDArray[np.float64] | list[float] | float = 0.0,
        viscous: NDArray[np.float64] | list[float] | float = 0.0,
        coulomb: NDArray[np.float64] | list[float] | float = 0.0,
        torque_limit: NDArray[np.float64] | list[float] | float = math.inf,
        counts_per_rev: NDArray[np.int64] | list[int] | int = 0,
        delay_samples: NDArray[np.int64] | list[int] | int = 0,
        expected_joints: int | None = None,
        integrator: str = "implicitfast",
        friction: str = "hard",
    ) -> None:
        if not h > 0:
            raise ValueError(f"sample time h must be > 0, got {h}")
        if int(substeps) < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        if integrator not in _INTEGRATORS:
            raise ValueError(f"integrator must be one of {', '.join(_INTEGRATORS)}, got {integrator!r}")
        if friction not in ("hard", "mujoco"):
            raise ValueError(f"friction must be 'hard' or 'mujoco', got {friction!r}")
        self.h = float(h)
        self.urdf = str(Path(urdf).resolve())
        self.substeps = int(substeps)
        self.integrator = integrator
        self.friction = friction
        self._split = integrator != "rk4"  # mj_step1/2 do not support RK4
        #: Share of the latest period's torque in the second difference of the
        #: position (see PyBulletArm.torque_weight): (n + 1) / (2 n) for the
        #: semi-implicit schemes, 1/2 for RK4 (exact for a held torque).
        self.torque_weight = 0.5 if integrator == "rk4" else (self.substeps + 1) / (2.0 * self.substeps)
        self._closed = False
        m = self.model = load_model(self.urdf)
        self._setup(joint_names, end_effector_link, expected_joints)
        n = self.n_joints
        self.ee_offset = tuple(float(v) for v in end_effector_offset_m)
        if len(self.ee_offset) != 3:
            raise ValueError("end_effector_offset_m: expected 3 values")
        self._init_actuator(n, rotor_inertia, viscous, coulomb, torque_limit, counts_per_rev, delay_samples)

        dt = self.h / self.substeps
        opt = m.opt
        opt.timestep = dt
        opt.gravity[:] = (0.0, 0.0, -float(gravity_m_s2))
        opt.integrator = _INTEGRATORS[integrator]
        # No contacts (as the PyBullet plant: no self-collision, no other body) and no
        # auto-reset: MuJoCo would otherwise put a diverging arm back at qpos0 (all
        # zeros) and go on, hiding the divergence the loop checks for (non-finite x).
        opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT) | int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
        dofs = self._dofs
        m.dof_armature[:] = 0.0  # only the actuator model below (the URDF has none anyway)
        m.dof_damping[:] = 0.0  # the URDF's <dynamics damping>, as PyBullet's jointDamping = 0
        m.dof_frictionloss[:] = 0.0
        m.dof_armature[dofs] = self.rotor_inertia
        m.dof_damping[dofs] = self.viscous
        m.dof_frictionloss[dofs] = self.coulomb
        if friction == "hard":
            m.dof_solref[dofs] = (2.0 * dt, 1.0)
            m.dof_solimp[dofs] = (0.9999, 0.9999, 0.001, 0.5, 2.0)
        self.data = mujoco.MjData(m)
        mujoco.mj_setConst(m, self.data)  # invweight0 etc. with the armature

        q0 = (
            np.zeros(n)
            if initial_position is None
            else np.broadcast_to(np.asarray(initial_position, dtype=np.float64), (n,)).copy()
        )
        out = (q0 < self.position_min) | (q0 > self.position_max)
        if out.any():
            j = int(np.argmax(out))
            raise PlantError(
                f"plant.initial_position: joint {j + 1} ({self.joint_names[j]}) at {q0[j]:.6g} rad is "
                f"outside the URDF limits [{self.position_min[j]:.6g}, {self.position_max[j]:.6g}]"
            )
        self._fk: mujoco.MjData | None = None
        self._bind_views()
        self.reset(q0)

    # --- construction -------------------------------------------------------------

    def _setup(self, joint_names: list[str] | None, ee_link: str | None, expected: int | None) -> None:
        m = self.model
        J = mujoco.mjtJoint
        names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(m.njnt)]
        by_name = {nm: j for j, nm in enumerate(names)}
        if joint_names is None:
            chosen = [j for j in range(m.njnt) if m.jnt_type[j] == J.mjJNT_HINGE]
            if expected is not None and len(chosen) != expected:
                raise PlantError(
                    f"plant.joint_names: the URDF has {len(chosen)} revolute joints "
                    f"({', '.join(names[j] for j in chosen)}); name the {expected} to control"
                )
        else:
            missing = [nm for nm in joint_names if nm not in by_name]
            if missing:
                raise PlantError(
                    f"plant.joint_names: no joint {missing[0]!r} in {self.urdf}; it has {', '.join(names)}"
                )
            chosen = [by_name[nm] for nm in joint_names]
        for j in chosen:
            if m.jnt_type[j] != J.mjJNT_HINGE:
                raise PlantError(f"plant.joint_names: joint {names[j]!r} is not revolute")
        if chosen != sorted(chosen):
            raise PlantError("plant.joint_names: list the joints in the URDF's order")
        extra = [names[j] for j in range(m.njnt) if j not in chosen]
        if extra:
            # MuJoCo would simulate them unactuated; refused for parity with PyBulletArm.
            raise PlantError(
                f"plant.joint_names: the URDF has movable joints that are not actuated: {', '.join(extra)}"
            )
        self.n_joints = len(chosen)
        self.joint_names = [names[j] for j in chosen]
        self.revolute = [True] * self.n_joints
        self._qadr = np.array([m.jnt_qposadr[j] for j in chosen], dtype=np.intp)
        self._dofs = np.array([m.jnt_dofadr[j] for j in chosen], dtype=np.intp)
        lim = np.array([m.jnt_limited[j] for j in chosen], dtype=bool)
        rng = np.array([m.jnt_range[j] for j in chosen], dtype=np.float64).reshape(-1, 2)
        self.position_min = np.where(lim, rng[:, 0], -np.inf)
        self.position_max = np.where(lim, rng[:, 1], np.inf)
        bodies = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in range(m.nbody)]
        if ee_link is None:
            ee_link = bodies[m.jnt_bodyid[chosen[-1]]]
        if ee_link not in bodies or ee_link == "world":
            raise PlantError(
                f"plant.end_effector_link: no link {ee_link!r} in {self.urdf}; it has {', '.join(bodies[1:])}"
            )
        self.end_effector_link = ee_link
        self._ee = bodies.index(ee_link)

    def _init_actuator(self, n, rotor_inertia, viscous, coulomb, torque_limit, counts_per_rev, delay_samples):  # noqa: ANN001
        def vec(v, name, dtype=np.float64):  # noqa: ANN001, ANN202
            a = np.asarray(v, dtype=dtype)
            a = np.broadcast_to(a, (n,)).copy() if a.ndim == 0 or a.size == 1 else a.copy()
            if a.shape != (n,):
                raise ValueError(f"{name}: expected {n} values, got {a.size}")
            return a

        self.rotor_inertia = vec(rotor_inertia, "rotor_inertia")
        self.viscous = vec(viscous, "viscous")
        self.coulomb = vec(coulomb, "coulomb")
        self.torque_limit = vec(torque_limit, "torque_limit")
        self.counts_per_rev = vec(counts_per_rev, "counts_per_rev", np.int64)
        self.delay_samples = vec(delay_samples, "delay_samples", np.int64)
        if np.any(self.rotor_inertia < 0) or np.any(self.viscous < 0) or np.any(self.coulomb < 0):
            raise ValueError("rotor_inertia, viscous and coulomb must be >= 0")
        if np.any(self.torque_limit <= 0) or np.any(self.counts_per_rev < 0) or np.any(self.delay_samples < 0):
            raise ValueError("torque_limit must be > 0, counts_per_rev and delay_samples >= 0")
        self._hi = self.torque_limit.copy()
        self._lo = -self.torque_limit
        counts = np.where(self.counts_per_rev > 0, self.counts_per_rev.astype(np.float64), _IDEAL_COUNTS)
        self._q_scale = counts / (2.0 * math.pi)
        self._q_step = (2.0 * math.pi) / counts
        self._quantise = bool(np.any(self.counts_per_rev > 0))
        self._inv_h = 1.0 / self.h
        d = self.delay_samples
        self._L = int(d.max()) + 1
        self._uniform_delay = bool(np.all(d == d[0]))
        self._ee_delay = int(d.max())
        self._Q = np.zeros((self._L, n))
        self._V = np.zeros((self._L, n))
        self._E = np.zeros((self._L, 3))
        self._cols = np.arange(n)
        self._rows = (np.arange(self._L)[:, None] - d[None, :]) % self._L
        # Row views, made once (indexing a 2-D array builds a new view each time).
        self._Qrows, self._Vrows, self._Erows = list(self._Q), list(self._V), list(self._E)
        self._tau = np.zeros(n)

    def _bind_views(self) -> None:
        """numpy views into MjData, made once (each attribute access builds a new one)."""
        d, n = self.data, self.n_joints
        q0, v0 = int(self._qadr[0]), int(self._dofs[0])
        contiguous = bool(
            np.array_equal(self._qadr, np.arange(q0, q0 + n)) and np.array_equal(self._dofs, np.arange(v0, v0 + n))
        )
        if not contiguous:  # never for a serial arm; kept general, at the cost of a copy
            raise NotImplementedError("non-contiguous actuated joints")
        self._qpos = d.qpos[q0 : q0 + n]
        self._qvel = d.qvel[v0 : v0 + n]
        self._qfrc = d.qfrc_applied[v0 : v0 + n]
        self._ee_pos = d.xpos[self._ee]
        self._ee_rot = d.xmat[self._ee].reshape(3, 3)
        self._off = np.array(self.ee_offset)
        self._has_offset = bool(np.any(self._off != 0.0))
        self._e = np.empty(3)

    # --- state ------------------------------------------------------------------

    def reset(self, q0: NDArray[np.float64], qd0: NDArray[np.float64] | None = None) -> None:
        """Put the arm at ``q0`` (rad), moving at ``qd0`` (rad/s, default at rest),
        and fill the sensor history with that reading (zero measured velocity)."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self._qpos[:] = q0
        self._qvel[:] = 0.0 if qd0 is None else qd0
        self._qfrc[:] = 0.0
        if self._split:
            mujoco.mj_step1(m, d)  # position/velocity stage of the current state
        else:
            mujoco.mj_kinematics(m, d)
        self._k = 0
        self._w = 0
        self._quantised_position(self._Q[0])
        self._Q[:] = self._Q[0]
        self._V[:] = 0.0
        self._E[:] = self._true_ee()

    def _quantised_position(self, out: NDArray[np.float64]) -> None:
        out[:] = self._qpos
        if self._quantise:
            out *= self._q_scale
            np.rint(out, out=out)
            out *= self._q_step

    def _true_ee(self) -> NDArray[np.float64]:
        if self._has_offset:
            np.matmul(self._ee_rot, self._off, out=self._e)
            self._e += self._ee_pos
            return self._e
        return self._ee_pos

    # --- Backend protocol -----------------------------------------------------------

    def measure(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Encoder positions and velocities, delayed (arrays valid until ``apply``)."""
        w = self._w
        if self._uniform_delay:
            r = self._rows[w, 0]
            return self._Q[r], self._V[r]
        rows = self._rows[w]
        return self._Q[rows, self._cols], self._V[rows, self._cols]

    def end_effector(self) -> NDArray[np.float64]:
        """True end-effector position (m) at the instant of the measurement."""
        return self._E[(self._w - self._ee_delay) % self._L]

    def apply(self, tau: NDArray[np.float64]) -> NDArray[np.float64]:
        """Clip ``tau`` to the torque limit, hold it over one period (``substeps``
        MuJoCo steps) and take the encoder sample at its end. Returns the torque
        actually applied (the clipped one; valid until the next ``apply``)."""
        m, d, tc = self.model, self.data, self._tau
        np.minimum(tau, self._hi, out=tc)
        np.maximum(tc, self._lo, out=tc)  # actuator torque limit (NaN passes, as in PyBulletArm)
        self._qfrc[:] = tc  # qfrc_applied persists over the sub-steps
        if self._split:
            step1, step2 = mujoco.mj_step1, mujoco.mj_step2
            step2(m, d)
            for _ in range(self.substeps - 1):
                step1(m, d)
                step2(m, d)
            step1(m, d)  # kinematics (and velocity stage) of the new state
        else:
            step = mujoco.mj_step
            for _ in range(self.substeps):
                step(m, d)
            mujoco.mj_kinematics(m, d)
        self._k += 1
        w = self._w = (self._w + 1) % self._L
        q, v = self._Qrows[w], self._Vrows[w]
        if self._quantise:
            np.multiply(self._qpos, self._q_scale, out=q)
            np.rint(q, out=q)
            q *= self._q_step
        else:
            q[:] = self._qpos
        np.subtract(q, self._Qrows[w - 1], out=v)
        v *= self._inv_h
        self._Erows[w][:] = self._true_ee()
        return tc

    @classmethod
    def from_config(cls, cfg, h: float) -> MujocoArm:  # noqa: ANN001
        """As ``PyBulletArm.from_config``: the same ``[plant]`` table (type = "pybullet" keys)."""
        return from_config(cfg, h)

    def connect(self) -> None:
        """Nothing to open (the model is built in the constructor)."""

    def __enter__(self) -> MujocoArm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Release the model and data (idempotent)."""
        if not self._closed:
            self._closed = True
            self._fk = None
            self.data = None  # type: ignore[assignment]

    # --- extras -------------------------------------------------------------------

    def _fk_data(self) -> mujoco.MjData:
        if self._fk is None:
            self._fk = mujoco.MjData(self.model)
        return self._fk

    def forward_kinematics(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """End-effector positions (N, 3) in m, base frame, for joint positions (N, n).

        Runs on a second MjData, so the simulation is not disturbed.
        """
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        if q.shape[1] != self.n_joints:
            raise ValueError(f"forward_kinematics: expected (N, {self.n_joints}) joint positions, got {q.shape}")
        m, d = self.model, self._fk_data()
        q0, n = int(self._qadr[0]), self.n_joints
        qpos = d.qpos[q0 : q0 + n]
        pos, rot = d.xpos[self._ee], d.xmat[self._ee].reshape(3, 3)
        out = np.empty((q.shape[0], 3))
        kin, off, has_off = mujoco.mj_kinematics, self._off, self._has_offset
        for k in range(q.shape[0]):
            qpos[:] = q[k]
            kin(m, d)
            out[k] = pos + rot @ off if has_off else pos
        return out

    def mass_matrix(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """M(q) of the links plus diag(rotor_inertia) (MuJoCo's qM includes the armature)."""
        m, d = self.model, self._fk_data()
        q0, n = int(self._qadr[0]), self.n_joints
        d.qpos[q0 : q0 + n] = q
        # The whole position stage: mj_crb alone does not fill what mj_fullM reads in
        # every release (3.3.7 returned zeros).
        mujoco.mj_fwdPosition(m, d)
        M = np.zeros((m.nv, m.nv))
        try:
            mujoco.mj_fullM(m, d, M)  # recent releases: (m, d, dst)
        except TypeError:
            mujoco.mj_fullM(m, M, d.qM)  # up to 3.3.x: (m, dst, M)
        v0 = int(self._dofs[0])
        return M[v0 : v0 + n, v0 : v0 + n]

    def bias(self, q: NDArray[np.float64], qd: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """C(q, qd) qd + G(q) (rigid links only, no friction): what PyBullet's
        calculateInverseDynamics(q, qd, 0) returns."""
        m, d = self.model, self._fk_data()
        q0, v0, n = int(self._qadr[0]), int(self._dofs[0]), self.n_joints
        d.qpos[q0 : q0 + n] = q
        d.qvel[:] = 0.0
        if qd is not None:
            d.qvel[v0 : v0 + n] = qd
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        res = np.zeros(m.nv)
        mujoco.mj_rne(m, d, 0, res)
        return res[v0 : v0 + n]

    def true_state(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The simulator's exact joint positions and velocities now (for tests)."""
        return self._qpos.copy(), self._qvel.copy()

    def joint_limits(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return self.position_min.copy(), self.position_max.copy()

    def log_metadata(self) -> dict[str, str]:
        return {
            "urdf": self.urdf,
            "urdf_joint_names": json.dumps(self.joint_names),
            "end_effector_link": self.end_effector_link,
            "end_effector_offset_m": json.dumps(list(self.ee_offset)),
            "physics": json.dumps(
                {
                    "engine": "mujoco",
                    "version": mujoco.__version__,
                    "time_step_s": self.h / self.substeps,
                    "substeps": self.substeps,
                    "integrator": self.integrator,
                    "friction": self.friction,
                }
            ),
            "actuator": json.dumps(
                {
                    "rotor_inertia": self.rotor_inertia.tolist(),
                    "viscous": self.viscous.tolist(),
                    "coulomb": self.coulomb.tolist(),
                    "torque_limit": self.torque_limit.tolist(),
                    "encoder_counts_per_rev": self.counts_per_rev.tolist(),
                    "delay_samples": self.delay_samples.tolist(),
                }
            ),
        }


def from_config(plant_cfg, h: float, **extra) -> MujocoArm:  # noqa: ANN001
    """The MuJoCo plant of a validated ``[plant] type = "pybullet"`` section (same keys)."""
    import sys

    sys.dont_write_bytecode = True
    from ffotsmc_cli.config import per_joint

    try:
        from ffotsmc_cli.config.pybullet import IIWA_EE_LINK, IIWA_JOINTS
    except ImportError:  # the layout before the restructuring
        from ffotsmc_cli.config_sim import IIWA_EE_LINK, IIWA_JOINTS

    cfg = plant_cfg
    n = cfg.n_joints
    names, ee = cfg.joint_names, cfg.end_effector_link
    if cfg.is_default_robot:
        names = names or IIWA_JOINTS
        ee = ee or IIWA_EE_LINK
    a = cfg.actuator
    return MujocoArm(
        cfg.urdf,
        h,
        joint_names=names,
        end_effector_link=ee,
        end_effector_offset_m=tuple(cfg.end_effector_offset_m),
        initial_position=per_joint(cfg.initial_position, n),
        gravity_m_s2=cfg.gravity_m_s2,
        substeps=cfg.substeps,
        rotor_inertia=per_joint(a.rotor_inertia, n),
        viscous=per_joint(a.viscous, n),
        coulomb=per_joint(a.coulomb, n),
        torque_limit=per_joint(a.torque_limit, n),
        counts_per_rev=per_joint(a.encoder_counts_per_rev, n),
        delay_samples=per_joint(a.delay_samples, n),
        expected_joints=n,
        **extra,
    )
