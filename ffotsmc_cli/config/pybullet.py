"""Config models of the simulated 7-DOF arm: the keys both engines share
(:class:`UrdfArmConfig`, with ``[plant.actuator]``) and ``[plant] type = "pybullet"``;
``config/mujoco.py`` adds ``type = "mujoco"`` on the same base.

Where the actuator defaults come from is written down in ``docs/sim-iiwa.md``;
the short reason stands beside each default below. Per-joint lists of the plant
are length-checked here (config.py checks only the controller, observer and
trajectory sections); a single number broadcasts to every joint.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import BeforeValidator, Field, ValidationInfo, field_validator, model_validator

from ffotsmc_cli.config.types import (
    FloatList,
    NonNegativeList,
    PositiveList,
    _listify,
    _Model,
    check_len,
    resolve_path,
)

#: The default robot: KUKA LBR iiwa 14 R820 as shipped with pybullet_data.
DEFAULT_URDF = "pybullet_data:kuka_iiwa/model.urdf"
IIWA_JOINTS = [f"lbr_iiwa_joint_{j}" for j in range(1, 8)]
IIWA_EE_LINK = "lbr_iiwa_link_7"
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
        raise ValueError(f"URDF file not found: {path}")
    return path


class ActuatorConfig(_Model):
    """[plant.actuator]: the drive of each joint (motor + gear + encoder), per joint.

    Defaults are for the default robot (iiwa 14); see docs/sim-iiwa.md for sources.
    """

    #: Reflected rotor inertia N^2 J_rotor (kg m^2), added to the diagonal of the
    #: mass matrix. PyBullet has no armature; its plant adds it exactly through
    #: the mass matrix each step (plants/pybullet.py); MuJoCo's is
    #: ``dof_armature`` (plants/mujoco.py). Estimate: the
    #: paper's wrist Mo (0.057-0.064, Section 2.1) is almost pure rotor inertia,
    #: and larger motors on the proximal joints scale it up.
    rotor_inertia: NonNegativeList = Field(default_factory=lambda: [0.2, 0.2, 0.1, 0.1, 0.06, 0.06, 0.06])
    #: Viscous friction (N m s / rad), what Co of eq. (2) stands for. Default: the
    #: paper's identified Co of its 7-axis arm (Section 2.1).
    viscous: NonNegativeList = Field(
        default_factory=lambda: [2.47, 10.359, 0.849, 2.210, 0.555, 0.560, 0.560]
    )
    #: Coulomb friction (N m): about 1.5 % of the torque limit, the usual order
    #: for harmonic-drive joints.
    coulomb: NonNegativeList = Field(default_factory=lambda: [5.0, 5.0, 2.5, 2.5, 1.5, 0.6, 0.6])
    #: Peak joint torque (N m): KUKA LBR iiwa 14 R820 data sheet.
    torque_limit: PositiveList = Field(
        default_factory=lambda: [320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0]
    )
    #: Encoder counts per joint revolution; 0 = ideal (no quantisation). 2^19: a
    #: 19-bit absolute encoder on the joint, 1.2e-5 rad = 0.0007 deg per count.
    encoder_counts_per_rev: NonNegativeIntList = Field(default_factory=lambda: [2**19])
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


class UrdfArmConfig(_Model):
    """The keys every simulated URDF arm shares (``pybullet``, ``mujoco``): the robot,
    its start, gravity, physics sub-steps and the actuator model. Each engine's
    table adds ``type`` and its own settings."""

    #: URDF file, relative to this config, or ``pybullet_data:<path>``.
    urdf: str = Field(DEFAULT_URDF, validate_default=True)
    #: The actuated joints, in controller order. Default: the iiwa's seven joints
    #: for the default URDF; for another URDF, all its revolute joints in file order.
    joint_names: list[str] | None = None
    #: Link whose frame origin (plus end_effector_offset_m) is the end effector.
    #: Default: the iiwa's link 7, or the child link of the last actuated joint.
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

    @field_validator("urdf")
    @classmethod
    def _urdf(cls, v: str, info: ValidationInfo) -> str:
        return resolve_urdf(v, info)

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
    def is_default_robot(self) -> bool:
        return Path(self.urdf).as_posix().endswith("pybullet_data/kuka_iiwa/model.urdf")

    @property
    def n_joints(self) -> int:
        """From joint_names if given, else 7 (the default robot and the paper's arm)."""
        return len(self.joint_names) if self.joint_names else 7

    @model_validator(mode="after")
    def _lengths(self) -> UrdfArmConfig:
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
