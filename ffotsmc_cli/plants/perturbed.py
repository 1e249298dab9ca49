"""A simulated plant seen through the ``[perturbation]`` the controller is not told about.

:class:`PerturbedPlant` wraps any lock-step plant and changes only the signals
between it and the controller, so one implementation serves every engine:

* measured position and velocity get white Gaussian noise (``encoder_noise_rad``,
  ``velocity_noise_rad_s``, standard deviations per joint);
* the measurement is delayed by ``delay_samples`` further periods (before the
  first tick has been delayed, the initial state is repeated, as a sensor that
  has been reading a resting arm);
* an external torque tau_ext(t) (sine, step, or band-limited random) acts on
  the joints through :meth:`Plant.set_external_torque`, outside the actuator's
  torque limit, held over each period (zero-order hold, like the controller's
  own torque). The applied torque returned to the loop, and so to the SPO (16)
  and the log, is the actuator's alone: the disturbance is what the observer
  has to estimate.

What the log records as x and xdot is what the controller saw (noisy, delayed),
as on hardware; the end effector comes from the true state.

Every random number comes from ``numpy.random.default_rng`` seeded with
``perturbation.seed``: the noise and the random torque use separate streams
(``SeedSequence.spawn``), so a paired sweep gives every variant the same draws.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ffotsmc_cli.config.perturbation import PerturbationConfig
from ffotsmc_cli.config.types import ConfigError, per_joint
from ffotsmc_cli.plants.base import EXTERNAL_TORQUE, Plant


class ExternalTorque:
    """tau_ext at tick k (t = k h), per joint, from a ``[perturbation.external_torque]`` table."""

    def __init__(self, cfg: Any, n: int, h: float, rng: np.random.Generator) -> None:
        self.kind, self.h, self.n = cfg.kind, h, n
        if self.kind == "sine":
            self.amp = np.array(per_joint(cfg.amplitude, n))
            self.w, self.phase = 2 * math.pi * cfg.frequency_hz, cfg.phase_rad
        elif self.kind == "step":
            self.value = np.array(per_joint(cfg.value, n))
            self.k_on = math.ceil(cfg.time_s / h - 1e-9)
        elif self.kind == "random":
            from scipy.signal import butter, sosfilt

            fs = 1.0 / h
            if cfg.bandwidth_hz >= fs / 2:
                raise ConfigError(
                    f"perturbation.external_torque.bandwidth_hz: must be below the Nyquist "
                    f"frequency {fs / 2:g} Hz, given {cfg.bandwidth_hz}"
                )
            self.sos = butter(2, cfg.bandwidth_hz, fs=fs, output="sos")
            # Unit-variance white noise through the filter has variance sum(h_k^2):
            # scale the input so the output has the configured standard deviation.
            impulse = np.zeros(int(20 * fs / cfg.bandwidth_hz) + 64)
            impulse[0] = 1.0
            gain = math.sqrt(float(np.sum(sosfilt(self.sos, impulse) ** 2)))
            self.std = np.array(per_joint(cfg.std, n)) / gain
            self.rng = rng
            self.zi = np.zeros((self.sos.shape[0], 2, n))
            self._sosfilt = sosfilt

    def at(self, k: int) -> NDArray[np.float64]:
        if self.kind == "sine":
            return self.amp * math.sin(self.w * k * self.h + self.phase)
        if self.kind == "step":
            return self.value if k >= self.k_on else np.zeros(self.n)
        if self.kind == "random":
            w = self.rng.standard_normal(self.n) * self.std
            y, self.zi = self._sosfilt(self.sos, w[None, :], axis=0, zi=self.zi)
            return y[0]
        return np.zeros(self.n)


class PerturbedPlant(Plant):
    """``inner`` with the perturbations of ``cfg`` (module docstring)."""

    def __init__(self, inner: Plant, cfg: PerturbationConfig) -> None:
        n = inner.n_joints
        self.inner, self.cfg = inner, cfg
        self.clock = inner.clock  # type: ignore[misc]
        self.capabilities = inner.capabilities  # type: ignore[misc]
        self.n_joints, self.joint_names, self.revolute, self.h = n, inner.joint_names, inner.revolute, inner.h
        self.torque_limit, self.delay_samples = inner.torque_limit, inner.delay_samples
        self.torque_weight = inner.torque_weight
        noise_seq, torque_seq = np.random.SeedSequence(cfg.seed).spawn(2)
        self._rng = np.random.default_rng(noise_seq)
        self._pos_std = np.array(per_joint(cfg.encoder_noise_rad, n))
        self._vel_std = np.array(per_joint(cfg.velocity_noise_rad_s, n))
        self._noisy = bool(self._pos_std.any() or self._vel_std.any())
        self._torque = None
        if cfg.external_torque.kind != "none":
            if EXTERNAL_TORQUE not in inner.capabilities:
                raise ConfigError(
                    f"perturbation.external_torque: plant {type(inner).__name__} takes no external torque"
                )
            self._torque = ExternalTorque(cfg.external_torque, n, inner.h, np.random.default_rng(torque_seq))
        self._delay: deque[tuple[NDArray[np.float64], NDArray[np.float64]]] = deque(
            maxlen=cfg.delay_samples + 1
        )
        self._k = 0

    @classmethod
    def from_config(cls, cfg: Any, h: float) -> Plant:  # pragma: no cover - built by wrapping
        raise TypeError("PerturbedPlant wraps a plant: PerturbedPlant(plant, perturbation)")

    def connect(self) -> None:
        self.inner.connect()
        if self._torque is not None:
            self.inner.set_external_torque(self._torque.at(0))

    def measure(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        x, v = self.inner.measure()
        x, v = x.copy(), v.copy()
        if self.cfg.delay_samples:
            if not self._delay:  # the initial state, repeated until the delay has filled
                self._delay.extend([(x, v)] * self.cfg.delay_samples)
            self._delay.append((x, v))
            x, v = self._delay[0]
            x, v = x.copy(), v.copy()
        if self._noisy:
            x += self._rng.standard_normal(self.n_joints) * self._pos_std
            v += self._rng.standard_normal(self.n_joints) * self._vel_std
        return x, v

    def apply(self, tau: NDArray[np.float64]) -> NDArray[np.float64]:
        applied = self.inner.apply(tau)
        self._next_period()
        return applied

    def actuate(self, tau: NDArray[np.float64]) -> NDArray[np.float64]:
        """:meth:`apply` in two halves around the engine's period, as the simulated
        arms have it (``plants/arm_model.py``)."""
        return self.inner.actuate(tau)

    def sampled(self, q: NDArray[np.float64], ee: NDArray[np.float64]) -> None:
        self.inner.sampled(q, ee)
        self._next_period()

    def _next_period(self) -> None:
        self._k += 1
        if self._torque is not None:
            self.inner.set_external_torque(self._torque.at(self._k))

    def close(self) -> None:
        self.inner.close()

    def forward_kinematics(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        return self.inner.forward_kinematics(q)

    def end_effector(self) -> NDArray[np.float64] | None:
        return self.inner.end_effector()

    def joint_limits(self) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        return self.inner.joint_limits()

    def log_metadata(self) -> dict[str, str]:
        meta = dict(self.inner.log_metadata())
        meta["perturbation"] = self.cfg.model_dump_json()
        return meta

    def __getattr__(self, name: str) -> Any:  # plant-specific attributes (e.g. the SISO m, c)
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)


def perturbed(plant: Plant, cfg: PerturbationConfig) -> Plant:
    """``plant`` itself when nothing is perturbed (bit-identical runs), else the wrapper."""
    if not cfg.active:
        return plant
    if plant.clock != "lockstep":
        raise ConfigError("perturbation: only for simulated plants; a real arm brings its own")
    return PerturbedPlant(plant, cfg)
