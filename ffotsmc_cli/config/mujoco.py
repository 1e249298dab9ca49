"""Config model of ``[plant] type = "mujoco"``: the simulated URDF arm in MuJoCo.

The robot, its start, gravity, the sub-steps and ``[plant.actuator]`` are the
keys of :class:`~ffotsmc_cli.config.pybullet.UrdfArmConfig`, with the same
meaning and defaults as for PyBullet, so one table runs on either engine by its
``type``. Only MuJoCo's own solver settings are added here (docs/config.md).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from ffotsmc_cli.config.pybullet import UrdfArmConfig


class MuJoCoPlantConfig(UrdfArmConfig):
    """[plant] type = "mujoco": a URDF arm in MuJoCo, torque-controlled at h."""

    type: Literal["mujoco"]
    #: implicitfast: viscous friction at the end-of-step velocity, Coriolis terms
    #: explicit -- the discrete scheme the PyBullet plant emulates (bit-identical
    #: to "euler" for this arm, which has no other velocity-dependent forces).
    #: "implicit" also linearises the Coriolis terms; "rk4" (MuJoCo's names)
    #: is fourth order, more accurate without Coulomb friction.
    integrator: Literal["implicitfast", "euler", "implicit", "rk4"] = "implicitfast"
    #: How the Coulomb friction rows (``dof_frictionloss``) are solved. "hard":
    #: solref = (2 dt, 1), solimp = 0.9999, a sticking joint is stopped within one
    #: physics step by a force bounded by Fc (the PyBullet plant's rule, but
    #: solved for all joints together). "soft": MuJoCo's defaults (a sticking
    #: joint creeps with a time constant of about 10 ms).
    frictionloss: Literal["hard", "soft"] = "hard"
    #: Maximum iterations of MuJoCo's constraint solver per physics step
    #: (``opt.iterations``; Newton, which needs 1-4 for the friction rows).
    solver_iterations: int = Field(100, ge=1, le=10_000)
    #: Tolerance of the constraint solver (``opt.tolerance``, relative cost decrease).
    solver_tolerance: float = Field(1e-8, ge=0, le=1)
