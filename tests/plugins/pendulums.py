"""A plant from outside ffotsmc, for the plug-in test: n pendulums on a planar chain.

Each joint j is a pendulum m l^2 q'' + b q' + m g l sin(q) = tau (the joints do
not interact; the end effector is the tip of the planar chain q1, q1 + q2, ...).
Integrated with semi-implicit Euler on ``substeps`` sub-steps per period. The
plant clips tau to ``torque_limit`` and says so through what ``apply`` returns.
It uses only the public plant interface of ``ffotsmc_cli.plants.base``.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ffotsmc_cli.plants.base import KINEMATICS, Plant

G = 9.81


class PendulumsConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    type: str
    n_joints: int = Field(2, ge=1, le=7)
    mass_kg: float = Field(1.0, gt=0)
    length_m: float = Field(0.5, gt=0)
    damping: float = Field(0.2, ge=0)
    torque_limit: float = Field(50.0, gt=0)
    substeps: int = Field(4, ge=1)


class Pendulums(Plant):
    capabilities = frozenset({KINEMATICS})
    config_model = PendulumsConfig

    def __init__(self, cfg: PendulumsConfig, h: float) -> None:
        n = cfg.n_joints
        self.n_joints, self.h = n, h
        self.joint_names = [f"pendulum{j + 1}" for j in range(n)]
        self.revolute = [True] * n
        self.cfg = cfg
        self.inertia = cfg.mass_kg * cfg.length_m**2
        self.torque_limit = np.full(n, cfg.torque_limit)
        self.q = np.zeros(n)
        self.v = np.zeros(n)
        self.connected = False

    @classmethod
    def from_config(cls, cfg: PendulumsConfig, h: float) -> Pendulums:
        return cls(cfg, h)

    def connect(self) -> None:
        self.connected = True

    def measure(self):  # noqa: ANN201
        return self.q.copy(), self.v.copy()

    def apply(self, tau):  # noqa: ANN001, ANN201
        c = self.cfg
        tau = np.clip(tau, -self.torque_limit, self.torque_limit)
        dt = self.h / c.substeps
        for _ in range(c.substeps):
            acc = (tau - c.damping * self.v - c.mass_kg * G * c.length_m * np.sin(self.q)) / self.inertia
            self.v = self.v + dt * acc
            self.q = self.q + dt * self.v
        return tau

    def forward_kinematics(self, q):  # noqa: ANN001, ANN201
        angles = np.cumsum(np.atleast_2d(q), axis=1)
        ell = self.cfg.length_m
        x = ell * np.sin(angles).sum(axis=1)
        z = -ell * np.cos(angles).sum(axis=1)
        return np.stack([x, np.zeros_like(x), z], axis=1)

    def end_effector(self):  # noqa: ANN201
        return self.forward_kinematics(self.q)[0]
