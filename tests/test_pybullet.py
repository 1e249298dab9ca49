"""The PyBullet backend against closed forms and independent computations.

Real PyBullet physics throughout; the "independent" side is either a second
PyBullet client used only for M(q) and inverse dynamics, or numpy (forward
kinematics from the URDF's joint chain, decay of a viscous joint, stiction).
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import ROOT
from ffotsmc_cli.plants.pybullet import PyBulletArm, from_config, p
from ffotsmc_cli.cli import app
from ffotsmc_cli.config import ConfigError, parse_experiment
from ffotsmc_cli.config.pybullet import DEFAULT_URDF, IIWA_EE_LINK, IIWA_JOINTS, resolve_urdf

H = 0.002
URDF = resolve_urdf(DEFAULT_URDF)
JA = np.array([0.2, 0.2, 0.1, 0.1, 0.06, 0.06, 0.06])
CV = np.array([2.47, 10.359, 0.849, 2.21, 0.555, 0.56, 0.56])
FC = np.array([5.0, 5.0, 2.5, 2.5, 1.5, 0.6, 0.6])
Q0 = np.radians([10, 30, -20, -70, 15, 60, 5])


def arm(**kw) -> PyBulletArm:
    kw.setdefault("joint_names", IIWA_JOINTS)
    kw.setdefault("end_effector_link", IIWA_EE_LINK)
    kw.setdefault("initial_position", Q0)
    return PyBulletArm(URDF, H, **kw)


class Reference:
    """M(q) and b(q, qd) = C qd + G from a second, untouched PyBullet client."""

    def __init__(self, gravity: float = 9.81) -> None:
        self.c = p.connect(p.DIRECT)
        self.b = p.loadURDF(
            URDF, useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=self.c
        )
        p.setGravity(0, 0, -gravity, physicsClientId=self.c)

    def M(self, q) -> np.ndarray:  # noqa: N802, ANN001
        return np.array(p.calculateMassMatrix(self.b, list(map(float, q)), physicsClientId=self.c))

    def bias(self, q, qd) -> np.ndarray:  # noqa: ANN001
        return np.array(
            p.calculateInverseDynamics(
                self.b, list(map(float, q)), list(map(float, qd)), [0.0] * 7, physicsClientId=self.c
            )
        )

    def close(self) -> None:
        p.disconnect(physicsClientId=self.c)


@pytest.fixture
def ref():
    r = Reference()
    yield r
    r.close()


def test_plain_step_is_semi_implicit_euler_of_the_rigid_arm(ref):
    # No actuator model: qdd = M^-1 (tau - b), qd+ = qd + h qdd, q+ = q + h qd+.
    a = arm()
    rng = np.random.default_rng(1)
    try:
        for _ in range(50):
            q, qd = a.true_state()
            # Scaled to the joints' inertias, so that no joint nears PyBullet's
            # 100 rad/s velocity clamp.
            tau = rng.normal(0.0, 1.0, 7) * [5.0, 5.0, 2.0, 2.0, 0.1, 0.1, 0.01]
            a.apply(tau)
            q1, qd1 = a.true_state()
            qdd = np.linalg.solve(ref.M(q), tau - ref.bias(q, qd))
            assert np.allclose(qd1, qd + H * qdd, atol=1e-9, rtol=1e-9)
            assert np.allclose(q1, q + H * qd1, atol=1e-12)
    finally:
        a.close()


def test_actuator_model_is_the_diagonal_armature_with_implicit_friction(ref):
    """(M + diag Ja) qdd = tau_c - b - cv qd+ - f with f = clip(qd_free / (h [A^-1]_jj), +-Fc),
    computed here independently from M and b of another client (mass matrix
    refreshed every step, one sub-step, so the identity is exact)."""
    a = arm(rotor_inertia=JA, viscous=CV, coulomb=FC, torque_limit=40.0, mass_matrix_period=1)
    rng = np.random.default_rng(2)
    try:
        for _ in range(200):
            q, qd = a.true_state()
            tau = rng.normal(0.0, 30.0, 7)
            tau_c = np.clip(tau, -40.0, 40.0)
            a.apply(tau)
            q1, qd1 = a.true_state()
            qdd = (qd1 - qd) / H
            M, b = ref.M(q) + np.diag(JA), ref.bias(q, qd)
            A_inv = np.linalg.inv(M + np.diag(H * CV))
            qd_free = qd + H * A_inv @ (tau_c - b - CV * qd)
            f = np.clip(qd_free / (H * np.diag(A_inv)), -FC, FC)
            assert np.allclose(M @ qdd + b + CV * qd1 + f, tau_c, atol=1e-7)
            assert np.allclose(q1, q + H * qd1, atol=1e-12)
    finally:
        a.close()


WHEEL_INERTIA = [0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0]


def wheels_urdf(path: Path, inertias=WHEEL_INERTIA) -> Path:  # noqa: ANN001
    """Seven disks on vertical axes, each jointed to a fixed base, centres of
    mass on their axes: M = diag(inertias) exactly, no gravity torque, no
    coupling -- a plant whose diagonal model (2) is exact."""
    links = [
        '<link name="base"><inertial><mass value="1"/><inertia ixx="1" iyy="1" izz="1" '
        'ixy="0" ixz="0" iyz="0"/></inertial></link>'
    ]
    for j, inertia in enumerate(inertias):
        links.append(
            f'<link name="wheel_{j + 1}"><inertial><origin xyz="0 0 0"/><mass value="1"/>'
            f'<inertia ixx="{inertia / 2}" iyy="{inertia / 2}" izz="{inertia}" ixy="0" ixz="0" iyz="0"/>'
            f"</inertial></link>"
            f'<joint name="joint_{j + 1}" type="revolute"><parent link="base"/><child link="wheel_{j + 1}"/>'
            f'<origin xyz="{0.3 * (j + 1)} 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>'
            f'<limit lower="-1000" upper="1000" effort="1000" velocity="1000"/></joint>'
        )
    path.write_text(f'<robot name="wheels">{"".join(links)}</robot>')
    return path


def wheels(tmp_path: Path, **kw) -> PyBulletArm:
    kw.setdefault("mass_matrix_period", 1)
    return PyBulletArm(str(wheels_urdf(tmp_path / "wheels.urdf")), H, expected_joints=7, **kw)


def test_stiction_and_sliding_friction_of_one_joint(tmp_path):
    ja = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3])
    a = wheels(tmp_path, rotor_inertia=ja, coulomb=0.5)
    J = WHEEL_INERTIA[6] + 0.3
    tau = np.zeros(7)
    try:
        tau[6] = 0.4  # below Fc: the joint does not move at all
        for _ in range(100):
            a.apply(tau)
        q, qd = a.true_state()
        assert np.all(q == 0.0) and np.all(qd == 0.0)
        tau[6] = 0.8  # above Fc: it slides with qdd = (0.8 - 0.5) / J
        for _ in range(100):
            a.apply(tau)
        q, qd = a.true_state()
        assert qd[6] == pytest.approx(100 * H * 0.3 / J, rel=1e-9)
        assert np.all(qd[:6] == 0.0)
        tau[6] = 0.0  # released: Coulomb friction stops it in v / (Fc / J) and it stays
        v = qd[6]
        steps = math.ceil(v / (H * 0.5 / J))
        for _ in range(steps + 50):
            a.apply(tau)
        assert a.true_state()[1][6] == 0.0
    finally:
        a.close()


def test_rotor_inertia_and_viscous_friction_against_closed_forms(tmp_path):
    ja = np.array([0.01, 0.0, 0.1, 0.0, 0.5, 0.0, 1.0])
    tau = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7])
    a = wheels(tmp_path, rotor_inertia=ja)
    try:
        a.apply(tau)  # the torque accelerates the disk plus the reflected rotor
        assert np.allclose(a.true_state()[1], H * tau / (np.array(WHEEL_INERTIA) + ja), rtol=1e-12)
    finally:
        a.close()
    # Viscous friction, implicit: qd_k = qd_0 (J / (J + h c))^k  ->  exp(-c t / J).
    c = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7])
    J = np.array(WHEEL_INERTIA) + ja
    a = wheels(tmp_path, rotor_inertia=ja, viscous=c)
    try:
        a.reset(np.zeros(7), np.ones(7))
        for _ in range(250):
            a.apply(np.zeros(7))
        v = a.true_state()[1]
        assert np.allclose(v, (J / (J + H * c)) ** 250, rtol=1e-9)
        assert np.allclose(v, np.exp(-c * 0.5 / J), rtol=1e-2)  # backward Euler, c h / J <= 0.008
    finally:
        a.close()


def test_substeps_divide_the_physics_step(tmp_path):
    # A held torque on a disk over one 2 ms period in n sub-steps of h/n:
    # semi-implicit Euler moves it (n + 1) / (2 n) h^2 tau / J (exact: h^2/2).
    for n in (1, 2, 4):
        a = PyBulletArm(str(wheels_urdf(tmp_path / "w.urdf")), H, expected_joints=7, substeps=n)
        try:
            a.apply(np.full(7, 0.2))
            q, qd = a.true_state()
            J = np.array(WHEEL_INERTIA)
            assert np.allclose(qd, H * 0.2 / J, rtol=1e-12)
            assert np.allclose(q, (n + 1) / (2 * n) * H * H * 0.2 / J, rtol=1e-12)
        finally:
            a.close()


def test_encoder_quantisation_velocity_and_delay():
    counts, delay = 4096, 3
    a = arm(counts_per_rev=counts, delay_samples=delay, gravity_m_s2=0.0)
    tau = np.array([2.0, 0.0, 1.0, 0.0, 0.05, 0.0, 0.005])
    quantum = 2 * math.pi / counts
    try:
        truth = []
        for k in range(40):
            truth.append(a.true_state()[0])
            x, xd = a.measure()
            assert np.allclose(x / quantum, np.round(x / quantum), atol=1e-9)  # whole counts
            if k >= delay:
                assert np.allclose(x, np.round(truth[k - delay] / quantum) * quantum, atol=1e-12)
            if k >= delay + 1:
                prev = np.round(truth[k - delay - 1] / quantum) * quantum
                assert np.allclose(xd, (x - prev) / H, atol=1e-9)  # backward difference
            a.apply(tau)
    finally:
        a.close()


def _urdf_chain_fk(urdf: Path, q: np.ndarray, last_link: str) -> np.ndarray:
    """Forward kinematics from the URDF text alone (numpy, no PyBullet)."""

    def rot(axis: np.ndarray, ang: float) -> np.ndarray:
        x, y, z = axis / np.linalg.norm(axis)
        c, s = math.cos(ang), math.sin(ang)
        C = 1 - c
        return np.array(
            [
                [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
            ]
        )

    joints = {j.find("child").get("link"): j for j in ET.parse(urdf).getroot().iter("joint")}
    chain, link = [], last_link
    while link in joints:
        chain.append(joints[link])
        link = joints[link].find("parent").get("link")
    T = np.eye(4)
    qi = iter(q)
    for j in reversed(chain):
        o = j.find("origin")
        xyz = np.array([float(v) for v in o.get("xyz").split()])
        r, pch, yaw = (float(v) for v in o.get("rpy").split())
        R = rot(np.array([0, 0, 1.0]), yaw) @ rot(np.array([0, 1.0, 0]), pch) @ rot(np.array([1.0, 0, 0]), r)
        step = np.eye(4)
        step[:3, :3], step[:3, 3] = R, xyz
        T = T @ step
        if j.get("type") in ("revolute", "continuous"):
            Rq = np.eye(4)
            Rq[:3, :3] = rot(np.array([float(v) for v in j.find("axis").get("xyz").split()]), next(qi))
            T = T @ Rq
    return T[:3, 3]


def test_forward_kinematics_matches_the_urdf_joint_chain_and_the_live_end_effector():
    a = arm()
    rng = np.random.default_rng(3)
    try:
        qs = rng.uniform(-2.0, 2.0, (20, 7))
        fk = a.forward_kinematics(qs)
        expected = np.array([_urdf_chain_fk(Path(URDF), q, IIWA_EE_LINK) for q in qs])
        assert fk.shape == (20, 3)
        # getLinkState reports float32 positions: 1e-6 m is its resolution at 1 m.
        assert np.max(np.abs(fk - expected)) < 2e-6
        # The forward kinematics does not disturb the simulation.
        before = a.true_state()[0]
        a.forward_kinematics(qs)
        assert np.array_equal(a.true_state()[0], before)
        # end_effector() is the true end effector of the measured instant.
        for _ in range(5):
            a.apply(np.full(7, 0.5))
        assert np.allclose(a.end_effector(), a.forward_kinematics(a.true_state()[0][None, :])[0], atol=2e-6)
    finally:
        a.close()


def test_log_metadata_lets_a_viewer_draw_the_robot():
    a = arm()
    try:
        meta = a.log_metadata()
        assert Path(meta["urdf"]).is_absolute() and Path(meta["urdf"]).is_file()
        assert json.loads(meta["urdf_joint_names"]) == IIWA_JOINTS
        assert meta["end_effector_link"] == IIWA_EE_LINK
        assert json.loads(meta["actuator"])["rotor_inertia"] == [0.0] * 7
    finally:
        a.close()


def _plant_text(extra: str = "", actuator: str = "") -> str:
    return f"""
name = "t"
[run]
duration_s = 0.02
[plant]
type = "pybullet"
{extra}
[plant.actuator]
{actuator}
[controller]
lambda1 = 10
eta = 10
k1 = 10
k2 = 0.1
k3 = 0.01
Mo = 0.5
Co = 1.0
"""


def test_config_defaults_build_the_default_iiwa():
    import tomllib

    exp = parse_experiment(tomllib.loads(_plant_text()), "t", ROOT)
    a = from_config(exp.plant, H)
    try:
        assert a.joint_names == IIWA_JOINTS and a.end_effector_link == IIWA_EE_LINK
        assert a.substeps == 2 and a.mass_matrix_period == 10
        assert a.delay_samples.tolist() == [0] * 7
        assert a.counts_per_rev.tolist() == [2**19] * 7
    finally:
        a.close()


BAD_PLANTS = [
    (_plant_text('urdf = "nope.urdf"'), ["plant.urdf", "not found", "nope.urdf"]),
    (_plant_text('joint_names = ["a", "b", "c", "d", "e", "f", "g"]'), ["plant.joint_names", "'a'"]),
    (_plant_text('end_effector_link = "hand"'), ["plant.end_effector_link", "'hand'"]),
    (
        _plant_text("initial_position = [0, 3.0, 0, 0, 0, 0, 0]"),
        ["plant.initial_position", "joint 2", "limits"],
    ),
    (
        _plant_text("", "viscous = [1, 2, 3]"),
        ["plant.actuator.viscous", "expected 1 or 7", "[1.0, 2.0, 3.0]"],
    ),
    (_plant_text("", "delay_samples = -1"), ["plant.actuator.delay_samples", "-1"]),
    (_plant_text("", "encoder_counts_per_rev = 1.5"), ["plant.actuator.encoder_counts_per_rev", "1.5"]),
    (_plant_text("end_effector_offset_m = [0, 0]"), ["plant.end_effector_offset_m", "expected 3"]),
    (_plant_text("substeps = 0"), ["plant.substeps", "0"]),
]


@pytest.mark.parametrize("text,words", BAD_PLANTS, ids=[w[0] for _, w in BAD_PLANTS])
def test_bad_plant_config_is_one_line_and_exit_2(tmp_path, text, words):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    res = CliRunner().invoke(app, ["run", str(cfg), "-q", "--log", str(tmp_path / "x.mcap")])
    assert res.exit_code == 2, res.output
    err = res.stderr.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    for w in words:
        assert w in err, (w, err)


def test_gui_without_a_display_is_one_line(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    cfg = tmp_path / "gui.toml"
    cfg.write_text(_plant_text())
    res = CliRunner().invoke(app, ["run", str(cfg), "-q", "--gui", "--log", str(tmp_path / "x.mcap")])
    assert res.exit_code == 2
    line = res.stderr.strip()
    assert "\n" not in line and line.startswith("error: ")
    assert line.endswith(": plant.gui: no display (DISPLAY is not set); run without --gui")


def test_unusable_urdf_is_a_config_error(tmp_path):
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'/></robot>")
    with pytest.raises(ConfigError, match="revolute joints"):
        PyBulletArm(str(bad), H, expected_joints=7)


def test_compare_of_the_sim_config_adds_cartesian_rows_and_plots(tmp_path):
    pytest.importorskip("matplotlib")  # not yet a declared dependency of the package
    text = (ROOT / "configs" / "sim-iiwa" / "assembly.toml").read_text()
    text = text.replace("sample_time_s = 0.002", "sample_time_s = 0.002\nduration_s = 0.4")
    text = text.replace(
        'file = "../../trajectories/assembly.toml"', f'file = "{ROOT / "trajectories" / "assembly.toml"}"'
    )
    cfg = tmp_path / "short.toml"
    cfg.write_text(text)
    png = tmp_path / "fig.png"
    res = CliRunner().invoke(
        app,
        [
            "compare",
            str(cfg),
            "--variants",
            "SMCSPO,FFOTSMCSPO",
            "--jobs",
            "1",
            "--format",
            "json",
            "--log-dir",
            str(tmp_path),
            "--plot",
            str(png),
        ],
    )
    assert res.exit_code == 0, res.output
    table = json.loads(res.stdout[: res.stdout.rindex("}") + 1])
    assert list(table["units"]) == [f"joint{j}" for j in range(1, 8)] + ["x", "y", "z"]
    assert table["units"]["x"] == "mm" and table["units"]["joint1"] == "deg"
    assert png.stat().st_size > 20_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = CliRunner().invoke(app, ["compare", str(tmp_path / "a.mcap"), "--plot", str(png)])
    assert bad.exit_code == 2 and bad.stderr.count("\n") == 1


def test_the_log_holds_what_the_controller_saw_at_each_tick(tmp_path):
    """A plant's sensor buffers move on when it applies a torque; the loop logs copies.
    Each logged tick then satisfies eq. (5), e = x - x_d, exactly, and the Cartesian MAE
    of the end record (eq. (37)) is the mean |ee - ee_d| of the logged end effector."""
    from ffotsmc_cli.config import load_experiment
    from ffotsmc_cli.logs import read_log
    from ffotsmc_cli.run import run_experiment

    exp, text = load_experiment(ROOT / "configs" / "sim-iiwa" / "assembly.toml")
    exp = exp.model_copy(update={"run": exp.run.model_copy(update={"duration_s": 0.5})})
    res = run_experiment(exp, text, log_path=tmp_path / "iiwa.mcap", progress=False)
    d = read_log(tmp_path / "iiwa.mcap").data
    assert res.status == "completed" and np.array_equal(d["x"] - d["x_d"], d["e"])
    ee_mae_mm = np.abs(d["ee"] - d["ee_d"]).mean(axis=0) * 1e3
    assert np.allclose(ee_mae_mm, [res.mae["x"], res.mae["y"], res.mae["z"]], rtol=1e-12)
