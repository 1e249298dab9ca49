"""The SPO ablation (``[observer] enabled = false``): psi^ held at 0, everything else
by the same equations; checked on the SISO case of eq. (36) from real logs.

For SMCSPO (beta = alpha = r1 = r2 = 1, Table 1) the GL operators of eq. (35) are the
identity and the backward difference, so (18) and (27) have closed forms in the
logged signals:

    s_k = (e_k - e_{k-1}) / h + lambda1 e_k                              (18)
    eta u_k = -(k1 + k2) s_k - lambda1 (e_k - e_{k-1}) / h - psi^_k
              + xdd_d - k3 sgn(s_k)                                       (27)

Both hold with the SPO on (psi^ the observer's estimate) and off (psi^ = 0 in the log).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import PAPER_FIG3, cli

from ffotsmc_cli.logs import read_log

H, LAMBDA1, ETA, K1, K2, K3 = 0.002, 10.0, 10.0, 20.0, 0.35, 0.01


def _run(tmp_path, enabled: bool, variant: str = "SMCSPO"):
    log = tmp_path / f"{variant}-{enabled}.mcap"
    cli(
        "run", str(PAPER_FIG3), "--variant", variant, "--set", "run.duration_s=1.0",
        "--set", f"observer.enabled={'true' if enabled else 'false'}", "--log", str(log), "-q", check_rc=0,
    )  # fmt: skip
    return read_log(log)


def _closed_form_residuals(log) -> tuple[np.ndarray, np.ndarray]:
    d = log.data
    e, s, u, psi = d["e"][:, 0], d["s"][:, 0], d["u"][:, 0], d["psi_hat"][:, 0]
    de = np.diff(e) / H
    s_res = s[1:] - (de + LAMBDA1 * e[1:])
    u_res = ETA * u[1:] - (-(K1 + K2) * s[1:] - LAMBDA1 * de - psi[1:] - K3 * np.sign(s[1:]))
    return s_res, u_res


@pytest.mark.parametrize("enabled", [True, False])
def test_smcspo_follows_18_and_27_with_the_spo_on_and_off(tmp_path, enabled):
    log = _run(tmp_path, enabled)
    s_res, u_res = _closed_form_residuals(log)
    assert np.max(np.abs(s_res)) < 1e-9 * np.max(np.abs(log.data["s"]))
    assert np.max(np.abs(u_res)) < 1e-9 * np.max(np.abs(ETA * log.data["u"]))
    psi = log.data["psi_hat"][:, 0]
    if enabled:
        # d = 10 sin 10t on m = 6.7: psi reaches |d/m| up to 1.49 rad/s^2, and the SPO sees it
        assert np.max(np.abs(psi)) > 1.0
    else:
        assert np.all(psi == 0.0)
        assert "psi_hat held at 0" in log.meta["observer"]


def test_with_the_spo_off_the_observer_still_tracks_position_and_x3_is_eta_x2(tmp_path):
    log = _run(tmp_path, False, "FFOTSMCSPO")
    d = log.data
    x, x1, x2, x3 = d["x"][:, 0], d["x1_hat"][:, 0], d["x2_hat"][:, 0], d["x3_hat"][:, 0]
    assert np.all(x3 == ETA * x2)  # (15) with psi^ = 0, exactly
    # x^1 follows the measured position within the boundary layer eps = 1e-3 rad.
    assert np.max(np.abs(x1 - x)) <= 1e-3
    on = _run(tmp_path, True, "FFOTSMCSPO")
    # Without the perturbation estimate, the disturbance shows in the error.
    mae_off, mae_on = np.mean(np.abs(d["e"])), np.mean(np.abs(on.data["e"]))
    assert mae_off > 2 * mae_on, (mae_off, mae_on)


def test_the_spo_on_is_the_default_to_the_bit(tmp_path):
    on = _run(tmp_path, True, "TSMCSPO")
    log = tmp_path / "default.mcap"
    cli(
        "run",
        str(PAPER_FIG3),
        "--variant",
        "TSMCSPO",
        "--set",
        "run.duration_s=1.0",
        "--log",
        str(log),
        "-q",
        check_rc=0,
    )
    default = read_log(log)
    for name in ("e", "u", "tau", "psi_hat"):
        assert np.array_equal(default.data[name], on.data[name])
    assert "observer" not in default.meta
