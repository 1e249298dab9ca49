"""The MuJoCo plant against the PyBullet plant, and through the whole tool.

Real MuJoCo and real PyBullet throughout, on the same URDF (pybullet_data's iiwa).
The two engines share the drive and sensor model (``plants/arm_model.py``); what
is compared here is the physics: M(q) and gravity, and the joint trajectory under
one open-loop torque sequence. Then the MuJoCo config runs end to end: all five
variants, its log read back with PyBullet's rows, Rerun replay.
"""

from __future__ import annotations

import json
import math
import re
import tomllib

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import ROOT
from test_pybullet import Reference
from ffotsmc_cli.cli import app
from ffotsmc_cli.config import ConfigError, load_experiment, parse_experiment
from ffotsmc_cli.config.pybullet import DEFAULT_URDF, resolve_urdf
from ffotsmc_cli.logs import read_log
from ffotsmc_cli.plants.mujoco import MuJoCoArm, mjcf_text
from ffotsmc_cli.plants.pybullet import PyBulletArm
from ffotsmc_cli.run import run_experiment
from ffotsmc_cli.run.setup import make_lockstep_plant

URDF = resolve_urdf(DEFAULT_URDF)
PB_CONFIG = ROOT / "configs" / "sim-iiwa" / "assembly.toml"
MJ_CONFIG = ROOT / "configs" / "sim-iiwa-mujoco" / "assembly.toml"
JA = [0.2, 0.2, 0.1, 0.1, 0.06, 0.06, 0.06]
CV = [2.47, 10.359, 0.849, 2.21, 0.555, 0.56, 0.56]
FC = [5.0, 5.0, 2.5, 2.5, 1.5, 0.6, 0.6]
#: The shipped start pose (sim-iiwa/assembly.toml), rad.
Q0 = np.radians([0.0, 20.0, 0.0, -80.0, 0.0, 80.0, 0.0])
#: Open-loop excitation: G(q0) plus one sine per joint, about 3x the Coulomb
#: friction, at frequencies no two joints share. Over 1 s the joints move 6-38 deg
#: at up to about 100 deg/s, never near a URDF limit.
AMPLITUDE = np.array([15.0, 15.0, 6.0, 6.0, 3.0, 1.5, 1.5])
FREQUENCY_HZ = np.array([0.7, 0.9, 1.1, 1.3, 1.7, 1.9, 2.3])


def torque_sequence(h: float, seconds: float = 1.0) -> np.ndarray:
    g = MuJoCoArm(URDF, h, initial_position=Q0).bias(Q0)
    t = np.arange(round(seconds / h))[:, None] * h
    return g + AMPLITUDE * np.sin(2 * np.pi * FREQUENCY_HZ * t)


def trajectory(plant, taus: np.ndarray) -> np.ndarray:  # noqa: ANN001
    """True joint positions (deg) after each period of the held torque."""
    out = np.empty_like(taus)
    try:
        for k, tau in enumerate(taus):
            plant.apply(tau)
            out[k] = plant.true_state()[0]
    finally:
        plant.close()
    return np.degrees(out)


def gap_deg(h: float, **actuator) -> np.ndarray:
    """max_t |q_PyBullet - q_MuJoCo| per joint (deg) over 1 s, one physics step per
    period and PyBullet's actuator matrices rebuilt every step."""
    taus = torque_sequence(h)
    kw = dict(initial_position=Q0, substeps=1, rotor_inertia=JA, viscous=CV, **actuator)
    pb = trajectory(PyBulletArm(URDF, h, mass_matrix_period=1, **kw), taus)
    mj = trajectory(MuJoCoArm(URDF, h, **kw), taus)
    return np.abs(pb - mj).max(axis=0)


def test_mass_matrix_and_gravity_equal_pybullets_at_the_start_pose():
    ref = Reference()
    mj = MuJoCoArm(URDF, 0.002, initial_position=Q0, rotor_inertia=JA)
    pb = PyBulletArm(URDF, 0.002, initial_position=Q0, rotor_inertia=JA)
    try:
        M_mj, M_pb = mj.mass_matrix(Q0), pb.mass_matrix(Q0)
        # Both add diag(rotor inertia) to the links' M(q); float64 rounding only.
        assert np.linalg.norm(M_mj - M_pb) <= 1e-12 * np.linalg.norm(M_pb)
        assert np.allclose(M_mj - np.diag(JA), ref.M(Q0), rtol=0, atol=1e-12)
        G_pb = ref.bias(Q0, np.zeros(7))
        G_mj = mj.bias(Q0)
        assert np.linalg.norm(G_mj - G_pb) <= 1e-12 * np.linalg.norm(G_pb)
        assert abs(G_pb[1]) > 20  # a real load: joint 2 holds the arm against gravity
        # C(q, qd) qd + G away from rest too.
        qd = np.radians([40, -30, 60, 50, -80, 90, -100])
        assert np.allclose(mj.bias(Q0, qd), ref.bias(Q0, qd), rtol=1e-12, atol=1e-12)
        # The same kinematics: the live end effector and the forward kinematics.
        assert np.allclose(mj.end_effector(), pb.end_effector(), atol=1e-6)
        q = Q0 + np.radians([10, -5, 20, 15, -30, 10, 40])
        assert np.allclose(mj.forward_kinematics(q[None]), pb.forward_kinematics(q[None]), atol=1e-6)
    finally:
        ref.close()
        mj.close()
        pb.close()


def test_without_coulomb_friction_both_engines_integrate_the_same_discrete_equation():
    # Rotor inertia and viscous friction only: MuJoCo's implicitfast step and the
    # PyBullet plant's emulated armature with implicit damping are the same map,
    # (M + Ja + dt cv) qdd = tau - b - cv qd, qd+ = qd + dt qdd, q+ = q + dt qd+,
    # so over 500 steps only rounding separates them (measured 7e-14 deg).
    assert gap_deg(0.002).max() < 1e-9


def test_with_coulomb_friction_the_engines_differ_by_a_first_order_term():
    # Coulomb friction: MuJoCo solves the seven friction rows jointly; the PyBullet
    # plant takes one Jacobi sweep, exact for one sticking joint, which lets the
    # coupled joints 1 and 3 (|M13| / sqrt(M11 M33) = 0.74) creep while they stick.
    # That gap is a discretisation error of the PyBullet rule, O(dt): measured
    # 0.50 deg at dt = 2 ms and 0.131 at 0.5 ms (0.258 at 1 ms, 0.066 at 0.25 ms).
    # Tolerance: 1.5x the measured gap, and a four times smaller step must shrink
    # it at least as a first-order error would, with margin (measured 0.262).
    coarse = gap_deg(0.002, coulomb=FC).max()
    fine = gap_deg(0.0005, coulomb=FC).max()
    assert 0.1 < coarse < 0.75, coarse
    assert fine < 0.35 * coarse, (fine, coarse)


def test_the_shipped_arm_on_both_engines_agrees_to_three_quarters_of_a_degree_over_one_second():
    # Both plants as the shipped configs build them (same URDF, actuator model,
    # 2 physics sub-steps, torque limits, 19-bit encoder), the same torques.
    # Measured: 0.365 deg (joint 7). Two parts: the Coulomb rule of the test
    # above (0.25 deg at 2 sub-steps) and the PyBullet plant's matrices rebuilt
    # every 10 periods (mass_matrix_period, its speed setting). Tolerance: 2x.
    pb_exp, _ = load_experiment(PB_CONFIG)
    mj_exp, _ = load_experiment(MJ_CONFIG)
    assert pb_exp.plant.actuator == mj_exp.plant.actuator and pb_exp.plant.substeps == mj_exp.plant.substeps
    pb, mj = make_lockstep_plant(pb_exp), make_lockstep_plant(mj_exp)
    assert np.array_equal(pb.true_state()[0], mj.true_state()[0])
    taus = torque_sequence(0.002)
    gap = np.abs(trajectory(pb, taus) - trajectory(mj, taus)).max(axis=0)
    assert gap.max() < 0.75, gap


def test_the_shared_sensor_model_reads_mujocos_state():
    # A coarse 12-bit encoder, two samples of delay, a 5 N m torque limit.
    h, counts, delay = 0.002, 2**12, 2
    a = MuJoCoArm(
        URDF, h, initial_position=Q0, substeps=2, counts_per_rev=counts, delay_samples=delay, torque_limit=5.0
    )
    try:
        quantum = 2 * math.pi / counts
        truth = [a.true_state()[0]]  # truth[j]: the state after j periods
        readings = []
        for k in range(10):
            x, v = a.measure()
            readings.append((x.copy(), v.copy(), a.end_effector().copy()))
            sign = 1.0 if k % 2 else -1.0
            assert np.array_equal(a.apply(np.full(7, 50.0 * sign)), np.full(7, 5.0 * sign))
            truth.append(a.true_state()[0])
        for k in range(delay + 1, 10):
            x, v, ee = readings[k]
            seen = truth[k - delay]
            assert np.all(np.abs(x - seen) <= quantum / 2 + 1e-12)
            assert np.allclose(x / quantum, np.rint(x / quantum), rtol=0, atol=1e-6)
            assert np.allclose(v, (x - readings[k - 1][0]) / h, rtol=0, atol=1e-9)
            assert np.allclose(ee, a.forward_kinematics(seen[None])[0], rtol=0, atol=1e-12)
    finally:
        a.close()


def test_the_urdf_is_compiled_with_its_inertias_and_without_its_meshes(tmp_path):
    text = mjcf_text(URDF)
    assert "<collision" not in text and 'fusestatic="false"' in text
    a = MuJoCoArm(URDF, 0.002)
    try:
        assert a.model.ngeom == 0 and a.model.body("lbr_iiwa_link_0").mass[0] == 0.0
        assert a.model.body("lbr_iiwa_link_2").mass[0] == 4.0  # from the URDF's <inertial>
    finally:
        a.close()
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'/></robot>")
    with pytest.raises(ConfigError, match="revolute joints"):
        MuJoCoArm(str(bad), 0.002, expected_joints=7)
    bad.write_text("<robot name='x'")
    with pytest.raises(ConfigError, match="cannot read"):
        MuJoCoArm(str(bad), 0.002)


def _short_config(tmp_path, seconds: float, extra: str = "") -> str:  # noqa: ANN001
    """The MuJoCo config, shortened, its paths absolute, written to tmp_path."""
    text = MJ_CONFIG.read_text().replace("[run]\n", f"[run]\nduration_s = {seconds}\n", 1)
    text = text.replace('"../../trajectories/', f'"{(ROOT / "trajectories").as_posix()}/')
    text = text.replace('type = "mujoco"\n', f'type = "mujoco"\n{extra}\n', 1)
    cfg = tmp_path / "mujoco-short.toml"
    cfg.write_text(text)
    return str(cfg)


def test_all_five_variants_complete_on_the_mujoco_iiwa(tmp_path):
    cfg = _short_config(tmp_path, 1.0)
    res = CliRunner().invoke(
        app, ["compare", cfg, "--variants", "all", "--format", "json", "--log-dir", str(tmp_path)]
    )
    assert res.exit_code == 0, res.output
    table = json.loads(res.stdout[: res.stdout.rindex("}") + 1])
    assert list(table["units"]) == [f"joint{j}" for j in range(1, 8)] + ["x", "y", "z"]
    logs = sorted(tmp_path.rglob("*.mcap"))
    assert len(logs) == 5
    for path in logs:
        log = read_log(path)
        assert log.end and log.end["status"] == "completed" and log.samples == 500, (path.name, log.end)
        assert json.loads(log.meta["physics"])["engine"] == "mujoco"
        # Tracking, not just finishing: within 0.5 deg on every joint over the first second.
        assert np.max(np.abs(log.data["e"])) < math.radians(0.5)


def test_a_mujoco_log_reads_back_with_the_rows_of_a_pybullet_log(tmp_path):
    logs = {}
    for name, path in (("pybullet", PB_CONFIG), ("mujoco", MJ_CONFIG)):
        exp, text = load_experiment(path)
        exp = exp.model_copy(update={"run": exp.run.model_copy(update={"duration_s": 0.4})})
        res = run_experiment(exp, text, log_path=tmp_path / f"{name}.mcap", progress=False)
        assert res.status == "completed"
        logs[name] = read_log(res.log_path)
    pb, mj = logs["pybullet"], logs["mujoco"]
    assert set(mj.data) == set(pb.data) and mj.samples == pb.samples == 200
    assert mj.has_ee and np.all(np.isfinite(mj.data["ee"]))
    assert np.allclose(mj.data["ee_d"], pb.data["ee_d"], rtol=0, atol=1e-6)  # the same FK
    assert set(mj.meta) == set(pb.meta) and mj.meta["urdf"] == pb.meta["urdf"]
    assert json.loads(mj.meta["actuator"]).items() <= json.loads(pb.meta["actuator"]).items()
    # The same tracking to within a factor of a few on the first 0.4 s.
    assert np.max(np.abs(mj.data["e"])) < 3 * np.max(np.abs(pb.data["e"]))
    res = CliRunner().invoke(app, ["compare", str(tmp_path / "pybullet.mcap"), str(tmp_path / "mujoco.mcap")])
    assert res.exit_code == 0, res.output
    for row in [f"joint{j}" for j in range(1, 8)] + ["x", "y", "z"]:
        assert re.search(rf"(?m)^\s*{row}\b", res.stdout), (row, res.stdout)


def test_replay_draws_the_mujoco_run_unchanged(tmp_path):
    from test_replay import _check_arm_rrd

    log = tmp_path / "mj.mcap"
    res = CliRunner().invoke(app, ["run", _short_config(tmp_path, 0.4), "--log", str(log), "-q"])
    assert res.exit_code == 0, res.output
    rrd = tmp_path / "mj.rrd"
    res = CliRunner().invoke(app, ["replay", str(log), "--save", str(rrd)])
    assert res.exit_code == 0, res.stderr
    assert "3D arm" in res.stdout
    run = read_log(log)
    _check_arm_rrd(rrd, run.samples, run.samples, overruns=int(run.data["overrun"].sum()))


def test_mujoco_settings_reach_the_model_and_the_log():
    text = MJ_CONFIG.read_text().replace(
        'type = "mujoco"\n',
        'type = "mujoco"\nintegrator = "euler"\nfrictionloss = "soft"\nsolver_iterations = 7\n',
        1,
    )
    exp = parse_experiment(tomllib.loads(text), str(MJ_CONFIG), MJ_CONFIG.parent)
    a = make_lockstep_plant(exp)
    try:
        phys = json.loads(a.log_metadata()["physics"])
        assert phys["integrator"] == "euler" and phys["frictionloss"] == "soft"
        assert a.model.opt.iterations == 7 and a.model.opt.timestep == 0.001
        assert a.model.dof_solref[0, 0] == 0.02  # MuJoCo's default, not the hard 2 dt
        assert np.allclose(a.model.dof_armature, JA) and np.allclose(a.model.dof_frictionloss, FC)
        assert a.torque_weight == 0.75  # (n + 1) / (2 n), n = 2 sub-steps
    finally:
        a.close()


BAD = [
    ('integrator = "verlet"', ["plant.integrator", "verlet"]),
    ('frictionloss = "sticky"', ["plant.frictionloss", "sticky"]),
    ("solver_iterations = 0", ["plant.solver_iterations", "0"]),
    ("mass_matrix_period = 10", ["plant.mass_matrix_period", "unknown key"]),
    ('end_effector_link = "hand"', ["plant.end_effector_link", "'hand'"]),
    (
        "joint_names = [" + ", ".join(f'"lbr_iiwa_joint_{j}"' for j in range(1, 7)) + ', "wrist"]',
        ["plant.joint_names", "'wrist'"],
    ),
]


@pytest.mark.parametrize("line,words", BAD, ids=[w[0] for _, w in BAD])
def test_bad_mujoco_config_is_one_line_and_exit_2(tmp_path, line, words):
    cfg = _short_config(tmp_path, 0.02, line)
    res = CliRunner().invoke(app, ["run", cfg, "-q", "--log", str(tmp_path / "x.mcap")])
    assert res.exit_code == 2, res.output
    err = res.stderr.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    for w in words:
        assert w in err, (w, err)


def test_a_diverging_arm_stays_diverged_and_mujoco_writes_no_file(tmp_path, monkeypatch, capfd):
    from ffotsmc_cli.plants import mujoco as engine

    monkeypatch.chdir(tmp_path)
    a = MuJoCoArm(URDF, 0.002, initial_position=Q0)
    try:
        a.apply(np.full(7, np.nan))
        a.apply(np.zeros(7))
        # No automatic reset to q = 0: the loop sees the non-finite state and stops.
        assert np.all(np.isnan(a.measure()[0])) and np.all(np.isnan(a.true_state()[0]))
    finally:
        a.close()
    assert any("Nan, Inf or huge value" in w for w in engine.WARNINGS)
    assert list(tmp_path.iterdir()) == []  # no MUJOCO_LOG.TXT
    assert "WARNING" not in capfd.readouterr().err


def test_identify_on_mujoco_finds_the_arms_inertia_and_the_shipped_mo():
    from ffotsmc_cli.run.identify import identify

    exp, _ = load_experiment(MJ_CONFIG)
    result = identify(exp, duration_s=10.0, passes=1)  # the shipped Mo: 40 s, 3 passes
    mo = np.array([f.Mo for f in result.fits])
    assert all(f.r2 > 0.9 for f in result.fits), [f.r2 for f in result.fits]
    # Mo of eq. (2) is the diagonal of the arm's inertia at the pose, rotor included
    # (run/identify.py); MuJoCo's M(q) says what that is (measured: within 8.4 %).
    a = make_lockstep_plant(exp)
    try:
        diag = np.diag(a.mass_matrix(result.pose))
    finally:
        a.close()
    assert np.allclose(mo, diag, rtol=0.15), (mo, diag)
    # And the config's Mo, identified the same way with a longer excitation (measured: 2.8 %).
    assert np.allclose(mo, exp.controller.Mo, rtol=0.05), (mo, exp.controller.Mo)
