"""[perturbation] (plants/perturbed.py) against closed forms: noise statistics, the
delay, and the SISO plant's response to an external torque (eq. (36) with tau = 0)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ffotsmc_cli.config import ConfigError
from ffotsmc_cli.config.perturbation import PerturbationConfig
from ffotsmc_cli.plants.perturbed import ExternalTorque, PerturbedPlant, perturbed
from ffotsmc_cli.plants.siso import SisoPlant

H = 0.002


def _plant(**kw: float) -> SisoPlant:
    return SisoPlant(
        m=kw.get("m", 6.7), c=kw.get("c", 2400.0), h=H, x0=kw.get("x0", 0.0), v0=kw.get("v0", 0.0)
    )


def test_nothing_perturbed_is_the_plant_itself() -> None:
    p = _plant()
    assert perturbed(p, PerturbationConfig()) is p


def test_encoder_noise_has_the_configured_std_and_is_seeded() -> None:
    cfg = PerturbationConfig(seed=7, encoder_noise_rad=[1e-3], velocity_noise_rad_s=[0.05])
    pp = PerturbedPlant(_plant(x0=0.3), cfg)
    xs = np.array([pp.measure()[0][0] for _ in range(20000)]) - 0.3
    vs = np.array([pp.measure()[1][0] for _ in range(20000)])
    # std of 20000 normal draws: relative standard error 1/sqrt(2 N) = 0.5 %
    assert np.std(xs) == pytest.approx(1e-3, rel=0.03)
    assert np.std(vs) == pytest.approx(0.05, rel=0.03)
    assert abs(np.mean(xs)) < 4 * 1e-3 / math.sqrt(20000)
    again = PerturbedPlant(_plant(x0=0.3), cfg)
    assert again.measure()[0][0] == PerturbedPlant(_plant(x0=0.3), cfg).measure()[0][0]


def test_delay_returns_the_state_of_d_periods_ago() -> None:
    d = 3
    true, seen = _plant(v0=1.0), PerturbedPlant(_plant(v0=1.0), PerturbationConfig(delay_samples=d))
    history = []
    for k in range(20):
        history.append(true.measure()[0][0])
        x_seen = seen.measure()[0][0]
        assert x_seen == history[max(0, k - d)]
        true.apply(np.zeros(1))
        seen.apply(np.zeros(1))


def test_step_torque_gives_the_first_order_velocity_response() -> None:
    """m v' + c v = F (eq. (36), tau = 0, d = F): v(t) = F/c (1 - exp(-c t / m))."""
    m, c, F = 6.7, 24.0, 5.0  # a slow joint, so RK4's error is far below the tolerance
    cfg = PerturbationConfig.model_validate({"external_torque": {"kind": "step", "value": F}})
    pp = PerturbedPlant(_plant(m=m, c=c), cfg)
    pp.connect()
    for _ in range(500):
        pp.measure()
        tau = pp.apply(np.zeros(1))
        assert tau[0] == 0.0  # the applied torque is the actuator's alone
    t = 500 * H
    assert pp.measure()[1][0] == pytest.approx(F / c * (1 - math.exp(-c * t / m)), rel=1e-9)


def test_random_torque_std_and_band() -> None:
    cfg = PerturbationConfig.model_validate(
        {"external_torque": {"kind": "random", "std": 2.0, "bandwidth_hz": 5.0}}
    ).external_torque
    gen = ExternalTorque(cfg, 1, H, np.random.default_rng(1))
    y = np.array([gen.at(k)[0] for k in range(100_000)])
    assert np.std(y[1000:]) == pytest.approx(2.0, rel=0.1)  # ~200 s at 5 Hz: ~1000 independent samples
    spec = np.abs(np.fft.rfft(y)) ** 2
    f = np.fft.rfftfreq(y.size, H)
    # a second-order low-pass at 5 Hz: above 50 Hz the power is < 1e-3 of the total
    assert spec[f > 50].sum() < 1e-3 * spec.sum()


def test_external_torque_needs_a_plant_that_takes_it() -> None:
    from ffotsmc_cli.plants.base import Plant

    class Rigid(Plant):
        n_joints, joint_names, revolute, h = 1, ["j"], [True], H

        @classmethod
        def from_config(cls, cfg, h):  # noqa: ANN001, ANN206
            return cls()

        def measure(self):  # noqa: ANN202
            return np.zeros(1), np.zeros(1)

        def apply(self, tau):  # noqa: ANN001, ANN202
            return tau

    cfg = PerturbationConfig.model_validate(
        {"external_torque": {"kind": "sine", "amplitude": 1, "frequency_hz": 1}}
    )
    with pytest.raises(ConfigError, match="takes no external torque"):
        PerturbedPlant(Rigid(), cfg)


def test_seeded_perturbed_runs_repeat_exactly(tmp_path) -> None:  # noqa: ANN001
    from ffotsmc_cli.config import load_experiment
    from ffotsmc_cli.config.builtin import resolve_config
    from ffotsmc_cli.config.overrides import parse_overrides
    from ffotsmc_cli.run import run_experiment

    sets = parse_overrides(
        [
            "run.duration_s=0.4",
            "perturbation.seed=11",
            "perturbation.encoder_noise_rad=1e-5",
            'perturbation.external_torque={kind="random", std=5, bandwidth_hz=20}',
        ]
    )
    exp, text = load_experiment(resolve_config("siso/paper-fig3"), sets)
    a = run_experiment(exp, text, log_path=tmp_path / "a.mcap", progress=False)
    b = run_experiment(exp, text, log_path=tmp_path / "b.mcap", progress=False)
    exp2, text2 = load_experiment(
        resolve_config("siso/paper-fig3"), [*sets, *parse_overrides(["perturbation.seed=12"])]
    )
    c = run_experiment(exp2, text2, log_path=tmp_path / "c.mcap", progress=False)
    assert a.status == b.status == c.status == "completed"
    assert a.mae == b.mae
    assert a.mae != c.mae
