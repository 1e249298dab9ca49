"""The SISO plant of eq. (36) against an independent adaptive integrator."""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from ffotsmc_cli.plants.siso import SisoPlant, constant, sine, step

M, C, H = 6.7, 2400.0, 0.002


def test_plant_matches_solve_ivp_under_held_torque_and_sine_disturbance():
    plant = SisoPlant(M, C, H, sine(10.0, 10.0), x0=0.01, v0=-0.2)
    taus = 5.0 * np.sin(np.arange(500) * 0.05)  # a varying, held torque
    xs = []
    for tau in taus:
        plant.apply(np.array([tau]))
        xs.append(plant.measure())
    y = np.array([0.01, -0.2])
    ref = []
    for k, tau in enumerate(taus):
        sol = solve_ivp(
            lambda t, s: [s[1], (tau + 10 * np.sin(10 * t) - C * s[1]) / M],
            (k * H, (k + 1) * H),
            y,
            rtol=1e-12,
            atol=1e-14,
            method="DOP853",
        )
        y = sol.y[:, -1]
        ref.append(y.copy())
    got = np.array([[x[0], v[0]] for x, v in xs])
    ref = np.array(ref)
    # RK4 on 5 sub-steps of 0.4 ms (lambda dt = 0.14): measured max deviation
    # 2e-10 rad and 4e-8 rad/s over 1 s, i.e. < 1e-6 of the state's own scale.
    np.testing.assert_allclose(got[:, 0], ref[:, 0], atol=1e-9)
    np.testing.assert_allclose(got[:, 1], ref[:, 1], atol=1e-6)


def test_steady_state_velocity_under_constant_input_is_tau_over_c():
    plant = SisoPlant(M, C, H, constant(12.0))
    for _ in range(200):  # 0.4 s = 140 time constants m/c
        plant.apply(np.array([36.0]))
    x, v = plant.measure()
    assert abs(v[0] - 48.0 / C) < 1e-12


def test_step_disturbance_starts_at_its_time():
    plant = SisoPlant(M, C, H, step(5.0, 0.01))
    for _ in range(5):  # t < 0.01 s
        plant.apply(np.zeros(1))
    assert plant.measure()[1][0] == 0.0
    for _ in range(5):
        plant.apply(np.zeros(1))
    assert plant.measure()[1][0] > 0.0
