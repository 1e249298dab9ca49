"""``ffotsmc replay``: real runs replayed to .rrd files that the installed ``rerun`` accepts,
a web viewer bound to 127.0.0.1 only, and the sink errors.

The arm run is real physics: the KUKA iiwa of pybullet_data simulated in PyBullet
under a joint PD law and logged with LogWriter, with the metadata the PyBullet
backend writes (``urdf``, ``urdf_joint_names``, ``end_effector_link``). Once the
backend ships a config, the same checks run on ``ffotsmc run`` of it as well.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import tomllib
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from ffotsmc_cli.cli import app
from ffotsmc_cli.logs import LogWriter, read_log
from ffotsmc_cli.viewer.replay import grpc_url, rerun_executable
from ffotsmc_cli.config.builtin import builtin_configs, configs_dir

runner = CliRunner()
H = 0.002


def rerun_env() -> dict[str, str]:
    # CI=1: the rerun CLI sends no usage analytics (tests talk to 127.0.0.1 only).
    return {**os.environ, "CI": "1"}


def rerun(*args: str) -> str:
    out = subprocess.run(
        [rerun_executable(), *args], capture_output=True, text=True, env=rerun_env(), timeout=120
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def chunk_rows(rrd: Path) -> dict[str, int]:
    """Rows per entity, from ``rerun rrd print`` (its one line per chunk)."""
    rows: dict[str, int] = {}
    for m in re.finditer(r"with (\d+) rows \([^)]*\) - (\S+) ", rerun("rrd", "print", str(rrd))):
        rows[m.group(2)] = rows.get(m.group(2), 0) + int(m.group(1))
    return rows


def siso_run(tmp_path: Path, seconds: float = 1.0) -> Path:
    text = (configs_dir() / "siso" / "paper-fig3.toml").read_text()
    cfg = tmp_path / "short.toml"
    cfg.write_text(re.sub(r"(?m)^duration_s = .*$", f"duration_s = {seconds}", text))
    log = tmp_path / "siso.mcap"
    res = runner.invoke(app, ["run", str(cfg), "--log", str(log), "-q"])
    assert res.exit_code == 0, res.stderr
    return log


def pybullet_arm_run(path: Path, seconds: float = 0.6) -> Path:
    """A real PyBullet run of the iiwa under joint PD control, logged tick by tick."""
    import pybullet as pb
    import pybullet_data

    urdf = os.path.join(pybullet_data.getDataPath(), "kuka_iiwa", "model.urdf")
    cid = pb.connect(pb.DIRECT)
    try:
        robot = pb.loadURDF(urdf, useFixedBase=True, physicsClientId=cid)
        pb.setTimeStep(H, physicsClientId=cid)
        pb.setGravity(0, 0, -9.81, physicsClientId=cid)
        joints = [
            j
            for j in range(pb.getNumJoints(robot, physicsClientId=cid))
            if pb.getJointInfo(robot, j, physicsClientId=cid)[2] == pb.JOINT_REVOLUTE
        ]
        names = [pb.getJointInfo(robot, j, physicsClientId=cid)[1].decode() for j in joints]
        n = len(joints)
        pb.setJointMotorControlArray(
            robot, joints, pb.VELOCITY_CONTROL, forces=[0.0] * n, physicsClientId=cid
        )
        meta = {
            "name": "iiwa-pd",
            "variant": "PD",
            "sample_time_s": repr(H),
            "n_joints": str(n),
            "joint_names": json.dumps(names),
            "revolute": json.dumps([True] * n),
            "plant": "pybullet",
            "version": "0.1.0",
            "urdf": urdf,
            "urdf_joint_names": json.dumps(names),
            "end_effector_link": "lbr_iiwa_link_7",
        }
        w = LogWriter(
            path,
            n_joints=n,
            with_ee=True,
            metadata=meta,
            config_text="# PD test run\n",
            start_time_ns=time.time_ns(),
        )
        kp = np.array([300.0, 300, 200, 200, 40, 40, 15])
        amp, f = 0.5, 0.8
        zero = np.zeros(n)
        for k in range(round(seconds / H)):
            t = k * H
            st = pb.getJointStates(robot, joints, physicsClientId=cid)
            x = np.array([s[0] for s in st])
            xdot = np.array([s[1] for s in st])
            x_d = amp * np.sin(2 * np.pi * f * t) * np.ones(n)
            v_d = amp * 2 * np.pi * f * np.cos(2 * np.pi * f * t) * np.ones(n)
            e = x - x_d
            tau = -kp * e - kp / 10 * (xdot - v_d)
            ee = np.array(
                pb.getLinkState(robot, joints[-1], computeForwardKinematics=True, physicsClientId=cid)[4]
            )
            w.write(
                k,
                t,
                (x, xdot, x_d, v_d, zero, e, xdot - v_d + 10 * e, tau, tau, x, xdot, zero, zero),
                ee,
                ee + 0.01,
                H,
                1e-5,
                0.0,
                k == 5,
            )
            pb.setJointMotorControlArray(
                robot, joints, pb.TORQUE_CONTROL, forces=tau.tolist(), physicsClientId=cid
            )
            pb.stepSimulation(physicsClientId=cid)
        w.finish("completed")
    finally:
        pb.disconnect(cid)
    return path


def test_replay_of_a_siso_run_is_the_time_series_alone(tmp_path: Path) -> None:
    log = siso_run(tmp_path)
    rrd = tmp_path / "siso.rrd"
    res = runner.invoke(app, ["replay", str(log), "--save", str(rrd)])
    assert res.exit_code == 0, res.stderr
    assert "replayed 500 ticks x 1 joints" in res.stdout and "3D arm" not in res.stdout
    assert "verified without error" in rerun("rrd", "verify", str(rrd)) + _stderr_of_verify(rrd)
    rows = chunk_rows(rrd)
    for leaf in ("x/x", "x/x_d", "e", "s", "psi_hat", "tau"):
        assert rows[f"/joints/joint1/{leaf}"] == 500 + 1, leaf  # the samples + the static series style
    assert rows["/timing/period"] == 501 and rows["/timing/compute"] == 501
    assert not any(e.startswith("/robot") or e.startswith("/tf") for e in rows)
    stats = rerun("rrd", "stats", str(rrd))
    assert "TimePanelBlueprint:timeline" in stats  # the blueprint went into the file


def _stderr_of_verify(rrd: Path) -> str:
    # `rerun rrd verify` prints its verdict on stderr in 0.41.
    return subprocess.run(
        [rerun_executable(), "rrd", "verify", str(rrd)],
        capture_output=True,
        text=True,
        env=rerun_env(),
        timeout=120,
    ).stderr


def _check_arm_rrd(rrd: Path, samples: int, posed: int | None = None, overruns: int = 1) -> None:
    """``posed``: ticks with a finite x (all of them unless the run diverged)."""
    posed = samples if posed is None else posed
    assert "verified without error" in _stderr_of_verify(rrd)
    rows = chunk_rows(rrd)
    # The 3D robot: the URDF's meshes, its fixed transforms, one animated transform per joint.
    visuals = [e for e in rows if "/visual_geometries/" in e]
    assert len(visuals) == 8, visuals
    assert "/tf_static" in rows
    for j in range(1, 8):
        assert rows[f"/tf/lbr_iiwa_joint_{j}"] == posed
        assert rows[f"/joints/lbr_iiwa_joint_{j}/x/x"] == samples + 1
        assert rows[f"/joints/lbr_iiwa_joint_{j}/tau"] == samples + 1
    # The end-effector paths as lines, and the current end-effector positions over time.
    for which in ("actual", "desired"):
        assert f"/robot/end_effector/{which}_path" in rows
        assert rows[f"/robot/end_effector/{which}"] >= posed
    if overruns:
        assert rows["/timing/period/overrun"] == overruns + 1
    stats = rerun("rrd", "stats", str(rrd))
    for component in (
        "Asset3D:blob",
        "Transform3D:child_frame",
        "LineStrips3D:strips",
        "Scalars:scalars",
        "SpatialInformation:target_frame",
    ):
        assert component in stats, component


def test_replay_of_a_pybullet_arm_run_holds_the_3d_robot_and_the_series(tmp_path: Path) -> None:
    log = pybullet_arm_run(tmp_path / "arm.mcap")
    rrd = tmp_path / "arm.rrd"
    res = runner.invoke(app, ["replay", str(log), "--save", str(rrd)])
    assert res.exit_code == 0, res.stderr
    assert "replayed 300 ticks x 7 joints, 3D arm lbr_iiwa" in res.stdout
    _check_arm_rrd(rrd, 300)


def _pybullet_config() -> Path | None:
    for path in builtin_configs().values():
        try:
            if tomllib.loads(path.read_text()).get("plant", {}).get("type") == "pybullet":
                return path
        except (OSError, tomllib.TOMLDecodeError):
            continue
    return None


@pytest.mark.skipif(_pybullet_config() is None, reason="no built-in PyBullet config yet (backend pending)")
def test_replay_of_ffotsmc_run_on_the_pybullet_backend(tmp_path: Path) -> None:
    cfg_path = _pybullet_config()
    assert cfg_path is not None
    text = cfg_path.read_text()

    # A copy in tmp_path: its relative paths (trajectory files, URDF) made absolute first.
    def absolute(m: re.Match) -> str:
        value = m.group(2)
        target = cfg_path.parent / value
        if Path(value).is_absolute() or not target.exists():
            return m.group(0)
        return f'{m.group(1)}"{target.resolve()}"'

    text = re.sub(r'(?m)^(\s*\w+\s*=\s*)"([^"]+)"', absolute, text)
    if re.search(r"(?m)^duration_s = ", text):
        text = re.sub(r"(?m)^duration_s = .*$", "duration_s = 0.4", text)
    else:
        text = text.replace("[run]", "[run]\nduration_s = 0.4", 1)
    cfg = tmp_path / "pybullet-short.toml"
    cfg.write_text(text)
    log = tmp_path / "pb.mcap"
    res = runner.invoke(app, ["run", str(cfg), "--log", str(log), "-q"])
    assert res.exit_code in (0, 1), res.stderr  # 1: a draft config may diverge; the log is valid anyway
    run = read_log(log)
    assert run.has_ee and run.meta.get("urdf")
    rrd = tmp_path / "pb.rrd"
    res = runner.invoke(app, ["replay", str(log), "--save", str(rrd)])
    assert res.exit_code == 0, res.stderr
    assert "3D arm" in res.stdout
    posed = int(np.isfinite(run.data["x"]).all(axis=1).sum())
    _check_arm_rrd(rrd, run.samples, posed, overruns=int(run.data["overrun"].sum()))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listen_addresses(port: int) -> set[str]:
    """Local addresses listening on ``port``, from /proc/net/tcp{,6} (Linux)."""
    found = set()
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.rsplit(":", 1)
            if state == "0A" and int(p, 16) == port:  # 0A = LISTEN
                found.add(addr)
    return found


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/net/tcp")
def test_serve_binds_127_0_0_1_only_and_connect_sends_to_it(tmp_path: Path) -> None:
    log = siso_run(tmp_path, seconds=0.2)
    web, grpc = _free_port(), _free_port()
    exe = Path(sys.executable).parent / "ffotsmc"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "ffotsmc_cli.cli"]
    proc = subprocess.Popen(
        [*cmd, "replay", str(log), "--serve", "--web-port", str(web), "--grpc-port", str(grpc)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=rerun_env(),
    )
    try:
        line = proc.stdout.readline()  # "replayed ..." once the data is in the server
        assert line.startswith("replayed"), line + proc.stderr.read()
        url_line = proc.stdout.readline()
        assert url_line.startswith(f"web viewer: http://127.0.0.1:{web}/"), url_line
        # Loopback only: 0100007F is 127.0.0.1 in /proc's byte order.
        assert _listen_addresses(web) == {"0100007F"}
        assert _listen_addresses(grpc) == {"0100007F"}
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=30) as page:
            assert page.status == 200 and b"<html" in page.read(4096).lower()
        # A second replay into the same server, through --connect.
        res = runner.invoke(app, ["replay", str(log), "--connect", f"127.0.0.1:{grpc}"])
        assert res.exit_code == 0, res.stderr
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert not _listen_addresses(web) and not _listen_addresses(grpc)  # the server went with it


def test_no_display_and_no_sink_is_one_line_exit_2(tmp_path: Path) -> None:
    log = siso_run(tmp_path, seconds=0.1)
    res = runner.invoke(app, ["replay", str(log)], env={"DISPLAY": "", "WAYLAND_DISPLAY": ""})
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "no display" in lines[0] and "--save" in lines[0]


def test_bad_save_name_and_unreachable_connect(tmp_path: Path) -> None:
    log = siso_run(tmp_path, seconds=0.1)
    res = runner.invoke(app, ["replay", str(log), "--save", str(tmp_path / "out.png")])
    assert res.exit_code == 2 and res.stderr.count("\n") == 1 and ".rrd" in res.stderr
    res = runner.invoke(app, ["replay", str(log), "--connect", f"127.0.0.1:{_free_port()}"])
    assert res.exit_code == 2 and res.stderr.count("\n") == 1, res.stderr
    assert "no Rerun viewer or server" in res.stderr


def test_grpc_url_forms() -> None:
    assert grpc_url("9876") == "rerun+http://127.0.0.1:9876/proxy"
    assert grpc_url("127.0.0.1:9000") == "rerun+http://127.0.0.1:9000/proxy"
    assert grpc_url("rerun+http://127.0.0.1:9000/proxy") == "rerun+http://127.0.0.1:9000/proxy"
    assert grpc_url("http://127.0.0.1:9000") == "rerun+http://127.0.0.1:9000/proxy"
