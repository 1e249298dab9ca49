"""From a validated config to live objects: plant, trajectory, controller.

The only module that knows both the config models and the runtime classes.
"""

from __future__ import annotations

import numpy as np

import ffotsmc_cli.config as C
from ffotsmc_cli.plants.base import Backend
from ffotsmc_cli.control.controller import Gains, SlidingModeController, canonical_variant
from ffotsmc_cli.control.observer import SPOGains
from ffotsmc_cli.control.trajectory import ConstantReference, SineReference, Trajectory


def make_backend(exp: C.Experiment) -> Backend:
    h = exp.run.sample_time_s
    plant = exp.plant
    if isinstance(plant, C.SisoPlantConfig):
        from ffotsmc_cli.plants import siso as siso

        d = plant.disturbance
        if isinstance(d, C.SineDisturbance):
            dist = siso.sine(d.amplitude, d.frequency_rad_s, d.phase_rad)
        elif isinstance(d, C.ConstantDisturbance):
            dist = siso.constant(d.value)
        elif isinstance(d, C.StepDisturbance):
            dist = siso.step(d.value, d.time_s)
        else:
            dist = siso.none()
        return siso.SisoPlant(plant.m, plant.c, h, dist, plant.x0, plant.v0, plant.substeps)
    if isinstance(plant, C.PyBulletPlantConfig):
        from ffotsmc_cli.plants import pybullet as pybullet_sim

        return pybullet_sim.from_config(plant, h)
    raise C.ConfigError(
        f"plant.type: {plant.type!r} is a hardware plant, run by the real-time loop, not in lock-step"
    )


def make_trajectory(exp: C.Experiment) -> Trajectory:
    n = exp.n_joints
    tr = exp.trajectory
    if isinstance(tr, C.ConstantTrajectory):
        return ConstantReference(np.array(C.per_joint(tr.position, n)))
    if isinstance(tr, C.SineTrajectory):
        return SineReference(
            C.per_joint(tr.amplitude, n), C.per_joint(tr.frequency_hz, n), C.per_joint(tr.offset, n)
        )
    import ffotsmc_cli.control.trajectory as T

    return T.from_config(tr, n)


def make_gains(exp: C.Experiment) -> Gains:
    c, n = exp.controller, exp.n_joints
    return Gains(
        lambda1=np.array(C.per_joint(c.lambda1, n)),
        eta=np.array(C.per_joint(c.eta, n)),
        k1=np.array(C.per_joint(c.k1, n)),
        k2=np.array(C.per_joint(c.k2, n)),
        k3=np.array(C.per_joint(c.k3, n)),
        mo=np.array(C.per_joint(c.Mo, n)),
        co=np.array(C.per_joint(c.Co, n)),
        torque_limit=np.array(C.per_joint(c.torque_limit, n, default=np.inf)),
    )


def make_spo_gains(exp: C.Experiment, eta: np.ndarray) -> SPOGains:
    o, n = exp.observer, exp.n_joints
    return SPOGains.design(
        eta,
        eps=C.per_joint(o.eps, n),
        g1=None if o.g1 is None else C.per_joint(o.g1, n),
        g2=None if o.g2 is None else C.per_joint(o.g2, n),
    )


def make_controller(exp: C.Experiment, variant: str | None = None) -> SlidingModeController:
    variant = canonical_variant(variant or exp.controller.variant)
    gains = make_gains(exp)
    orders = exp.controller.orders_for(variant)
    try:
        return SlidingModeController(
            orders,
            gains,
            exp.run.sample_time_s,
            spo=make_spo_gains(exp, gains.eta),
            memory=exp.controller.memory,
        )
    except ValueError as exc:
        raise C.ConfigError(f"controller: {exc}") from None


def duration_s(exp: C.Experiment, trajectory: Trajectory) -> float:
    if exp.run.duration_s is not None:
        return exp.run.duration_s
    if trajectory.duration_s is not None:
        return trajectory.duration_s
    return 5.0
