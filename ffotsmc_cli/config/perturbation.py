"""[perturbation]: what the plant does that the controller is not told about.

These act on the signals between controller and plant, the same way for every
simulated plant (``plants/perturbed.py``): encoder noise, an extra measurement
delay, and an external torque disturbance at the joints. The physical
parameters of the true plant are the plant's own keys, which the controller's
``Mo``/``Co`` do not follow: ``plant.m``, ``plant.c``, ``plant.x0``, ``plant.v0`` and
``plant.disturbance`` on the SISO plant; rotor inertia, friction, payload and
link-mass scale on the simulated arms (docs/config.md). Everything random is
drawn from ``seed``, so a perturbed run is reproducible and a sweep can give
every variant the same draw (paired runs).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from ffotsmc_cli.config.types import FloatList, NonNegativeList, _Model


class NoExternalTorque(_Model):
    kind: Literal["none"]


class SineExternalTorque(_Model):
    """tau_ext = amplitude sin(2 pi f t + phase), per joint."""

    kind: Literal["sine"]
    amplitude: FloatList = Field(description="N m, per joint or one for all")
    frequency_hz: float = Field(gt=0, le=1e4)
    phase_rad: float = 0.0


class StepExternalTorque(_Model):
    """tau_ext = value for t >= time_s, else 0."""

    kind: Literal["step"]
    value: FloatList = Field(description="N m, per joint or one for all")
    time_s: float = Field(0.0, ge=0)


class RandomExternalTorque(_Model):
    """Band-limited Gaussian noise: white noise of standard deviation ``std`` through
    a second-order Butterworth low-pass at ``bandwidth_hz`` (scaled back to ``std``)."""

    kind: Literal["random"]
    std: NonNegativeList = Field(description="N m, per joint or one for all")
    bandwidth_hz: float = Field(gt=0, le=1e4)


ExternalTorque = Annotated[
    NoExternalTorque | SineExternalTorque | StepExternalTorque | RandomExternalTorque,
    Field(discriminator="kind"),
]


class PerturbationConfig(_Model):
    """[perturbation] (all default to "none"); units in docs/config.md."""

    #: Seed of every random draw below (noise, random torque).
    seed: int = Field(0, ge=0, lt=2**63)
    #: Standard deviation of white noise added to the measured position, rad (per joint or one).
    encoder_noise_rad: NonNegativeList = Field(default_factory=lambda: [0.0])
    #: Standard deviation of white noise added to the measured velocity, rad/s.
    velocity_noise_rad_s: NonNegativeList = Field(default_factory=lambda: [0.0])
    #: Extra measurement delay in control periods (on top of the plant's own).
    delay_samples: int = Field(0, ge=0, le=1000)
    #: External torque at the joints, unknown to the controller.
    external_torque: ExternalTorque = Field(default_factory=lambda: NoExternalTorque(kind="none"))

    @property
    def active(self) -> bool:
        return (
            any(self.encoder_noise_rad)
            or any(self.velocity_noise_rad_s)
            or self.delay_samples > 0
            or self.external_torque.kind != "none"
        )
