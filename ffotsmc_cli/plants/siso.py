"""The plant of the paper's simulation, eq. (36): m x'' + c x' = tau + d, on n joints.

One class serves both of its uses, each with the integrator it needs:

* ``plant.type = "siso"`` (section 4.1, Fig. 3): one joint, a time-varying
  disturbance d(t), integrated with classical RK4 on ``substeps`` equal sub-steps
  per period with tau held (zero-order hold). With the paper's plant the stiffest
  mode is c/m = 358 1/s; at the default 5 sub-steps (0.4 ms) lambda dt = 0.14,
  where RK4's relative local error (lambda dt)^5/120 is 5e-7 per sub-step, far
  below anything the comparison resolves (tests/test_siso.py checks it against an
  independent adaptive integrator). Scalar arithmetic per joint: numpy's per-call
  cost would dominate on one joint.
* the emulated arm ``[plant.emulate.plant] type = "decoupled"``: n joints, a
  constant d (``bias``, a stand-in for gravity), integrated exactly over each
  period (``integrator = "exact"``): with a = c/m, F = (tau + d)/m, E = exp(-a h),

      v+ = E v + (1 - E) F/a,    x+ = x + h F/a + (v - F/a)(1 - E)/a,

  and the limits a -> 0 for a frictionless joint; vectorised over the joints,
  because in-process the emulator shares the interpreter with the control loop.

No limit acts on tau: :meth:`SisoPlant.apply` returns it unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ffotsmc_cli.plants.base import EXTERNAL_TORQUE, UNQUANTISED_COUNTS_PER_REV, Plant, StartPosition


def sine(amplitude: float, frequency_rad_s: float, phase_rad: float = 0.0) -> Callable[[float], float]:
    return lambda t: amplitude * math.sin(frequency_rad_s * t + phase_rad)


def constant(value: float) -> Callable[[float], float]:
    return lambda t: value


def step(value: float, time_s: float) -> Callable[[float], float]:
    return lambda t: value if t >= time_s else 0.0


def none() -> Callable[[float], float]:
    return lambda t: 0.0


def disturbance_from_config(d: Any) -> Callable[[float], float]:
    """d(t) of a ``[plant.disturbance]`` table (kind = sine | constant | step | none)."""
    if d.kind == "sine":
        return sine(d.amplitude, d.frequency_rad_s, d.phase_rad)
    if d.kind == "constant":
        return constant(d.value)
    if d.kind == "step":
        return step(d.value, d.time_s)
    return none()


def _per_joint(v: float | Sequence[float], n: int) -> NDArray[np.float64]:
    a = np.atleast_1d(np.asarray(v, dtype=float))
    return np.full(n, a[0]) if a.size == 1 else a.copy()


class SisoPlant(Plant):
    """Eq. (36) on n independent joints (see the module docstring)."""

    capabilities = frozenset({EXTERNAL_TORQUE})

    def __init__(
        self,
        m: float | Sequence[float],
        c: float | Sequence[float],
        h: float,
        disturbance: Callable[[float], float] | None = None,
        x0: float | Sequence[float] = 0.0,
        v0: float | Sequence[float] = 0.0,
        substeps: int = 5,
        *,
        n_joints: int = 1,
        bias: float | Sequence[float] = 0.0,
        integrator: Literal["rk4", "exact"] = "rk4",
    ) -> None:
        n = n_joints
        self.n_joints = n
        self.joint_names = [f"joint{j + 1}" for j in range(n)]
        self.revolute = [True] * n
        self.h = float(h)
        m_, c_ = _per_joint(m, n), _per_joint(c, n)
        if not (m_ > 0).all():
            raise ValueError(f"m must be > 0, got {m}")
        if integrator == "exact" and disturbance is not None:
            raise ValueError("the exact integrator holds d constant: give bias, not a d(t)")
        self.integrator = integrator
        self.m, self.c = m_, c_
        self.d = disturbance or none()
        self.bias = _per_joint(bias, n)
        #: External torque (N m) held over the period: ``set_external_torque``.
        self.external = np.zeros(n)
        self.substeps = int(substeps)
        self.x = _per_joint(x0, n)
        self.v = _per_joint(v0, n)
        self.t = 0.0
        self._k = 0
        if integrator == "exact":
            a = c_ / m_
            small = a * h < 1e-9
            # exp per joint by the C library (np.exp's AVX-512 form rounds differently)
            e = np.array([math.exp(v) for v in (-a * h).tolist()])
            safe_a = np.where(small, 1.0, a)
            # v+ = E v + G F,  x+ = x + P v + Q F  (exact, per joint)
            self._E = e
            self._G = np.where(small, h, (1 - e) / safe_a)
            self._P = self._G
            self._Q = np.where(small, h * h / 2, (h - (1 - e) / safe_a) / safe_a)

    @classmethod
    def from_config(cls, cfg: Any, h: float) -> SisoPlant:
        dist = disturbance_from_config(cfg.disturbance)
        return cls(cfg.m, cfg.c, h, dist, cfg.x0, cfg.v0, cfg.substeps)

    @classmethod
    def start_position(cls, cfg: Any) -> StartPosition:
        """``plant.x0`` of eq. (36), known to one count of an encoder of
        :data:`UNQUANTISED_COUNTS_PER_REV` counts (the plant itself measures exactly)."""
        return StartPosition("plant.x0", [float(cfg.x0)], [2.0 * math.pi / UNQUANTISED_COUNTS_PER_REV], True)

    @classmethod
    def decoupled(cls, cfg: Any, n: int, h: float) -> SisoPlant:
        """The emulated arm's stand-in, ``[plant.emulate.plant] type = "decoupled"``."""
        return cls(cfg.m, cfg.c, h, x0=cfg.x0, n_joints=n, bias=cfg.bias, integrator="exact")

    def measure(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return self.x.copy(), self.v.copy()

    def set_external_torque(self, tau_ext: NDArray[np.float64]) -> None:
        self.external[:] = tau_ext

    def disturbance_now(self) -> float:
        return self.d(self.t)

    def apply(self, tau: NDArray[np.float64]) -> NDArray[np.float64]:
        if self.integrator == "exact":
            f = (tau + self.bias + self.external) / self.m
            self.x = self.x + self._P * self.v + self._Q * f
            self.v = self._E * self.v + self._G * f
        else:
            for j in range(self.n_joints):
                self._rk4(j, float(tau[j]))
        # Time from the sample counter, not accumulated sums, so it does not drift.
        self._k += 1
        self.t = self._k * self.h
        return tau

    def _rk4(self, j: int, tau0: float) -> None:
        m, c, d = float(self.m[j]), float(self.c[j]), self.d
        bias = float(self.bias[j]) + float(self.external[j])
        dt = self.h / self.substeps
        x, v, t = float(self.x[j]), float(self.v[j]), self.t

        def acc(t: float, v: float) -> float:
            return (tau0 + d(t) + bias - c * v) / m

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
        self.x[j], self.v[j] = x, v
