"""The live Rerun view of `run` and `compare`: real runs streamed to a real Rerun gRPC server
that the test starts on 127.0.0.1 (``rerun --serve-grpc --save``), read back from the .rrd
the server saved; a server that goes away mid-run; bad options.

Nothing here is timed: the view's cost is measured by benchmarks/bench_live_view.py.
"""

from __future__ import annotations

import json
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from typer.testing import CliRunner

from conftest import write_config
from ffotsmc_cli.cli import app
from ffotsmc_cli.logs import read_log
from ffotsmc_cli.viewer.replay import rerun_executable
from test_can_config import can_config
from test_foxglove import exact_iiwa_config
from test_replay import chunk_rows, rerun_env

runner = CliRunner()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RerunServer:
    """``rerun --serve-grpc`` on 127.0.0.1, saving what it receives to an .rrd file."""

    def __init__(self, rrd: Path) -> None:
        self.port = free_port()
        self.rrd = rrd
        self.proc = subprocess.Popen(
            [
                rerun_executable(),
                "--serve-grpc",
                "--bind",
                "127.0.0.1",
                "--port",
                str(self.port),
                "--save",
                str(rrd),
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=rerun_env(),
        )
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", self.port)) == 0:
                    return
            assert self.proc.poll() is None, "rerun server exited"
            time.sleep(0.1)
        self.stop()
        raise AssertionError("rerun server did not listen")

    def rows_when(self, entity: str, at_least: int, timeout_s: float = 20.0) -> dict[str, int]:
        """The .rrd's rows per entity once ``entity`` has ``at_least`` rows (the server writes as it goes)."""
        deadline = time.monotonic() + timeout_s
        rows: dict[str, int] = {}
        while time.monotonic() < deadline:
            if self.rrd.exists() and self.rrd.stat().st_size:
                rows = chunk_rows(self.rrd)
                if rows.get(entity, 0) >= at_least:
                    return rows
            time.sleep(0.3)
        return rows

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture
def server(tmp_path: Path) -> Iterator[RerunServer]:
    srv = RerunServer(tmp_path / "server.rrd")
    try:
        yield srv
    finally:
        srv.stop()


def test_a_live_arm_run_reaches_the_server_and_its_rrd(tmp_path: Path, server: RerunServer) -> None:
    log, own = tmp_path / "arm.mcap", tmp_path / "live.rrd"
    cfg = exact_iiwa_config(tmp_path, 0.5)
    res = runner.invoke(
        app,
        [
            "run",
            str(cfg),
            "--log",
            str(log),
            "-q",
            "--connect",
            f"127.0.0.1:{server.port}",
            "--save",
            str(own),
        ],
    )
    assert res.exit_code == 0, res.stderr
    run = read_log(log)
    view = json.loads(run.end["live_view"])
    # 250 ticks at 2 ms, 50 Hz: every 10th tick, none dropped.
    assert view["every_ticks"] == 10 and view["frames_sent"] == 25 and view["frames_dropped"] == 0
    assert view["send_errors"] == 0
    for rows in (server.rows_when("/joints/lbr_iiwa_joint_7/tau", 26), chunk_rows(own)):
        for j in range(1, 8):
            assert rows[f"/joints/lbr_iiwa_joint_{j}/x/x"] == 25 + 1  # the frames + the static style
            assert rows[f"/joints/lbr_iiwa_joint_{j}/x/x_d"] == 26
            assert rows[f"/tf/lbr_iiwa_joint_{j}"] == 25  # the arm in 3D, posed by x
        assert rows["/timing/period"] == 26
        assert rows["/robot/end_effector/actual"] >= 25
        assert "/robot/end_effector/desired_path" in rows
        assert len([e for e in rows if "/visual_geometries/" in e]) == 8  # the URDF's meshes


def test_a_viewer_that_goes_away_mid_run_does_not_stop_the_run(tmp_path: Path, server: RerunServer) -> None:
    """The real-time loop on the emulated CAN arm, streaming to a server that is killed
    while the run goes on: the run completes every cycle, and the end record counts the frames."""
    cfg = write_config(tmp_path, can_config(duration_s=3.0, emulate='in_process = true\nclock = "sync"'))
    log = tmp_path / "can.mcap"
    killed = threading.Event()

    seen: dict[str, int] = {}

    def kill_when_data_arrives() -> None:
        seen.update(server.rows_when("/timing/period", 10, timeout_s=60))
        server.proc.kill()
        server.proc.wait()
        killed.set()

    th = threading.Thread(target=kill_when_data_arrives, daemon=True)
    th.start()
    res = runner.invoke(
        app, ["run", str(cfg), "--log", str(log), "-q", "--connect", f"127.0.0.1:{server.port}"]
    )
    th.join(timeout=60)
    assert killed.is_set()
    assert res.exit_code == 0, res.stderr
    run = read_log(log)
    assert run.end["status"] == "completed"
    timing = json.loads(run.end["timing"])
    assert run.samples + timing["skipped_periods"] == 1500
    view = json.loads(run.end["live_view"])
    assert view["frames_sent"] + view["frames_dropped"] == pytest.approx(run.samples / 10, abs=2)
    # The server went away while the run had most of its frames still to send.
    assert 10 <= seen["/timing/period"] - 1 < view["frames_sent"] + view["frames_dropped"] - 50
    assert "live view" in runner.invoke(app, ["info", str(log)]).stdout


def test_compare_streams_one_recording_per_variant(tmp_path: Path) -> None:
    text = (Path(__file__).parents[1] / "configs" / "siso" / "paper-fig3.toml").read_text()
    import re

    cfg = tmp_path / "s.toml"
    cfg.write_text(re.sub(r"(?m)^duration_s = .*$", "duration_s = 0.2", text))
    rrd = tmp_path / "cmp.rrd"
    res = runner.invoke(
        app,
        [
            "compare",
            str(cfg),
            "--variants",
            "SMCSPO,FFOTSMCSPO",
            "--log-dir",
            str(tmp_path),
            "--save",
            str(rrd),
        ],
    )
    assert res.exit_code == 0, res.stderr
    for v in ("SMCSPO", "FFOTSMCSPO"):
        rows = chunk_rows(tmp_path / f"cmp-{v}.rrd")
        assert rows["/joints/joint1/e"] == 10 + 1  # 100 ticks, every 10th, + the style


def test_bad_live_options_are_one_line_exit_2(tmp_path: Path) -> None:
    cfg = tmp_path / "s.toml"
    cfg.write_text((Path(__file__).parents[1] / "configs" / "siso" / "paper-fig3.toml").read_text())
    for args, words in (
        (["--connect", f"127.0.0.1:{free_port()}"], "no Rerun viewer or server"),
        (["--save", str(tmp_path / "x.png")], "expected a .rrd"),
        (["--save", str(tmp_path / "x.rrd"), "--view-rate", "0"], "--view-rate"),
    ):
        res = runner.invoke(app, ["run", str(cfg), "--log", str(tmp_path / "never.mcap"), "-q", *args])
        assert res.exit_code == 2, (args, res.stderr)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and words in lines[0], lines
        assert not (tmp_path / "never.mcap").exists()
    res = runner.invoke(app, ["compare", str(tmp_path / "a.mcap"), "--save", str(tmp_path / "x.rrd")])
    assert res.exit_code == 2 and "not logs" in res.stderr


class FoxgloveClient:
    """A client of the Foxglove SDK's WebSocket protocol (``foxglove.sdk.v1``), written with
    the websockets library: connects to 127.0.0.1 (retrying until the server is up),
    subscribes to every channel advertised, and keeps each message in a thread."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.channels: dict[int, dict] = {}
        self.messages: list[tuple[int, int, bytes]] = []  # (channel id, log time, payload)
        self.subscribed = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        import struct

        from websockets.sync.client import connect

        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                ws = connect(f"ws://127.0.0.1:{self.port}", subprotocols=["foxglove.sdk.v1"], open_timeout=2)
                break
            except OSError:
                time.sleep(0.05)
        else:
            return
        with ws:
            try:
                while True:
                    msg = ws.recv(timeout=20)
                    if isinstance(msg, str):
                        op = json.loads(msg)
                        if op["op"] == "advertise":
                            subs = []
                            for ch in op["channels"]:
                                self.channels[ch["id"]] = ch
                                subs.append({"id": ch["id"], "channelId": ch["id"]})
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                            self.subscribed.set()
                    elif msg[0] == 0x01:  # message data: opcode, subscription id, log time, payload
                        sub_id, stamp = struct.unpack_from("<IQ", msg, 1)
                        self.messages.append((sub_id, stamp, bytes(msg[13:])))
            except Exception:  # noqa: BLE001, S110 - the server closed: the run is over
                pass

    def decoded(self, topic: str) -> list[object]:
        """The messages of ``topic``, decoded by the generic ROS 2 decoder from the advertised schema."""
        from mcap.records import Schema
        from mcap_ros2.decoder import DecoderFactory

        ((cid, ch),) = [(i, c) for i, c in self.channels.items() if c["topic"] == topic]
        assert ch["encoding"] == "cdr" and ch["schemaEncoding"] == "ros2msg"
        schema = Schema(id=1, name=ch["schemaName"], encoding="ros2msg", data=ch["schema"].encode())
        decode = DecoderFactory().decoder_for("cdr", schema)
        assert decode is not None
        return [decode(payload) for sub, _ts, payload in self.messages if sub == cid]


def test_foxglove_serves_the_live_ticks_on_127_0_0_1(tmp_path: Path) -> None:
    """--foxglove: a Foxglove WebSocket client subscribes while the real-time run goes on;
    what it receives decodes with the generic ROS 2 decoder from the advertised schema and
    equals the logged ticks; the server goes with the run."""
    port = free_port()
    cfg = write_config(tmp_path, can_config(duration_s=3.0, emulate='in_process = true\nclock = "sync"'))
    log = tmp_path / "fox.mcap"
    client = FoxgloveClient(port)
    res = runner.invoke(
        app, ["run", str(cfg), "--log", str(log), "-q", "--foxglove", "--foxglove-port", str(port)]
    )
    client.thread.join(timeout=60)
    assert res.exit_code == 0, res.stderr
    assert f"ws://127.0.0.1:{port}" in res.stdout
    msgs = client.decoded("/ffotsmc/tick")
    run = read_log(log)
    assert len(msgs) > 20  # subscribed during the run: at least its last seconds
    row = {int(k): i for i, k in enumerate(run.data["k"])}
    for m in msgs:
        i = row[m.k]  # type: ignore[attr-defined]
        assert list(m.x) == list(run.data["x"][i]) and list(m.tau) == list(run.data["tau"][i])  # type: ignore[attr-defined]
        assert list(m.x_d) == list(run.data["x_d"][i]) and m.period_s == run.data["period_s"][i]  # type: ignore[attr-defined]
    assert all(m.k % 10 == 0 for m in msgs)  # type: ignore[attr-defined]
    # The server went with the run: nothing listens on the port any more.
    with socket.socket() as s:
        assert s.connect_ex(("127.0.0.1", port)) != 0


def test_foxglove_live_arm_topics_pose_the_urdf(tmp_path: Path) -> None:
    """The sender's Foxglove output for an arm with a URDF (the iiwa), driven directly with
    rows: /robot_description, /tf_static and /tf reach a client, and the chain of the
    received transforms equals the URDF's forward kinematics of the x that was sent."""
    import numpy as np
    import pybullet_data

    from ffotsmc_cli.viewer.foxglove_live import FoxgloveOutput
    from ffotsmc_cli.viewer.urdf_kinematics import ArmKinematics, UrdfModel
    from test_foxglove import compose, edges_of

    urdf = Path(pybullet_data.getDataPath()) / "kuka_iiwa" / "model.urdf"
    names = [f"lbr_iiwa_joint_{j}" for j in range(1, 8)]
    port = free_port()
    cfg = {
        "name": "t", "variant": "FFOTSMCSPO", "n_joints": 7, "joint_names": names, "has_ee": False,
        "foxglove_port": port, "metadata": {"urdf": str(urdf), "urdf_joint_names": json.dumps(names)},
    }  # fmt: skip
    out = FoxgloveOutput(cfg, None)
    try:
        client = FoxgloveClient(port)
        assert client.subscribed.wait(30)
        rng = np.random.default_rng(3)
        x = rng.uniform(-1, 1, (5, 7))
        k = np.arange(5) * 10
        nan = np.full((5, 3), np.nan)
        cols = {f: x for f in ("x", "x_d", "e", "s", "psi_hat", "tau")}
        cols.update(ee=nan, ee_d=nan, period_s=np.full(5, 0.002), compute_s=np.zeros(5))
        cols["feedback_age_s"] = np.zeros(5)
        # Sent again until the subscription has reached the server and the client has them.
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and len(client.decoded("/tf")) < 5:
            out.send(k * 0.002, k, cols)
            time.sleep(0.2)
    finally:
        out.close(1.0)
    client.thread.join(timeout=30)
    tf = client.decoded("/tf")
    static = edges_of(client.decoded("/tf_static")[0])
    assert "<robot" in client.decoded("/robot_description")[0].data  # type: ignore[attr-defined]
    kin = ArmKinematics(UrdfModel.from_file(urdf), names)
    assert out.t0_ns is not None and len(tf) >= 5
    for msg in tf:
        st = msg.transforms[0].header.stamp  # type: ignore[attr-defined]
        i = round((st.sec * 10**9 + st.nanosec - out.t0_ns) / 0.02e9)  # which row: every 10th tick
        pose = compose({**static, **edges_of(msg)}, "lbr_iiwa_link_0", "ffotsmc_end_effector")
        assert np.abs(pose[:3, 3] - kin.end_effector(x[i])).max() < 1e-12
    actual = client.decoded("/end_effector/actual")
    assert len(actual) == len(tf)
    for p in actual:
        st = p.header.stamp  # type: ignore[attr-defined]
        i = round((st.sec * 10**9 + st.nanosec - out.t0_ns) / 0.02e9)
        assert np.allclose((p.point.x, p.point.y, p.point.z), kin.end_effector(x[i]), atol=1e-12)  # type: ignore[attr-defined]


def test_ctrl_c_to_the_process_group_ends_the_run_and_the_view_in_order(tmp_path: Path) -> None:
    """Ctrl-C reaches the run and its sender process alike (one process group): the run
    stops as interrupted, and the sender still sends what was queued and reports it."""
    import os
    import signal
    import sys

    cfg = write_config(tmp_path, can_config(duration_s=30.0))
    log, rrd = tmp_path / "int.mcap", tmp_path / "int.rrd"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ffotsmc_cli.cli",
            "run",
            str(cfg),
            "--log",
            str(log),
            "-q",
            "--save",
            str(rrd),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and (not log.exists() or log.stat().st_size < 60_000):
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, (out, err)
    run = read_log(log)
    assert run.status == "interrupted"
    view = json.loads(run.end["live_view"])
    assert view["frames_dropped"] == 0 and view["send_errors"] == 0
    assert view["frames_sent"] == pytest.approx(run.samples / 10, abs=1)
    assert chunk_rows(rrd)["/timing/period"] == view["frames_sent"] + 1
