"""A torque-controlled URDF arm in MuJoCo, with the actuator model built in.

The second physics engine of the simulated arm (``plant.type = "mujoco"``), next
to ``plants/pybullet.py``: the same URDF, the same ``[plant]`` keys and the same
drive and sensor model (torque limit, quantised and delayed encoder,
``plants/arm_model.py``). What differs is where the rest of the actuator model
lives: MuJoCo has it natively, where PyBullet needs it emulated through the mass
matrix every step.

Model
-----
The URDF is compiled by MuJoCo's own URDF importer from its text with a
``<mujoco><compiler .../></mujoco>`` block added (:func:`mjcf_text`): meshes
resolve against the URDF's folder from any working directory, every link stays
a body (``fusestatic="false"``, so any link can be the end effector), visual
meshes are skipped, and the collision geometry is dropped where every link has
its own ``<inertial>`` (contacts are off, and with ``<inertial>`` MuJoCo takes
the inertia from the file, as PyBullet's ``URDF_USE_INERTIA_FROM_FILE`` does; it
saves most of the load time). The root link has no joint, so the base is fixed.
An inertia that breaks the triangle inequality (pybullet_data's xArm6 has one,
on link2) is balanced by MuJoCo's compiler (``balanceinertia``), which MuJoCo
needs and PyBullet does not: that link differs by the balancing on the two
engines. The URDF is the one ``robot_model.prepared_urdf`` gives: the locked
joints fixed at their positions, every mesh by absolute path (``package://``
URIs resolved).

An MJCF model (``plant.model = "arm.xml"``) is compiled from its file with its
actuators removed (the drive writes ``qfrc_applied``), its locked joints
removed and their bodies placed where the locked position puts them, its joint
springs off, and the actuator model below in place of its own damping,
armature and friction loss. The viewers get a URDF of its kinematic tree and
primitive geoms (:func:`urdf_of_model`).
``tests/test_mujoco.py`` checks M(q) and the gravity torques against PyBullet's.

* reflected rotor inertia Ja -> ``dof_armature``: MuJoCo adds it to the diagonal
  of M, the (M + diag(Ja)) qdd = tau - b - cv qd - f_c model of the PyBullet plant;
* viscous friction cv -> ``dof_damping``; the ``implicitfast`` and ``euler``
  integrators take it at the end-of-step velocity, as the PyBullet plant does;
* Coulomb friction Fc -> ``dof_frictionloss``, one constraint row per joint,
  |f_j| <= Fc_j, solved jointly for all joints by MuJoCo's Newton solver.
  ``frictionloss = "hard"`` (default) sets solref = (2 dt, 1), the stiffest
  MuJoCo allows, and solimp = 0.9999: a sticking joint is stopped within one
  step by a force bounded by Fc, the PyBullet plant's rule (which that plant
  solves by one Jacobi sweep, with a small creep when coupled joints stick
  together). ``"soft"`` keeps MuJoCo's defaults, under which a sticking joint
  creeps with a time constant of about 10 ms;
* the URDF's own ``<dynamics damping/friction>`` are replaced by the above (the
  PyBullet plant sets its joint damping to zero likewise); contacts are
  disabled (the PyBullet plant loads no self-collision and has no other body);
  MuJoCo's automatic reset of an unstable simulation is disabled, so a
  diverging arm stays diverged and the loop reports it (MuJoCo's own warnings
  are kept in :data:`WARNINGS`, not printed).

Physics step dt = h / substeps. The drive writes the limited torque straight into
``qfrc_applied``, which MuJoCo holds over the sub-steps of the period. Each period
runs ``mj_step2`` (uses the torque), then ``mj_step1``/``mj_step2`` for each further
sub-step and a final ``mj_step1``: the position stage of the new state, whose
kinematics give the end effector for free and which is the next period's first
half-step anyway (``mj_step`` would leave the body poses one step behind). RK4
has no split form; it runs ``mj_step`` and then the kinematics.

Forward kinematics of a trajectory, M(q) and the bias forces run on a second
``MjData``, so they never disturb the simulation.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import os
import sys
import xml.etree.ElementTree as ET
from collections import OrderedDict, deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

if "mujoco" not in sys.modules:
    # On import MuJoCo sets up an OpenGL context (glfw) for its renderer, which a
    # plant never uses: a third of the import time, and the import is a large
    # part of a MuJoCo run's start-up (bench_sim7.py times `ffotsmc run` start
    # to exit). A GL backend the user chose (MUJOCO_GL) is kept.
    os.environ.setdefault("MUJOCO_GL", "disable")

import mujoco  # noqa: E402
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ffotsmc_cli.config.types import ConfigError
from ffotsmc_cli.linalg import matvec
from ffotsmc_cli.plants.arm_model import SimulatedArm, build_arm, choose_joints
from ffotsmc_cli.robot_model import ModelError, is_mjcf, prepared_urdf

_INTEGRATORS = {
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
    "rk4": mujoco.mjtIntegrator.mjINT_RK4,
}
#: The last answers of :meth:`MuJoCoArm.forward_kinematics` (digest -> (N, 3) positions).
_FK_MEMO: OrderedDict[bytes, NDArray[np.float64]] = OrderedDict()
_FK_MEMO_SIZE = 4

#: solimp of the "hard" friction rows: impedance 0.9999 at every violation.
_HARD_SOLIMP = (0.9999, 0.9999, 0.001, 0.5, 2.0)

#: MuJoCo's latest warnings (e.g. "Nan, Inf or huge value in QACC"), kept here
#: instead of being printed and appended to MUJOCO_LOG.TXT in the working
#: directory: a diverging arm is reported by the loop, in one line.
WARNINGS: deque[str] = deque(maxlen=20)


def _keep_warning(message: str) -> None:
    WARNINGS.append(message)


def mjcf_text(
    urdf: str | Path, locked: dict[str, float] | None = None, package_path: Sequence[str] = ()
) -> str:
    """The URDF's XML, ready for ``MjModel.from_xml_string`` (module docstring): as
    ``robot_model.prepared_urdf`` gives it (locked joints fixed, meshes by absolute
    path), collisions dropped where every link has its inertial, and the
    ``<compiler>`` attributes set on the URDF's own ``<mujoco>`` block if it has one
    (its other settings are kept), else on a new one.
    """
    path = Path(urdf).resolve()
    try:
        root = prepared_urdf(path, locked, package_path)
    except ModelError as exc:
        raise ConfigError(f"plant.urdf: {exc}") from None
    links = root.findall("link")
    if links and all(link.find("inertial") is not None for link in links):
        for link in links:
            for col in link.findall("collision"):
                link.remove(col)
    block = root.find("mujoco")
    if block is None:
        block = ET.Element("mujoco")
        root.insert(0, block)
    compiler = block.find("compiler")
    if compiler is None:
        compiler = ET.SubElement(block, "compiler")
    compiler.attrib.update(
        {
            "strippath": "false",
            "meshdir": str(path.parent),
            "fusestatic": "false",
            "discardvisual": "true",
            "balanceinertia": "true",
        }
    )
    return ET.tostring(root, encoding="unicode")


def _mjcf_model(path: Path, locked: dict[str, float]) -> mujoco.MjModel:
    """An MJCF model as the plant runs it: each locked joint removed and its body
    put where the joint's position puts it (a fixed joint), every actuator removed
    (the drive writes its torque into ``qfrc_applied``; an MJCF position servo
    would otherwise pull each joint to its ctrl of 0)."""
    spec = mujoco.MjSpec.from_file(str(path))
    for a in list(spec.actuators):
        spec.delete(a)
    if locked:
        m0 = spec.compile()  # the bodies' frames and the joints' axes, resolved
        for name, q in locked.items():
            jid = mujoco.mj_name2id(m0, mujoco.mjtObj.mjOBJ_JOINT, name)
            if jid < 0:
                raise ConfigError(f"plant.locked_joints: no joint {name!r} in {path}")
            b = int(m0.jnt_bodyid[jid])
            pos, quat = m0.body_pos[b].copy(), m0.body_quat[b].copy()
            axis, anchor = m0.jnt_axis[jid].copy(), m0.jnt_pos[jid].copy()
            d = float(q) - float(m0.qpos0[m0.jnt_qposadr[jid]])
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, quat)
            kind = int(m0.jnt_type[jid])
            if kind == int(mujoco.mjtJoint.mjJNT_HINGE):
                qa = np.zeros(4)
                mujoco.mju_axisAngle2Quat(qa, axis, d)
                # Rotating about the anchor: pos + R (anchor - Ra anchor), quat * qa.
                ra = np.zeros(9)
                mujoco.mju_quat2Mat(ra, qa)
                ra = ra.reshape(3, 3)
                moved = anchor - (ra[:, 0] * anchor[0] + ra[:, 1] * anchor[1] + ra[:, 2] * anchor[2])
                new_quat = np.zeros(4)
                mujoco.mju_mulQuat(new_quat, quat, qa)
            elif kind == int(mujoco.mjtJoint.mjJNT_SLIDE):
                moved, new_quat = axis * d, quat
            else:
                moved, new_quat = np.zeros(3), quat
            r = rot.reshape(3, 3)
            body = spec.body(mujoco.mj_id2name(m0, mujoco.mjtObj.mjOBJ_BODY, b))
            body.pos = pos + (r[:, 0] * moved[0] + r[:, 1] * moved[1] + r[:, 2] * moved[2])
            body.quat = new_quat
            with contextlib.suppress(AttributeError):
                body.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT
            spec.delete(spec.joint(name))
    return spec.compile()


def load_model(
    urdf: str | Path, locked: dict[str, float] | None = None, package_path: Sequence[str] = ()
) -> mujoco.MjModel:
    """The compiled model of a URDF or MJCF file; a compiler error is one ConfigError line."""
    path = Path(urdf)
    try:
        if is_mjcf(path):
            return _mjcf_model(path.resolve(), dict(locked or {}))
        return mujoco.MjModel.from_xml_string(mjcf_text(urdf, locked, package_path))
    except ValueError as exc:  # the compiler's message, sometimes over several lines
        if isinstance(exc, ConfigError):
            raise
        msg = " ".join(str(exc).split())
        key = "plant.model" if is_mjcf(path) else "plant.urdf"
        raise ConfigError(f"{key}: MuJoCo cannot load {urdf}: {msg}") from None


def _rpy(quat: NDArray[np.float64]) -> str:
    """A MuJoCo quaternion (w, x, y, z) as URDF rpy text (R = Rz(y) Ry(p) Rx(r))."""
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, quat)
    m = r.reshape(3, 3)
    sp = max(-1.0, min(1.0, -float(m[2, 0])))
    pitch = math.asin(sp)
    if abs(sp) < 1.0 - 1e-12:
        roll, yaw = math.atan2(m[2, 1], m[2, 2]), math.atan2(m[1, 0], m[0, 0])
    else:
        roll, yaw = 0.0, math.atan2(-m[0, 1], m[1, 1])
    return f"{roll!r} {pitch!r} {yaw!r}"


def _xyz(v: Any) -> str:
    return " ".join(repr(float(x)) for x in v)


def urdf_of_model(m: mujoco.MjModel, name: str = "robot") -> str:
    """A URDF of a compiled MuJoCo model's kinematic tree, for the viewers (Foxglove's
    /robot_description, Rerun's replay): one link per body, a revolute (prismatic,
    continuous) joint per hinge (slide, unlimited hinge), a fixed joint for a body
    without one, and each geom drawn as its primitive (box, sphere, cylinder; a
    capsule as a cylinder, an ellipsoid as a sphere). Mesh geoms and planes are not
    drawn: the frames are. The link frame is the body frame moved to the joint's
    anchor, so that the URDF's joint sits where MuJoCo's does."""
    bodies = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}" for b in range(m.nbody)]
    bodies[0] = "world"
    robot = ET.Element("robot", name=name)
    anchor = np.zeros((m.nbody, 3))
    for b in range(1, m.nbody):
        if m.body_jntnum[b] >= 1:
            anchor[b] = m.jnt_pos[m.body_jntadr[b]]
    for b in range(m.nbody):
        link = ET.SubElement(robot, "link", name=bodies[b])
        for g in range(m.body_geomadr[b], m.body_geomadr[b] + m.body_geomnum[b]):
            t, size = int(m.geom_type[g]), m.geom_size[g]
            G = mujoco.mjtGeom
            if t == G.mjGEOM_BOX:
                shape = ("box", {"size": _xyz(2.0 * size)})
            elif t in (G.mjGEOM_SPHERE, G.mjGEOM_ELLIPSOID):
                shape = ("sphere", {"radius": repr(float(max(size)))})
            elif t in (G.mjGEOM_CYLINDER, G.mjGEOM_CAPSULE):
                shape = ("cylinder", {"radius": repr(float(size[0])), "length": repr(float(2.0 * size[1]))})
            else:
                continue
            vis = ET.SubElement(link, "visual")
            ET.SubElement(vis, "origin", xyz=_xyz(m.geom_pos[g] - anchor[b]), rpy=_rpy(m.geom_quat[g]))
            ET.SubElement(ET.SubElement(vis, "geometry"), shape[0], shape[1])
    for b in range(1, m.nbody):
        parent = int(m.body_parentid[b])
        joint = int(m.body_jntadr[b]) if m.body_jntnum[b] >= 1 else -1
        r = np.zeros(9)
        mujoco.mju_quat2Mat(r, m.body_quat[b])
        r = r.reshape(3, 3)
        a = anchor[b]
        xyz = m.body_pos[b] - anchor[parent] + (r[:, 0] * a[0] + r[:, 1] * a[1] + r[:, 2] * a[2])
        kind = int(m.jnt_type[joint]) if joint >= 0 else -1
        if kind not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
            jname, typ = f"{bodies[b]}_fixed", "fixed"
        else:
            jname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, joint) or f"joint{joint}"
            hinge = kind == int(mujoco.mjtJoint.mjJNT_HINGE)
            typ = ("revolute" if m.jnt_limited[joint] else "continuous") if hinge else "prismatic"
        el = ET.SubElement(robot, "joint", name=jname, type=typ)
        ET.SubElement(el, "parent", link=bodies[parent])
        ET.SubElement(el, "child", link=bodies[b])
        ET.SubElement(el, "origin", xyz=_xyz(xyz), rpy=_rpy(m.body_quat[b]))
        if typ != "fixed":
            ET.SubElement(el, "axis", xyz=_xyz(m.jnt_axis[joint]))
            lo, hi = (m.jnt_range[joint] if m.jnt_limited[joint] else (-1e3, 1e3))
            ET.SubElement(el, "limit", lower=repr(float(lo)), upper=repr(float(hi)), effort="0", velocity="0")
    return ET.tostring(robot, encoding="unicode")


def _full_mass_matrix(m: mujoco.MjModel, d: mujoco.MjData) -> NDArray[np.float64]:
    M = np.zeros((m.nv, m.nv))
    try:
        mujoco.mj_fullM(m, d, M)  # (m, d, dst) in recent releases
    except TypeError:
        mujoco.mj_fullM(m, M, d.qM)  # (m, dst, M) up to 3.3.x
    return M


class MuJoCoArm(SimulatedArm):
    """A URDF arm in MuJoCo as a lock-step plant (see the module docstring).

    The keywords and their meaning are those of
    :class:`~ffotsmc_cli.plants.pybullet.PyBulletArm`, without its
    ``mass_matrix_period`` and ``gui``; MuJoCo's own: ``integrator``,
    ``frictionloss``, ``solver_iterations``, ``solver_tolerance``.
    """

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
        initial_position: ArrayLike | None = None,
        gravity_m_s2: float = 9.81,
        substeps: int = 1,
        rotor_inertia: ArrayLike = 0.0,
        viscous: ArrayLike = 0.0,
        coulomb: ArrayLike = 0.0,
        torque_limit: ArrayLike = math.inf,
        counts_per_rev: ArrayLike = 0,
        delay_samples: ArrayLike = 0,
        expected_joints: int | None = None,
        integrator: str = "implicitfast",
        frictionloss: str = "hard",
        solver_iterations: int = 100,
        solver_tolerance: float = 1e-8,
    ) -> None:
        if not h > 0:
            raise ValueError(f"sample time h must be > 0, got {h}")
        if int(substeps) < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        if integrator not in _INTEGRATORS:
            raise ValueError(f"integrator must be one of {', '.join(_INTEGRATORS)}, got {integrator!r}")
        if frictionloss not in ("hard", "soft"):
            raise ValueError(f"frictionloss must be 'hard' or 'soft', got {frictionloss!r}")
        self.h = float(h)
        self.urdf = str(Path(urdf).resolve())
        self.is_mjcf = is_mjcf(self.urdf)
        self.locked_joints = {k: float(v) for k, v in (locked_joints or {}).items()}
        self.package_path = [str(d) for d in package_path]
        self.substeps = int(substeps)
        self.integrator = integrator
        self.frictionloss = frictionloss
        self._split = integrator != "rk4"  # mj_step1/mj_step2 do not exist for RK4
        #: Share of the latest period's torque in the second difference of the
        #: position (``run/identify.py``): (n + 1) / (2 n) for MuJoCo's semi-implicit
        #: Euler schemes with n sub-steps, as for PyBullet; 1/2 for RK4.
        self.torque_weight = 0.5 if integrator == "rk4" else (self.substeps + 1) / (2.0 * self.substeps)
        self._closed = False
        self._fk: mujoco.MjData | None = None
        if mujoco.get_mju_user_warning() is None:  # keep a handler someone else installed
            mujoco.set_mju_user_warning(_keep_warning)
        m = self.model = load_model(self.urdf, self.locked_joints, self.package_path)
        self._setup(joint_names, end_effector_link, expected_joints)
        self.ee_offset = tuple(float(v) for v in end_effector_offset_m)  # type: ignore[assignment]
        if len(self.ee_offset) != 3:
            raise ValueError("end_effector_offset_m: expected 3 values")
        self.data = mujoco.MjData(m)
        self._bind_views()
        self._init_model(
            rotor_inertia, viscous, coulomb, torque_limit, counts_per_rev, delay_samples, self._qfrc
        )
        dt = self.h / self.substeps
        opt = m.opt
        opt.timestep = dt
        opt.gravity[:] = (0.0, 0.0, -float(gravity_m_s2))
        opt.integrator = _INTEGRATORS[integrator]
        opt.iterations = int(solver_iterations)
        opt.tolerance = float(solver_tolerance)
        opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT) | int(
            mujoco.mjtDisableBit.mjDSBL_AUTORESET
        )
        dofs = self._dofs
        m.dof_armature[:] = 0.0
        m.dof_damping[:] = 0.0
        m.dof_frictionloss[:] = 0.0
        m.jnt_stiffness[:] = 0.0  # an MJCF model's joint springs: none, as in a URDF
        m.dof_armature[dofs] = self.rotor_inertia
        m.dof_damping[dofs] = self.viscous
        m.dof_frictionloss[dofs] = self.coulomb
        if frictionloss == "hard":
            m.dof_solref[dofs] = (2.0 * dt, 1.0)
            m.dof_solimp[dofs] = _HARD_SOLIMP
        # The constants the solver derives from the model (invweight0, ...) with the armature.
        mujoco.mj_setConst(m, self.data)
        self.reset(self._initial_position(initial_position))

    # --- construction -------------------------------------------------------------

    def _setup(self, joint_names: list[str] | None, ee_link: str | None, expected: int | None) -> None:
        m = self.model
        hinge = mujoco.mjtJoint.mjJNT_HINGE
        names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(m.njnt)]
        kinds = ["revolute" if m.jnt_type[j] == hinge else "other" for j in range(m.njnt)]
        # (The URDF's fixed joints are no joints in MuJoCo: their links are welded.)
        chosen = choose_joints(list(zip(names, kinds, strict=True)), joint_names, expected, self.urdf)
        # Every joint is an actuated hinge, in tree order: their qpos and dofs are 0 .. n-1.
        self.n_joints = len(chosen)
        self.joint_names = [names[j] for j in chosen]
        self.revolute = [True] * self.n_joints
        limited = np.array([bool(m.jnt_limited[j]) for j in chosen])
        rng = np.array([m.jnt_range[j] for j in chosen], dtype=np.float64).reshape(-1, 2)
        self.position_min = np.where(limited, rng[:, 0], -np.inf)
        self.position_max = np.where(limited, rng[:, 1], np.inf)
        self._dofs = np.array([m.jnt_dofadr[j] for j in chosen], dtype=np.intp)
        bodies = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in range(m.nbody)]
        if ee_link is None:
            ee_link = bodies[m.jnt_bodyid[chosen[-1]]]
        if ee_link not in bodies[1:]:
            raise ConfigError(
                f"plant.end_effector_link: no link {ee_link!r} in {self.urdf}; it has {', '.join(bodies[1:])}"
            )
        self.end_effector_link = ee_link
        self._ee = bodies.index(ee_link)

    def _bind_views(self) -> None:
        """numpy views into MjData, made once (each attribute access builds a new one)."""
        d, n = self.data, self.n_joints
        self._qpos = d.qpos[:n]
        self._qvel = d.qvel[:n]
        self._qfrc = d.qfrc_applied[:n]
        self._ee_pos = d.xpos[self._ee]
        self._ee_rot = d.xmat[self._ee].reshape(3, 3)
        self._off = np.array(self.ee_offset)
        self._has_offset = bool(np.any(self._off != 0.0))
        self._ee_buf = np.empty(3)

    # --- state ------------------------------------------------------------------

    def reset(self, q0: ArrayLike, qd0: ArrayLike | None = None) -> None:
        """Put the arm at ``q0`` (rad), moving at ``qd0`` (rad/s, default at rest),
        and fill the sensor history with that reading (zero measured velocity)."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self._qpos[:] = q0
        self._qvel[:] = 0.0 if qd0 is None else qd0
        if self._split:
            mujoco.mj_step1(m, d)
        else:
            mujoco.mj_kinematics(m, d)
        self._reset_sensors(self._qpos, self._true_ee())

    def _change_inertial(self, payload_kg: float, link_mass_scale: float) -> None:
        """``set_inertial``: MuJoCo's body masses and inertias (body 0 is the world), the
        payload on the end-effector body at its centre of mass; then the derived constants."""
        m = self.model
        q, qd = self._qpos.copy(), self._qvel.copy()  # mj_setConst works in (and resets) the data
        m.body_mass[1:] *= link_mass_scale
        m.body_inertia[1:] *= link_mass_scale
        m.body_mass[self._ee] += payload_kg
        mujoco.mj_setConst(m, self.data)
        self.reset(q, qd)  # (the kinematics data share the model)

    def _true_ee(self) -> NDArray[np.float64]:
        if self._has_offset:
            matvec(self._ee_rot, self._off, self._ee_buf)  # fixed order, not BLAS (ffotsmc_cli/linalg.py)
            self._ee_buf += self._ee_pos
            return self._ee_buf
        return self._ee_pos

    @classmethod
    def from_config(cls, cfg: Any, h: float) -> MuJoCoArm:
        return from_config(cfg, h)

    # --- the engine's period -------------------------------------------------------

    def _advance(self, tau_joint: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """One period with the torque in ``qfrc_applied`` (the drive wrote it there)."""
        m, d = self.model, self.data
        if self._split:
            step1, step2 = mujoco.mj_step1, mujoco.mj_step2
            step2(m, d)
            for _ in range(self.substeps - 1):
                step1(m, d)
                step2(m, d)
            step1(m, d)
        else:
            for _ in range(self.substeps):
                mujoco.mj_step(m, d)
            mujoco.mj_kinematics(m, d)
        return self._qpos, self._true_ee() if self._has_offset else self._ee_pos

    def close(self) -> None:
        """Release the model's data (idempotent)."""
        self._closed = True
        self._fk = None

    # --- extras -------------------------------------------------------------------

    def _fk_data(self) -> mujoco.MjData:
        if self._fk is None:
            self._fk = mujoco.MjData(self.model)
        return self._fk

    def forward_kinematics(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """End-effector positions (N, 3) in m, base frame, for joint positions (N, n).

        Runs on a second MjData, so the simulation is not disturbed. The last few
        answers are kept in this process (:data:`_FK_MEMO`), keyed by everything
        ``mj_kinematics`` reads and by ``q`` itself: a batch or a sweep prepares many
        runs of one arm and one reference (18,750 calls of ``mj_kinematics`` each on
        the assembly task), and a hit is the same numbers computed once.
        """
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        n = self.n_joints
        if q.shape[1] != n:
            raise ValueError(f"forward_kinematics: expected (N, {n}) joint positions, got {q.shape}")
        if self.model.nmocap:  # a mocap body's pose lives in the data, not the model
            return self._forward_kinematics(q)
        key = self._fk_key(q)
        hit = _FK_MEMO.get(key)
        if hit is not None:
            _FK_MEMO.move_to_end(key)
            return hit.copy()
        out = self._forward_kinematics(q)
        _FK_MEMO[key] = out.copy()
        while len(_FK_MEMO) > _FK_MEMO_SIZE:
            _FK_MEMO.popitem(last=False)
        return out

    def _fk_key(self, q: NDArray[np.float64]) -> bytes:
        """A digest of the model's kinematic tree, the end effector and ``q``."""
        m = self.model
        h = hashlib.sha256()
        for a in (
            m.body_parentid, m.body_mocapid, m.body_pos, m.body_quat, m.body_jntadr, m.body_jntnum,
            m.jnt_type, m.jnt_bodyid, m.jnt_qposadr, m.jnt_pos, m.jnt_axis, m.qpos0,
            np.asarray(self._off, dtype=np.float64),
            np.array([self._ee, int(self._has_offset), self.n_joints]),
            np.ascontiguousarray(q),
        ):  # fmt: skip
            h.update(np.ascontiguousarray(a).tobytes())
            h.update(b"|")
        return h.digest()

    def _forward_kinematics(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        n = self.n_joints
        m, d = self.model, self._fk_data()
        qpos, pos, rot = d.qpos[:n], d.xpos[self._ee], d.xmat[self._ee].reshape(3, 3)
        out = np.empty((q.shape[0], 3))
        kinematics, off, has_off = mujoco.mj_kinematics, self._off, self._has_offset
        for k in range(q.shape[0]):
            qpos[:] = q[k]
            kinematics(m, d)
            if has_off:
                matvec(rot, off, out[k])
                out[k] += pos
            else:
                out[k] = pos
        return out

    def mass_matrix(self, q: ArrayLike) -> NDArray[np.float64]:
        """M(q) of the rigid links plus diag(rotor_inertia) (MuJoCo's M holds the armature)."""
        m, d = self.model, self._fk_data()
        d.qpos[: self.n_joints] = q
        # The whole position stage: the composite-inertia step alone does not
        # fill what mj_fullM reads in every release.
        mujoco.mj_fwdPosition(m, d)
        return _full_mass_matrix(m, d)

    def bias(self, q: ArrayLike, qd: ArrayLike | None = None) -> NDArray[np.float64]:
        """C(q, qd) qd + G(q) of the rigid links, no friction: what PyBullet's
        ``calculateInverseDynamics(q, qd, 0)`` returns."""
        m, d, n = self.model, self._fk_data(), self.n_joints
        d.qpos[:n] = q
        d.qvel[:] = 0.0
        if qd is not None:
            d.qvel[:n] = qd
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        res = np.zeros(m.nv)
        mujoco.mj_rne(m, d, 0, res)
        return res

    def true_state(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The simulator's exact joint positions and velocities now (for tests)."""
        return self._qpos.copy(), self._qvel.copy()

    def robot_description(self) -> str:
        """The viewers' URDF: for an MJCF model, :func:`urdf_of_model` of the model
        the plant runs (locked joints already welded); for a URDF, the base class's."""
        if self.is_mjcf:
            return urdf_of_model(self.model, Path(self.urdf).stem)
        return super().robot_description()

    def _physics_metadata(self) -> dict[str, Any]:
        return {
            "engine": "mujoco",
            "version": mujoco.__version__,
            **super()._physics_metadata(),
            "integrator": self.integrator,
            "frictionloss": self.frictionloss,
            "solver_iterations": int(self.model.opt.iterations),
            "solver_tolerance": float(self.model.opt.tolerance),
        }


def from_config(plant_cfg: Any, h: float) -> MuJoCoArm:
    """The plant of a validated ``[plant] type = "mujoco"`` section."""
    cfg = plant_cfg
    return build_arm(
        MuJoCoArm,
        cfg,
        h,
        integrator=cfg.integrator,
        frictionloss=cfg.frictionloss,
        solver_iterations=cfg.solver_iterations,
        solver_tolerance=cfg.solver_tolerance,
    )
