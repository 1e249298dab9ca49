"""Config models of the simulated arm: the keys both engines share
(:class:`UrdfArmConfig`, with ``[plant.actuator]``) and ``[plant] type = "pybullet"``;
``config/mujoco.py`` adds ``type = "mujoco"`` on the same base.

The robot is any URDF (or, on MuJoCo, an MJCF model) with any number of joints:
the joints named in ``joint_names`` are actuated, every other movable joint is
locked (``robot_model.py``). Actuator defaults are keyed by robot model
(``config/robots.py``, with their sources; ``docs/sim-iiwa.md`` for the iiwa); a
robot without defaults gets them from its torque limits by one stated rule. Per-joint
lists of the plant are length-checked here (config.py checks only the controller,
observer and trajectory sections); a single number broadcasts to every joint.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import BeforeValidator, Field, PrivateAttr, ValidationInfo, field_validator, model_validator

from ffotsmc_cli.config.types import (
    FloatList,
    NonNegativeList,
    PositiveList,
    _listify,
    _Model,
    check_len,
    resolve_path,
)
from ffotsmc_cli.config.robots import ENCODER_COUNTS, ROBOTS, known_robot, rule_defaults
from ffotsmc_cli.robot_model import JointInfo, ModelError, is_mjcf, prepared_urdf, read_joints

#: The default robot: KUKA LBR iiwa 14 R820 as shipped with pybullet_data.
DEFAULT_URDF = "pybullet_data:kuka_iiwa/model.urdf"
IIWA_JOINTS = list(ROBOTS["kuka_iiwa/model.urdf"].joint_names or [])
IIWA_EE_LINK = ROBOTS["kuka_iiwa/model.urdf"].end_effector_link
#: Prefix naming a file inside the pybullet_data package.
PYBULLET_DATA = "pybullet_data:"

NonNegativeIntList = Annotated[list[Annotated[int, Field(ge=0)]], BeforeValidator(_listify)]


def _check_len(path: str, value: list | None, n: int) -> None:
    if value is not None:  # None: the key was not given
        check_len(path, value, n)


def resolve_urdf(value: str, info: ValidationInfo | None = None) -> str:
    """``pybullet_data:<rel>`` -> that file of the pybullet_data package; any other
    path is relative to the config file. The file must exist."""
    if value.startswith(PYBULLET_DATA):
        import pybullet_data

        path = str(Path(pybullet_data.getDataPath()) / value[len(PYBULLET_DATA) :])
    elif info is not None:
        path = resolve_path(value, info)
    else:
        path = str(Path(value).expanduser().resolve())
    if not Path(path).is_file():
        raise ValueError(f"{'MJCF' if is_mjcf(path) else 'URDF'} file not found: {path}")
    return path


class ActuatorConfig(_Model):
    """[plant.actuator]: the drive of each joint (motor + gear + encoder), per joint.

    A key left out takes the robot model's default (``config/robots.py``: the iiwa's
    from docs/sim-iiwa.md, the Panda's and xArm6's torque limits from their data),
    or, for a robot without defaults, the rule from its torque limits there. The
    defaults are filled in when the ``[plant]`` table is validated.
    """

    #: Reflected rotor inertia N^2 J_rotor (kg m^2), added to the diagonal of the
    #: mass matrix. PyBullet has no armature; its plant adds it exactly through
    #: the mass matrix each step (plants/pybullet.py); MuJoCo's is
    #: ``dof_armature`` (plants/mujoco.py). The iiwa's estimate: the
    #: paper's wrist Mo (0.057-0.064, Section 2.1) is almost pure rotor inertia,
    #: and larger motors on the proximal joints scale it up.
    rotor_inertia: NonNegativeList | None = None
    #: Viscous friction (N m s / rad), what Co of eq. (2) stands for. The iiwa's: the
    #: paper's identified Co of its 7-axis arm (Section 2.1).
    viscous: NonNegativeList | None = None
    #: Coulomb friction (N m): about 1.5 % of the torque limit, the usual order
    #: for harmonic-drive joints.
    coulomb: NonNegativeList | None = None
    #: Peak joint torque (N m): the robot's data sheet, else the model's effort limit.
    torque_limit: PositiveList | None = None
    #: Encoder counts per joint revolution; 0 = ideal (no quantisation). 2^19: a
    #: 19-bit absolute encoder on the joint, 1.2e-5 rad = 0.0007 deg per count.
    encoder_counts_per_rev: NonNegativeIntList = Field(default_factory=lambda: [ENCODER_COUNTS])
    #: Measurement delay in whole samples: the controller at tick k sees the
    #: encoder reading of tick k - delay. 0: the loop already samples, computes
    #: and holds the torque for one period, which is the paper's 2 ms cycle
    #: (read the encoders, compute, write the output within the cycle); a
    #: latency below one sample is closer to 0 than to 1.
    delay_samples: NonNegativeIntList = Field(default_factory=lambda: [0])

    @field_validator("delay_samples")
    @classmethod
    def _delay_bound(cls, v: list[int]) -> list[int]:
        if any(d > 1000 for d in v):
            raise ValueError(f"at most 1000 samples, got {v}")
        return v

    def check_lengths(self, n: int, prefix: str = "plant.actuator") -> None:
        for name, value in self:
            _check_len(f"{prefix}.{name}", value, n)

    def fill_defaults(self, model: str, joints: list[JointInfo], names: list[str]) -> None:
        """Each key left out (None) from the robot's defaults or the rule (class docstring)."""
        keys = ("rotor_inertia", "viscous", "coulomb", "torque_limit")
        missing = [k for k in keys if getattr(self, k) is None]
        if not missing:
            return
        robot = known_robot(model)
        if robot is not None:
            values = robot.actuator
        else:
            limit = self.torque_limit
            if limit is None:
                by_name = {j.name: j for j in joints}
                none = [nm for nm in names if by_name[nm].effort is None]
                if none:
                    raise ValueError(
                        f"plant.actuator.torque_limit: required for this robot: its model gives no "
                        f"effort limit for joint {none[0]} (the other actuator defaults follow from it, "
                        "docs/config.md)"
                    )
                limit = [float(by_name[nm].effort) for nm in names]  # type: ignore[arg-type]
            elif len(limit) == 1:
                limit = limit * len(names)
            values = rule_defaults(list(limit))
        for k in missing:
            # (The model is frozen once validated; this is its validation.)
            object.__setattr__(self, k, list(values[k]))


class UrdfArmConfig(_Model):
    """The keys every simulated arm shares (``pybullet``, ``mujoco``): the robot, its
    joints (actuated and locked), its start, gravity, physics sub-steps and the
    actuator model. Each engine's table adds ``type`` and its own settings."""

    #: URDF file, relative to this config, or ``pybullet_data:<path>``.
    urdf: str = Field(DEFAULT_URDF, validate_default=True)
    #: The robot's model file in place of ``urdf``: a URDF (``.urdf``) or, on MuJoCo,
    #: an MJCF model (``.xml``); the same path forms. Give one of the two.
    model: str | None = None
    #: Folders searched for ``package://NAME/...`` mesh URIs before the model's own
    #: folder and those above it (``robot_model.py``), relative to this config.
    package_path: list[str] = Field(default_factory=list)
    #: The actuated joints, in controller order. Default: the robot model's
    #: (config/robots.py), else every revolute joint not in ``locked_joints``,
    #: in file order.
    joint_names: list[str] | None = None
    #: Joints held at a position (rad or m), name -> position; they are fixed
    #: joints at that position on either engine.
    locked_joints: dict[str, float] = Field(default_factory=dict)
    #: Lock every movable joint that is neither in ``joint_names`` nor in
    #: ``locked_joints`` at its home position (0, or an MJCF joint's ``ref``,
    #: moved into its limits). False: such a joint is an error.
    lock_unnamed: bool = True
    #: Link whose frame origin (plus end_effector_offset_m) is the end effector.
    #: Default: the robot model's, or the child link of the last actuated joint.
    end_effector_link: str | None = None
    #: Tool point in the end-effector link frame (m).
    end_effector_offset_m: list[float] = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    #: Joint positions (rad) at t = 0; start the robot where the trajectory starts.
    initial_position: FloatList = Field(default_factory=lambda: [0.0])
    gravity_m_s2: float = Field(9.81, ge=0, description="along -z of the world")
    #: Physics steps per control period (the torque is held over all of them).
    #: 2: PyBullet's semi-implicit Euler moves a held torque's first period by
    #: (n + 1) / (2 n) h^2 tau / J instead of h^2 tau / (2 J); at n = 1 that
    #: doubled high-frequency gain makes the fractional terminal variants
    #: limit-cycle on the iiwa's coupled joints 1 and 3. Measured: 2 and 4
    #: sub-steps give the same ranking on every row of the MAE table
    #: (docs/sim-iiwa.md). MuJoCo's Euler and implicitfast integrators have the
    #: same first-period response.
    substeps: int = Field(2, ge=1, le=100)
    actuator: ActuatorConfig = Field(default_factory=ActuatorConfig)
    #: The true arm heavier than its URDF, unknown to the controller (perturbations,
    #: docs/config.md): a point mass at the end-effector link's centre of mass (kg)
    #: and a factor on every link's mass and inertia.
    payload_kg: float = Field(0.0, ge=0, le=1000)
    link_mass_scale: float = Field(1.0, gt=0, le=100)

    _names: list[str] = PrivateAttr(default_factory=list)
    _locked: dict[str, float] = PrivateAttr(default_factory=dict)

    @field_validator("urdf", "model")
    @classmethod
    def _urdf(cls, v: str | None, info: ValidationInfo) -> str | None:
        return None if v is None else resolve_urdf(v, info)

    @field_validator("package_path")
    @classmethod
    def _packages(cls, v: list[str], info: ValidationInfo) -> list[str]:
        out = [resolve_path(d, info) for d in v]
        for d in out:
            if not Path(d).is_dir():
                raise ValueError(f"no folder {d}")
        return out

    @field_validator("joint_names")
    @classmethod
    def _names(cls, v: list[str] | None) -> list[str] | None:
        if v is not None:
            if not v:
                raise ValueError("at least one joint name is needed")
            dup = sorted({n for n in v if v.count(n) > 1})
            if dup:
                raise ValueError(f"joint names must be unique, repeated: {dup}")
        return v

    @property
    def model_path(self) -> str:
        """The robot's model file: ``model`` if given, else ``urdf``."""
        return self.model or self.urdf

    @property
    def is_default_robot(self) -> bool:
        return Path(self.model_path).as_posix().endswith("pybullet_data/kuka_iiwa/model.urdf")

    @property
    def n_joints(self) -> int:
        """The number of actuated joints (``actuated_joints``)."""
        return len(self._names)

    @property
    def actuated_joints(self) -> list[str]:
        """The actuated joints' names, in controller order."""
        return list(self._names)

    @property
    def locked_positions(self) -> dict[str, float]:
        """Every locked joint and its position (the given ones and the unnamed ones)."""
        return dict(self._locked)

    def _choose(self) -> None:
        """The actuated and locked joints from the model file (one ValueError line each)."""
        key = "plant.model" if self.model else "plant.urdf"
        try:
            joints = read_joints(self.model_path)
        except ModelError as exc:
            raise ValueError(f"{key}: {exc}") from None
        if not is_mjcf(self.model_path):
            try:  # every mesh must resolve (package:// URIs included): one line now, not at the run
                prepared_urdf(self.model_path, None, self.package_path)
            except ModelError as exc:
                raise ValueError(f"{key}: {exc}") from None
        by_name = {j.name: j for j in joints}
        robot = known_robot(self.model_path)
        locked_given = self.locked_joints
        for nm, q in locked_given.items():
            j = by_name.get(nm)
            if j is None or not j.movable:
                what = "no joint" if j is None else "a fixed joint, nothing to lock:"
                raise ValueError(f"plant.locked_joints: {what} {nm!r} in {self.model_path}")
            if not j.lower <= q <= j.upper:
                raise ValueError(
                    f"plant.locked_joints.{nm}: {q:.6g} is outside its limits [{j.lower:.6g}, {j.upper:.6g}]"
                )
        if self.joint_names is not None:
            names = list(self.joint_names)
        elif robot is not None and robot.joint_names and not set(robot.joint_names) & set(locked_given):
            names = list(robot.joint_names)
        else:
            names = [j.name for j in joints if j.kind == "revolute" and j.name not in locked_given]
            if not names:
                raise ValueError(f"plant.joint_names: {self.model_path} has no revolute joint to actuate")
        for nm in names:
            j = by_name.get(nm)
            if j is None:
                raise ValueError(
                    f"plant.joint_names: no joint {nm!r} in {self.model_path}; it has "
                    f"{', '.join(j.name for j in joints if j.movable)}"
                )
            if j.kind != "revolute":
                raise ValueError(f"plant.joint_names: joint {nm!r} is {j.kind}, not revolute")
            if nm in locked_given:
                raise ValueError(f"plant.joint_names: joint {nm!r} is also in plant.locked_joints")
        order = [j.name for j in joints]
        if [order.index(nm) for nm in names] != sorted(order.index(nm) for nm in names):
            raise ValueError("plant.joint_names: list the joints in the model file's order")
        rest = [j for j in joints if j.movable and j.name not in names and j.name not in locked_given]
        if rest and not self.lock_unnamed:
            raise ValueError(
                "plant.joint_names: the model has movable joints that are neither actuated nor locked: "
                f"{', '.join(j.name for j in rest)} (name them, lock them in plant.locked_joints, "
                "or leave plant.lock_unnamed true)"
            )
        locked = dict(locked_given)
        for j in rest:
            locked[j.name] = j.clip(j.home)
        self._names = names
        self._locked = locked
        self.actuator.check_lengths(len(names))
        self.actuator.fill_defaults(self.model_path, joints, names)

    @model_validator(mode="after")
    def _lengths(self) -> UrdfArmConfig:
        if "model" in self.model_fields_set and "urdf" in self.model_fields_set:
            raise ValueError(
                "plant.model, plant.urdf: give one of them (plant.model takes a URDF or an MJCF .xml)"
            )
        self._choose()
        n = self.n_joints
        if len(self.end_effector_offset_m) != 3:
            raise ValueError(
                f"plant.end_effector_offset_m: expected 3 values (x, y, z in m), "
                f"got {len(self.end_effector_offset_m)}: {self.end_effector_offset_m}"
            )
        _check_len("plant.initial_position", self.initial_position, n)
        self.actuator.check_lengths(n)
        return self


class PyBulletPlantConfig(UrdfArmConfig):
    """[plant] type = "pybullet": a URDF arm in PyBullet, torque-controlled at h."""

    type: Literal["pybullet"]
    #: Control periods between rebuilds of the actuator model's matrices from
    #: the mass matrix (1 = every period; see plants/pybullet.py). 10 =
    #: 20 ms, over which M(q) changes too little to move any MAE by 1 %.
    mass_matrix_period: int = Field(10, ge=1, le=1000)
    #: Open the PyBullet GUI (needs a display); ``ffotsmc run --gui`` sets it.
    gui: bool = False

    @model_validator(mode="after")
    def _urdf_only(self) -> PyBulletPlantConfig:
        if is_mjcf(self.model_path):
            raise ValueError(
                f"plant.model: PyBullet loads URDF files only; run the MJCF model {self.model_path} "
                'with type = "mujoco"'
            )
        return self
