"""The SISO plant of the paper's simulation, eq. (36): m x'' + c x' = tau + d(t).

tau is held constant over each control period (zero-order hold) and the plant is
integrated with classical RK4 on ``substeps`` equal sub-steps per period. With
the paper's plant the stiffest mode is c/m = 358 1/s; at the default 5 sub-steps
(0.4 ms) that is lambda dt = 0.14, where RK4's relative local error
(lambda dt)^5/120 is 5e-7 per sub-step, far below anything the controller
comparison resolves (tests/test_siso.py checks the plant against an independent
adaptive integrator).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray


def sine(amplitude: float, frequency_rad_s: float, phase_rad: float = 0.0) -> Callable[[float], float]:
    return lambda t: amplitude * math.sin(frequency_rad_s * t + phase_rad)


def constant(value: float) -> Callable[[float], float]:
    return lambda t: value


def step(value: float, time_s: float) -> Callable[[float], float]:
    return lambda t: value if t >= time_s else 0.0


def none() -> Callable[[float], float]:
    return lambda t: 0.0


class SisoPlant:
    """Eq. (36) as a backend (see :class:`ffotsmc_cli.backends.Backend`)."""

    n_joints = 1
    joint_names = ["joint1"]
    revolute = [True]

    def __init__(
        self,
        m: float,
        c: float,
        h: float,
        disturbance: Callable[[float], float],
        x0: float = 0.0,
        v0: float = 0.0,
        substeps: int = 5,
    ) -> None:
        if not m > 0:
            raise ValueError(f"m must be > 0, got {m}")
        self.m, self.c, self.h = float(m), float(c), float(h)
        self.d = disturbance
        self.substeps = int(substeps)
        self.t = 0.0
        self.x = float(x0)
        self.v = float(v0)
        self._k = 0

    def measure(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return np.array([self.x]), np.array([self.v])

    def disturbance_now(self) -> float:
        return self.d(self.t)

    def apply(self, tau: NDArray[np.float64]) -> None:
        tau0 = float(tau[0])
        m, c, d = self.m, self.c, self.d
        dt = self.h / self.substeps
        x, v, t = self.x, self.v, self.t

        def acc(t: float, v: float) -> float:
            return (tau0 + d(t) - c * v) / m

        for _ in range(self.substeps):
            a1 = acc(t, v)
            v2 = v + 0.5 * dt * a1
            a2 = acc(t + 0.5 * dt, v2)
            v3 = v + 0.5 * dt * a2
            a3 = acc(t + 0.5 * dt, v3)
            v4 = v + dt * a3
            a4 = acc(t + dt, v4)
            x += dt * (v + 2 * v2 + 2 * v3 + v4) / 6.0
            v += dt * (a1 + 2 * a2 + 2 * a3 + a4) / 6.0
            t += dt
        self.x, self.v = x, v
        # Time from the sample counter, not accumulated sums, so it does not drift.
        self._k += 1
        self.t = self._k * self.h

    def end_effector(self) -> None:
        return None

    def close(self) -> None:
        pass
