"""Perturbations of the simulated arms (plants/arm_model.py) against closed forms, on both
engines: link masses scaled by s scale M(q) and G(q) by s (the Newton-Euler terms are
linear in the masses and inertias); a payload m at the end-effector link's centre of
mass adds J_c(q)^T (0, 0, m g) to the gravity torque; an external torque acts on the
joints exactly as the same commanded torque would, but is not reported as applied."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from ffotsmc_cli.config import load_experiment
from ffotsmc_cli.config.builtin import resolve_config
from ffotsmc_cli.config.overrides import parse_overrides
from ffotsmc_cli.plants.base import make_plant

ENGINES = ["sim-iiwa/assembly", "sim-iiwa-mujoco/assembly"]
H = 0.002


def _arm(name: str, *sets: str):  # noqa: ANN202
    exp, _ = load_experiment(resolve_config(name), parse_overrides(list(sets)))
    return exp, make_plant(exp.plant, H)


def _gravity(arm, q: np.ndarray) -> np.ndarray:  # noqa: ANN001
    if hasattr(arm, "bias"):  # MuJoCo: C qd + G at qd = 0
        return arm.bias(q)
    arm.forward_kinematics(np.zeros((1, arm.n_joints)))  # the PyBullet plant's kinematics client
    c, body = arm._fk_client, arm._fk_body
    p.setGravity(0, 0, -9.81, physicsClientId=c)
    zero = [0.0] * arm.n_joints
    return np.array(p.calculateInverseDynamics(body, q.tolist(), zero, zero, physicsClientId=c))


def _q(exp) -> np.ndarray:  # noqa: ANN001
    return np.array(exp.plant.initial_position) + np.array([0.3, -0.2, 0.4, 0.3, -0.5, 0.2, 0.1])


@pytest.mark.parametrize("name", ENGINES)
def test_link_mass_scale_scales_mass_matrix_and_gravity(name: str) -> None:
    exp, base = _arm(name)
    _, heavy = _arm(name, "plant.link_mass_scale=1.7")
    q = _q(exp)
    links = lambda a: a.mass_matrix(q) - np.diag(a.rotor_inertia)  # noqa: E731
    assert np.allclose(links(heavy), 1.7 * links(base), rtol=1e-12, atol=1e-14)
    assert np.allclose(_gravity(heavy, q), 1.7 * _gravity(base, q), rtol=1e-12, atol=1e-12)
    base.close()
    heavy.close()


def test_payload_adds_the_gradient_of_its_potential_energy_on_both_engines() -> None:
    """G gains d(m g z_c)/dq, z_c the height of the end-effector link's centre of mass,
    differentiated numerically (central differences on PyBullet's link state)."""
    m, step = 2.5, 1e-6
    exp, pb = _arm(ENGINES[0])
    q = _q(exp)
    pb.forward_kinematics(np.zeros((1, 7)))
    c, body = pb._fk_client, pb._fk_body

    def z_com(qq: np.ndarray) -> float:
        p.resetJointStatesMultiDof(body, pb._idx, [[v] for v in qq], physicsClientId=c)
        return p.getLinkState(body, pb._ee, computeForwardKinematics=1, physicsClientId=c)[0][2]

    expected = np.array(
        [m * 9.81 * (z_com(q + step * e) - z_com(q - step * e)) / (2 * step) for e in np.eye(7)]
    )
    for name in ENGINES:
        _, base = _arm(name)
        _, loaded = _arm(name, f"plant.payload_kg={m}")
        assert np.allclose(_gravity(loaded, q) - _gravity(base, q), expected, rtol=1e-6, atol=1e-7), name
        assert '"payload_kg": 2.5' in loaded.log_metadata()["actuator"]
        base.close()
        loaded.close()
    pb.close()


@pytest.mark.parametrize("name", ENGINES)
def test_external_torque_moves_the_arm_as_a_commanded_one_but_is_not_applied(name: str) -> None:
    _, a = _arm(name)
    _, b = _arm(name)
    tau = np.array([5.0, -3.0, 2.0, 1.0, 0.5, -0.5, 0.2])
    b.set_external_torque(tau)
    zero = np.zeros(7)
    for _ in range(200):
        ta = a.apply(tau)
        tb = b.apply(zero)
        assert np.array_equal(ta, tau) and np.array_equal(tb, zero)
    qa, va = a.true_state()
    qb, vb = b.true_state()
    assert np.allclose(qa, qb, rtol=0, atol=1e-12) and np.allclose(va, vb, rtol=0, atol=1e-10)
    assert np.max(np.abs(va)) > 0.01  # it moved
    a.close()
    b.close()


def test_a_perturbed_arm_run_completes_and_records_what_was_perturbed(tmp_path) -> None:  # noqa: ANN001
    import json

    from ffotsmc_cli.logs import read_log
    from ffotsmc_cli.run import run_experiment

    exp, text = load_experiment(
        resolve_config(ENGINES[1]),
        parse_overrides(
            [
                "run.duration_s=0.4",
                "plant.payload_kg=1.5",
                "plant.actuator.viscous*=1.5",
                "perturbation.encoder_noise_rad=1e-5",
                'perturbation.external_torque={kind="sine", amplitude=2.0, frequency_hz=1.0}',
            ]
        ),
    )
    res = run_experiment(exp, text, log_path=tmp_path / "r.mcap", progress=False)
    assert res.status == "completed", res.reason
    log = read_log(tmp_path / "r.mcap")
    assert json.loads(log.meta["perturbation"])["encoder_noise_rad"] == [1e-5]
    assert json.loads(log.meta["actuator"])["payload_kg"] == 1.5
