"""Defaults of the simulated arm's ``[plant]`` table, keyed by robot model, with their sources.

A model is known by its file inside the pybullet_data package (``ROBOTS``: the
path after ``pybullet_data/``). A known model gives its actuated joints, its
end-effector link and its ``[plant.actuator]`` defaults; any key the config
writes replaces the default. For every other robot the actuator defaults follow
one stated rule from each joint's torque limit tau_max (:func:`rule_defaults`),
and the torque limit itself comes from the model file (the URDF's
``<limit effort>``, an MJCF joint's ``actuatorfrcrange``) or is required.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: The rule for a robot without defaults, per N m of its torque limit: the default
#: iiwa's own numbers over its torque limits, rounded (its rotor inertia 0.06-0.2
#: kg m^2 over 40-320 N m; its viscous friction, the paper's Co, 0.6-10 N m s/rad;
#: its Coulomb friction 1.5 % of the limit).
ROTOR_INERTIA_PER_NM = 1e-3  # s^2: kg m^2 per N m
VISCOUS_PER_NM = 0.01  # s: N m s/rad per N m
COULOMB_PER_NM = 0.015  # of the torque limit
#: Encoder and delay of every robot (docs/sim-iiwa.md): a 19-bit joint encoder, no extra delay.
ENCODER_COUNTS = 2**19


@dataclass(frozen=True)
class RobotDefaults:
    """What ffotsmc knows about one robot model (keys of ``[plant]`` and ``[plant.actuator]``)."""

    title: str
    end_effector_link: str
    actuator: dict[str, list[float]]
    sources: dict[str, str]
    joint_names: list[str] | None = None


def rule_defaults(torque_limit: list[float]) -> dict[str, list[float]]:
    """``[plant.actuator]`` of a robot without defaults, from its torque limits (N m)."""
    return {
        "torque_limit": list(torque_limit),
        "rotor_inertia": [float(f"{ROTOR_INERTIA_PER_NM * t:.3g}") for t in torque_limit],
        "viscous": [float(f"{VISCOUS_PER_NM * t:.3g}") for t in torque_limit],
        "coulomb": [float(f"{COULOMB_PER_NM * t:.3g}") for t in torque_limit],
    }


_RULE = (
    "the rule of config/robots.py from the torque limit "
    "(rotor inertia 1e-3 s^2, viscous 0.01 s, Coulomb 1.5 % of it)"
)

ROBOTS: dict[str, RobotDefaults] = {
    "kuka_iiwa/model.urdf": RobotDefaults(
        title="KUKA LBR iiwa 14 R820",
        joint_names=[f"lbr_iiwa_joint_{j}" for j in range(1, 8)],
        end_effector_link="lbr_iiwa_link_7",
        actuator={
            "rotor_inertia": [0.2, 0.2, 0.1, 0.1, 0.06, 0.06, 0.06],
            "viscous": [2.47, 10.359, 0.849, 2.210, 0.555, 0.560, 0.560],
            "coulomb": [5.0, 5.0, 2.5, 2.5, 1.5, 0.6, 0.6],
            "torque_limit": [320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0],
        },
        sources={
            "rotor_inertia": "estimate from the paper's wrist Mo (section 2.1), larger motors "
            "proximally (docs/sim-iiwa.md)",
            "viscous": "the paper's identified Co of its 7-axis arm (section 2.1)",
            "coulomb": "about 1.5 % of the torque limit, usual for harmonic-drive joints",
            "torque_limit": "KUKA LBR iiwa 14 R820 data sheet",
        },
    ),
    "franka_panda/panda.urdf": RobotDefaults(
        title="Franka Emika Panda",
        joint_names=[f"panda_joint{j}" for j in range(1, 8)],
        end_effector_link="panda_hand",
        actuator=rule_defaults([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]),
        sources={
            "torque_limit": "Franka's data sheet (tau_max 87 N m on joints 1-4, 12 N m on 5-7; "
            "the URDF's effort agrees)",
            "rotor_inertia": _RULE,
            "viscous": _RULE,
            "coulomb": _RULE,
        },
    ),
    "xarm/xarm6_robot.urdf": RobotDefaults(
        title="UFACTORY xArm6",
        joint_names=[f"joint{j}" for j in range(1, 7)],
        end_effector_link="link6",
        actuator=rule_defaults([50.0, 50.0, 32.0, 32.0, 32.0, 20.0]),
        sources={
            "torque_limit": "the URDF's <limit effort> (pybullet_data's xarm6_robot.urdf)",
            "rotor_inertia": _RULE,
            "viscous": _RULE,
            "coulomb": _RULE,
        },
    ),
}


def known_robot(path: str | Path) -> RobotDefaults | None:
    """The defaults of the model file ``path`` if it is one of :data:`ROBOTS`."""
    posix = Path(path).as_posix()
    for key, robot in ROBOTS.items():
        if posix.endswith(f"pybullet_data/{key}"):
            return robot
    return None


def describe(path: str | Path) -> dict[str, Any]:
    """The defaults and sources of a model, for docs and ``ffotsmc init`` comments."""
    robot = known_robot(path)
    if robot is None:
        return {"title": None, "sources": {k: _RULE for k in ("rotor_inertia", "viscous", "coulomb")}}
    return {"title": robot.title, "sources": robot.sources}
