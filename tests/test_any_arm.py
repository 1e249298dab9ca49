"""Any arm: n joints (2, 6, 7), unactuated joints locked, ``package://`` meshes, an
MJCF model, on both engines; and the one-line errors of the ``[plant]`` table."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import urllib.parse
from pathlib import Path

import numpy as np
import pytest

from ffotsmc_cli.config import ConfigError, load_experiment
from ffotsmc_cli.config.experiment import parse_experiment
from ffotsmc_cli.logs import read_log
from ffotsmc_cli.plants.base import make_plant
from ffotsmc_cli.run import run_experiment
from ffotsmc_cli.viewer.foxglove_topics import kinematics_from_metadata

H = 0.002
STEPS = 250


def two_link_urdf(path: Path, gripper: bool = False) -> Path:
    """A 2-joint arm pitching about y under gravity (1 kg links, 0.3 m long); with
    ``gripper`` a prismatic finger on the last link, to be locked."""
    inertial = (
        '<inertial><origin xyz="0 0 0.15"/><mass value="1"/>'
        '<inertia ixx="0.0075" iyy="0.0075" izz="0.001" ixy="0" ixz="0" iyz="0"/></inertial>'
    )
    finger = ""
    if gripper:
        finger = (
            f'<link name="finger">{inertial}</link>'
            '<joint name="finger_joint" type="prismatic"><parent link="link2"/><child link="finger"/>'
            '<origin xyz="0 0 0.3"/><axis xyz="1 0 0"/>'
            '<limit lower="0" upper="0.04" effort="20" velocity="0.2"/>'
            "</joint>"
        )
    path.write_text(
        '<robot name="two_link">'
        '<link name="base"><inertial><mass value="1"/>'
        '<inertia ixx="1" iyy="1" izz="1" ixy="0" ixz="0" iyz="0"/>'
        "</inertial></link>"
        f'<link name="link1">{inertial}</link><link name="link2">{inertial}</link>'
        '<joint name="j1" type="revolute"><parent link="base"/><child link="link1"/><origin xyz="0 0 0.1"/>'
        '<axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="40" velocity="2"/></joint>'
        '<joint name="j2" type="revolute"><parent link="link1"/><child link="link2"/><origin xyz="0 0 0.3"/>'
        '<axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="20" velocity="2"/></joint>'
        f"{finger}</robot>"
    )
    return path


TWO_LINK_MJCF = """<mujoco model="two_link_xml">
  <compiler angle="radian"/>
  <worldbody>
    <body name="link1" pos="0 0 0.1">
      <joint name="j1" type="hinge" axis="0 1 0" range="-2 2" actuatorfrcrange="-40 40"/>
      <geom type="capsule" fromto="0 0 0 0 0 0.3" size="0.03" mass="1"/>
      <body name="link2" pos="0 0 0.3">
        <joint name="j2" type="hinge" axis="0 1 0" range="-2 2" actuatorfrcrange="-20 20"/>
        <geom type="box" pos="0 0 0.15" size="0.02 0.02 0.15" mass="1"/>
        <body name="finger" pos="0 0 0.3">
          <joint name="finger_joint" type="slide" axis="1 0 0" range="0 0.04"/>
          <geom type="sphere" size="0.02" mass="0.1"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator><position joint="j1" kp="100"/></actuator>
</mujoco>
"""


def _config(tmp_path: Path, plant: str, n: int, *, mo: float = 0.2, extra: str = "", q0: str = "0.2") -> Path:
    """A short PID run on a small sine about the start (the controller's Mo a rough guess)."""
    text = f"""name = "anyarm"
[run]
duration_s = {STEPS * H}
[plant]
initial_position = {q0}
{extra}
{plant}
[trajectory]
type = "sine"
amplitude = 0.05
frequency_hz = 0.5
offset = {q0}
[controller]
type = "pid"
Mo = {mo}
Co = 0.5
"""
    path = tmp_path / "arm.toml"
    path.write_text(text)
    return path


def _run(path: Path, tmp_path: Path):  # noqa: ANN202
    exp, text = load_experiment(path)
    res = run_experiment(exp, text, log_path=tmp_path / "run.mcap", progress=False, config_label=str(path))
    assert res.status == "completed" and res.samples == STEPS, (res.status, res.reason)
    log = read_log(res.log_path)
    assert np.all(np.isfinite(log.data["x"]))
    # A PID on a rough Mo sags under gravity; it must stay well inside the 0.5 rad bound.
    assert np.max(np.abs(log.data["e"])) < 0.25
    return exp, log


@pytest.mark.parametrize("engine", ["pybullet", "mujoco"])
def test_two_joint_arm_with_a_locked_finger_runs(engine, tmp_path):
    two_link_urdf(tmp_path / "two.urdf", gripper=True)
    exp, log = _run(_config(tmp_path, f'type = "{engine}"\nurdf = "two.urdf"', 2), tmp_path)
    assert exp.plant.n_joints == 2 and exp.plant.locked_positions == {"finger_joint": 0.0}
    # No defaults for this robot: the rule from the URDF's efforts (config/robots.py).
    assert exp.plant.actuator.torque_limit == [40.0, 20.0]
    assert exp.plant.actuator.rotor_inertia == [0.04, 0.02]
    assert json.loads(log.meta["locked_joints"]) == {"finger_joint": 0.0}
    assert '<joint name="finger_joint" type="fixed">' in log.meta["robot_description"]


def test_a_locked_joint_is_held_where_it_is_configured(tmp_path):
    """The finger locked at 0.03 m: the end effector on it is 0.03 m out along x."""
    two_link_urdf(tmp_path / "two.urdf", gripper=True)
    ee = {}
    for q in (0.0, 0.03):
        for engine in ("pybullet", "mujoco"):
            doc = {
                "name": "t",
                "plant": {
                    "type": engine,
                    "urdf": str(tmp_path / "two.urdf"),
                    "locked_joints": {"finger_joint": q},
                    "end_effector_link": "finger",
                },
                "trajectory": {"type": "constant"},
                "controller": {"type": "pid", "Mo": 1.0, "Co": 0.0},
            }
            plant = make_plant(parse_experiment(doc).plant, H)
            ee[(q, engine)] = plant.forward_kinematics(np.zeros((1, 2)))[0]
            kin = kinematics_from_metadata(plant.log_metadata(), plant.joint_names)
            assert np.allclose(kin.end_effector(np.zeros(2)), ee[(q, engine)], atol=1e-9)
            plant.close()
    for engine in ("pybullet", "mujoco"):
        assert np.allclose(ee[(0.03, engine)] - ee[(0.0, engine)], [0.03, 0, 0], atol=1e-9)


def test_six_joint_xarm6_runs_with_package_meshes_on_mujoco(tmp_path):
    """pybullet_data's xArm6: 6 joints, ``package://`` meshes (MuJoCo keeps its
    collision meshes: a link without <inertial>)."""
    plant = 'type = "mujoco"\nurdf = "pybullet_data:xarm/xarm6_robot.urdf"'
    exp, log = _run(_config(tmp_path, plant, 6, mo=0.3, q0="-0.2"), tmp_path)
    assert exp.plant.n_joints == 6 and len(log.data["x"][0]) == 6
    # What Foxglove's /robot_description and Rerun get: every mesh a file URI that exists.
    desc = log.meta["robot_description"]
    meshes = re.findall(r'<mesh filename="([^"]+)"', desc)
    assert meshes and "package://" not in desc
    assert all(m.startswith("file://") and Path(urllib.parse.urlparse(m).path).is_file() for m in meshes)


@pytest.mark.parametrize("engine", ["pybullet", "mujoco"])
def test_panda_with_its_fingers_locked_runs(engine, tmp_path):
    plant = f'type = "{engine}"\nurdf = "pybullet_data:franka_panda/panda.urdf"'
    path = _config(tmp_path, plant, 7, mo=0.5, q0="[0.2, 0.2, 0.2, -1.5, 0.2, 1.5, 0.2]")
    exp, _log = _run(path, tmp_path)
    assert exp.plant.actuated_joints == [f"panda_joint{j}" for j in range(1, 8)]
    assert set(exp.plant.locked_positions) == {"panda_finger_joint1", "panda_finger_joint2"}
    assert exp.plant.actuator.torque_limit == [87.0] * 4 + [12.0] * 3


def test_mjcf_model_runs_and_replays(tmp_path):
    (tmp_path / "two.xml").write_text(TWO_LINK_MJCF)
    exp, log = _run(_config(tmp_path, 'type = "mujoco"\nmodel = "two.xml"', 2), tmp_path)
    assert exp.plant.n_joints == 2 and exp.plant.locked_positions == {"finger_joint": 0.0}
    assert exp.plant.actuator.torque_limit == [40.0, 20.0]  # the joints' actuatorfrcrange
    desc = log.meta["robot_description"]
    assert 'name="j1" type="revolute"' in desc and 'name="finger_fixed" type="fixed"' in desc
    kin = kinematics_from_metadata(log.meta, ["j1", "j2"])
    # The viewers' URDF poses the arm as MuJoCo does: its end effector against the logged one.
    x = log.data["x"][-1]
    assert np.allclose(kin.end_effector(x), log.data["ee"][-1], atol=2e-4)
    out = tmp_path / "replay.rrd"
    proc = subprocess.run(
        [sys.executable, "-m", "ffotsmc_cli.cli", "replay", str(log.path), "--save", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert out.stat().st_size > 0 and "no 3D arm" not in proc.stdout + proc.stderr


BAD = [
    ('type = "mujoco"\nurdf = "two.urdf"\nmodel = "two.urdf"', "plant.model, plant.urdf: give one"),
    ('type = "pybullet"\nmodel = "two.xml"', "PyBullet loads URDF files only"),
    (
        'type = "pybullet"\nurdf = "two.urdf"\njoint_names = ["j1", "j2"]\nlock_unnamed = false',
        "neither actuated nor locked: finger_joint",
    ),
    ('type = "pybullet"\nurdf = "two.urdf"\nlocked_joints = {finger_joint = 0.5}', "outside its limits"),
    (
        'type = "pybullet"\nurdf = "two.urdf"\n[plant.actuator]\nviscous = [1, 2, 3]',
        "plant.actuator.viscous: expected 1 or 2 values",
    ),
    ('type = "mujoco"\nurdf = "noeffort.urdf"', "plant.actuator.torque_limit: required for this robot"),
]


@pytest.mark.parametrize(("plant", "message"), BAD, ids=[m for _, m in BAD])
def test_bad_plant_table_is_one_line(plant, message, tmp_path):
    two_link_urdf(tmp_path / "two.urdf", gripper=True)
    (tmp_path / "two.xml").write_text(TWO_LINK_MJCF)
    (tmp_path / "noeffort.urdf").write_text(
        (tmp_path / "two.urdf").read_text().replace('effort="40"', 'effort="0"')
    )
    path = _config(tmp_path, plant, 2)
    with pytest.raises(ConfigError, match=message.replace("(", r"\(")):
        load_experiment(path)
    proc = subprocess.run(
        [sys.executable, "-m", "ffotsmc_cli.cli", "validate", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


@pytest.mark.parametrize(
    "model", ["pybullet_data:franka_panda/panda.urdf", "pybullet_data:xarm/xarm6_robot.urdf"]
)
def test_init_writes_a_config_that_validates_and_completes_a_run(model, tmp_path):
    out = tmp_path / "my-arm.toml"
    proc = subprocess.run(
        [sys.executable, "-m", "ffotsmc_cli.cli", "init", model, "--out", str(out), "--identify-s", "8"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    assert "Before this config goes onto the real arm" in proc.stdout
    text = out.read_text()
    for key in ("joint_names", "initial_position", "Mo", "lambda1", "torque_limit"):
        assert f"\n{key} = " in text
    assert "# Gains by one rule" in text and (tmp_path / "my-arm-task.toml").is_file()
    exp, _ = load_experiment(out)
    short = exp.model_copy(update={"run": exp.run.model_copy(update={"duration_s": STEPS * H})})
    res = run_experiment(short, text, log_path=tmp_path / "run.mcap", progress=False, config_label=str(out))
    assert res.status == "completed" and res.samples == STEPS, (res.status, res.reason)


def test_an_mjcf_run_reruns_from_its_log(tmp_path):
    """``run --from-log``: the model file is an input of the run like a URDF (attached)."""
    (tmp_path / "two.xml").write_text(TWO_LINK_MJCF)
    _exp, log = _run(_config(tmp_path, 'type = "mujoco"\nmodel = "two.xml"', 2), tmp_path)
    inputs = json.loads(log.meta["inputs"])
    assert "plant.model" in inputs and "plant.urdf" not in inputs
    (tmp_path / "two.xml").unlink()  # the log's copy is used
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "ffotsmc_cli.cli",
            "run",
            "--from-log",
            str(log.path),
            "--log",
            str(tmp_path / "again.mcap"),
            "-q",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    again = read_log(tmp_path / "again.mcap")
    assert np.array_equal(again.data["x"], log.data["x"])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["nope.urdf"], "URDF file not found"),
        (["arm.xml", "--engine", "pybullet"], "runs on mujoco only"),
        (["arm.xml", "--engine", "bullet"], "expected pybullet or mujoco"),
    ],
)
def test_init_bad_input_is_one_line(args, message, tmp_path):
    (tmp_path / "arm.xml").write_text(TWO_LINK_MJCF)
    proc = subprocess.run(
        [sys.executable, "-m", "ffotsmc_cli.cli", "init", *args, "--out", "x.toml"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not (tmp_path / "x.toml").exists()


def test_package_uris_resolve_from_a_configured_package_path(tmp_path):
    """A copy of the xArm6's URDF away from its meshes: ``package://xarm_description/...``
    is one line naming ``plant.package_path`` until that names the package's folder."""
    import pybullet_data

    urdf = Path(pybullet_data.getDataPath()) / "xarm" / "xarm6_robot.urdf"
    (tmp_path / "arm.urdf").write_text(urdf.read_text())
    path = _config(tmp_path, 'type = "mujoco"\nurdf = "arm.urdf"', 6, mo=0.3, q0="-0.2")
    with pytest.raises(ConfigError, match="not found.*plant.package_path"):
        load_experiment(path)
    folder = urdf.parent.as_posix()
    text = path.read_text().replace('urdf = "arm.urdf"', f'urdf = "arm.urdf"\npackage_path = ["{folder}"]')
    path.write_text(text)
    plant = make_plant(load_experiment(path)[0].plant, H)
    assert f"file://{folder}/xarm_description/" in plant.log_metadata()["robot_description"]
    plant.close()


@pytest.mark.parametrize("source", ["urdf", "mjcf"])
def test_a_revolute_joint_locked_at_an_angle_is_where_that_angle_puts_it(source, tmp_path):
    """j2 locked at 0.5 rad: the end effector where the 2-joint arm has it at (0.3, 0.5),
    from the URDF on both engines and from the MJCF model on MuJoCo, and j1's inertia
    that of the arm with j2 held there."""
    two_link_urdf(tmp_path / "two.urdf", gripper=True)
    (tmp_path / "two.xml").write_text(TWO_LINK_MJCF)
    files = {"urdf": {"urdf": str(tmp_path / "two.urdf")}, "mjcf": {"model": str(tmp_path / "two.xml")}}
    model = files[source]
    engines = ["pybullet", "mujoco"] if source == "urdf" else ["mujoco"]

    def plant(engine: str, **plant_keys):  # noqa: ANN202
        doc = {
            "name": "t",
            "plant": {"type": engine, **model, "end_effector_link": "link2", "substeps": 1, **plant_keys},
            "trajectory": {"type": "constant"},
            "controller": {"type": "pid", "Mo": 1.0, "Co": 0.0},
        }
        return make_plant(parse_experiment(doc).plant, H)

    for engine in engines:
        both = plant(engine, initial_position=[0.3, 0.5], actuator={"coulomb": 0, "viscous": 0})
        one = plant(
            engine,
            joint_names=["j1"],
            locked_joints={"j2": 0.5},
            initial_position=0.3,
            actuator={"coulomb": 0, "viscous": 0, "rotor_inertia": 0},
        )
        ee_one = one.forward_kinematics(np.array([[0.3]]))[0]
        assert np.allclose(ee_one, both.forward_kinematics(np.array([[0.3, 0.5]]))[0], atol=1e-9)
        kin = kinematics_from_metadata(one.log_metadata(), one.joint_names)
        assert np.allclose(kin.end_effector(np.array([0.3])), ee_one, atol=1e-9)
        # j1's inertia with j2 held at 0.5 is M[0, 0] of the 2-joint arm there (no rotors).
        m_both = both.mass_matrix(np.array([0.3, 0.5])) - np.diag(both.rotor_inertia)
        assert np.allclose(one.mass_matrix(np.array([0.3]))[0, 0], m_both[0, 0], rtol=1e-9)
        both.close()
        one.close()
