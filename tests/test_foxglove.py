"""Foxglove-ready logs: /robot_description, /tf_static, /tf and the end-effector points.

A real `ffotsmc run` of the simulated iiwa (PyBullet), read back with mcap's reader
and decoded by mcap-ros2-support's generic decoder from the schemas in the file
alone. The transform chain is composed here (plain quaternion algebra, not the
project's kinematics module) and compared with the end effector PyBullet itself
reported, which the log's ControlTick holds.
"""

from __future__ import annotations

import json
import math
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from typer.testing import CliRunner

from ffotsmc_cli.cli import app
from ffotsmc_cli.config.builtin import configs_dir
from ffotsmc_cli.logs import LogWriter, read_log
from ffotsmc_cli.logs.schema import TFMessageEncoder, encode_string

runner = CliRunner()
NEW_TOPICS = ("/robot_description", "/tf_static", "/tf", "/end_effector/actual", "/end_effector/desired")


def exact_iiwa_config(tmp_path: Path, seconds: float) -> Path:
    """The assembly task on the iiwa, shortened, with an exact encoder and no delay, so that
    the logged x is the pose PyBullet's end effector was computed from."""
    text = (configs_dir() / "sim-iiwa" / "assembly.toml").read_text()
    text = text.replace("[run]\n", f"[run]\nduration_s = {seconds}\n", 1)
    text = text.replace(
        "[trajectory]",
        "[plant.actuator]\nencoder_counts_per_rev = [0]\ndelay_samples = [0]\n\n[trajectory]",
        1,
    )
    text = re.sub(r'file = "\.\./\.\./trajectories/', f'file = "{configs_dir().parent}/trajectories/', text)
    cfg = tmp_path / "iiwa-short.toml"
    cfg.write_text(text)
    return cfg


@pytest.fixture(scope="module")
def arm_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("fox")
    log = tmp / "iiwa.mcap"
    res = runner.invoke(app, ["run", str(exact_iiwa_config(tmp, 0.5)), "--log", str(log), "-q"])
    assert res.exit_code == 0, res.stderr
    return log


def decoded(path: Path) -> dict[str, list[tuple[int, object]]]:
    """topic -> [(log_time, decoded message)], for every topic the decoder knows."""
    out: dict[str, list[tuple[int, object]]] = {}
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, msg in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append((message.log_time, msg))
    return out


def quat_matrix(q: object) -> np.ndarray:
    x, y, z, w = q.x, q.y, q.z, q.w  # type: ignore[attr-defined]
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def compose(edges: dict[str, tuple[str, np.ndarray]], root: str, frame: str) -> np.ndarray:
    """Pose of ``frame`` in ``root`` from child -> (parent, 4x4) edges."""
    pose = np.eye(4)
    while frame != root:
        parent, step = edges[frame]
        pose = step @ pose
        frame = parent
    return pose


def edges_of(msg: object) -> dict[str, tuple[str, np.ndarray]]:
    out = {}
    for tr in msg.transforms:  # type: ignore[attr-defined]
        m = np.eye(4)
        m[:3, :3] = quat_matrix(tr.transform.rotation)
        v = tr.transform.translation
        m[:3, 3] = (v.x, v.y, v.z)
        out[tr.child_frame_id] = (tr.header.frame_id, m)
    return out


def test_every_new_message_decodes_with_the_generic_ros2_decoder(arm_log: Path) -> None:
    msgs = decoded(arm_log)
    run = read_log(arm_log)
    assert run.end["status"] == "completed"
    for topic in NEW_TOPICS:
        assert topic in msgs, topic
    assert len(msgs["/robot_description"]) == 1 and len(msgs["/tf_static"]) == 1
    # 50 Hz of 500 ticks at 2 ms: every 10th tick.
    assert len(msgs["/tf"]) == len(msgs["/end_effector/actual"]) == len(msgs["/end_effector/desired"]) == 25
    with arm_log.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    counts = summary.statistics.channel_message_counts
    by_topic = {summary.channels[c].topic: n for c, n in counts.items()}
    for topic in NEW_TOPICS:  # nothing the decoder skipped: every message was decoded
        assert by_topic[topic] == len(msgs[topic]), topic
    schemas = {summary.channels[c].topic: summary.schemas[summary.channels[c].schema_id].name for c in counts}
    assert schemas["/tf"] == schemas["/tf_static"] == "tf2_msgs/msg/TFMessage"
    assert schemas["/robot_description"] == "std_msgs/msg/String"
    assert schemas["/end_effector/actual"] == "geometry_msgs/msg/PointStamped"
    # Stamps: the header stamp is the message's log time, on the tick's clock.
    t_tick = {int(ts) for ts, _ in msgs["/ffotsmc/tick"]}
    for ts, msg in msgs["/tf"]:
        assert ts in t_tick
        stamp = msg.transforms[0].header.stamp
        assert stamp.sec * 1_000_000_000 + stamp.nanosec == ts
    assert len(msgs["/tf"][0][1].transforms) == 7


def test_the_tf_chain_gives_the_logged_end_effector_to_a_micrometre(arm_log: Path) -> None:
    msgs = decoded(arm_log)
    run = read_log(arm_log)
    meta = run.meta
    static = edges_of(msgs["/tf_static"][0][1])
    root = ET.fromstring(msgs["/robot_description"][0][1].data)
    children = {j.find("child").get("link") for j in root.findall("joint")}  # type: ignore[union-attr]
    (root_link,) = [ln.get("name") for ln in root.findall("link") if ln.get("name") not in children]
    ticks_at = {int(ts): i for i, (ts, _) in enumerate(msgs["/ffotsmc/tick"])}
    ee_pts = {ts: m.point for ts, m in msgs["/end_effector/actual"]}
    desired = {ts: m.point for ts, m in msgs["/end_effector/desired"]}
    checked = 0
    for ts, msg in msgs["/tf"]:
        i = ticks_at[ts]
        edges = {**static, **edges_of(msg)}
        pose = compose(edges, root_link, "ffotsmc_end_effector")
        ee_logged = run.data["ee"][i]
        assert np.abs(pose[:3, 3] - ee_logged).max() < 1e-6, (i, pose[:3, 3], ee_logged)
        p = ee_pts[ts]
        assert np.allclose((p.x, p.y, p.z), ee_logged, atol=1e-12)
        pd = desired[ts]
        assert np.allclose((pd.x, pd.y, pd.z), run.data["ee_d"][i], atol=1e-12)
        checked += 1
    assert checked == 25
    assert meta["end_effector_link"] == static["ffotsmc_end_effector"][0]
    # The arm moved: the chain is not checked at one pose only.
    assert np.ptp(run.data["x"], axis=0).max() > 1e-3


def test_robot_description_parses_as_the_urdf_used(arm_log: Path) -> None:
    msgs = decoded(arm_log)
    run = read_log(arm_log)
    used = Path(run.meta["urdf"])
    got = ET.fromstring(msgs["/robot_description"][0][1].data)
    want = ET.fromstring(used.read_text())
    assert got.get("name") == want.get("name")

    def tree(el: ET.Element) -> list[tuple]:
        return [
            (j.get("name"), j.get("type"), j.find("parent").get("link"), j.find("child").get("link"))  # type: ignore[union-attr]
            for j in el.findall("joint")
        ]

    assert tree(got) == tree(want)
    assert [ln.get("name") for ln in got.findall("link")] == [ln.get("name") for ln in want.findall("link")]
    for a, b in zip(got.iter("origin"), want.iter("origin"), strict=True):
        assert a.attrib == b.attrib
    # Mesh paths: absolute file:// URIs of the files next to the URDF.
    meshes_got = [m.get("filename") for m in got.iter("mesh")]
    meshes_want = [m.get("filename") for m in want.iter("mesh")]
    assert meshes_got and len(meshes_got) == len(meshes_want)
    for g, w in zip(meshes_got, meshes_want, strict=True):
        assert g == (used.parent / w).resolve().as_uri()
    # /tf carries the driven joints, parent -> child links, in the URDF's order.
    movable = [j for j in got.findall("joint") if j.get("type") != "fixed"]
    assert [j.get("name") for j in movable] == json.loads(run.meta["urdf_joint_names"])
    links = [(j.find("parent").get("link"), j.find("child").get("link")) for j in movable]  # type: ignore[union-attr]
    assert [(tr.header.frame_id, tr.child_frame_id) for tr in msgs["/tf"][0][1].transforms] == links


def test_a_siso_run_has_no_arm_topics(tmp_path: Path) -> None:
    text = (configs_dir() / "siso" / "paper-fig3.toml").read_text()
    cfg = tmp_path / "s.toml"
    cfg.write_text(re.sub(r"(?m)^duration_s = .*$", "duration_s = 0.1", text))
    log = tmp_path / "s.mcap"
    assert runner.invoke(app, ["run", str(cfg), "--log", str(log), "-q"]).exit_code == 0
    run = read_log(log)
    assert not set(NEW_TOPICS) & set(run.topic_counts)
    assert "foxglove_topics" not in run.end


def test_add_channel_and_write_raw_keep_the_crash_guarantee(tmp_path: Path) -> None:
    """Another component's topic (e.g. CAN frames) through the generic API: its records
    go out before the chunk holding its messages, so a file cut after that chunk keeps them."""
    path = tmp_path / "raw.mcap"
    w = LogWriter(path, n_joints=1, with_ee=False, metadata={}, config_text="", start_time_ns=10**18,
                  chunk_size=4096)  # fmt: skip
    cid = w.add_channel("/extra/text", "std_msgs/msg/String", "string data\n")
    cid2 = w.add_channel("/extra/text2", "std_msgs/msg/String", "string data\n")
    z = np.zeros(1)
    for k in range(200):
        w.write(k, k * 0.002, [z] * 13, None, None, 0.002, 0.0, 0.0, False)
        w.write_raw(cid if k % 2 else cid2, w.last_time_ns, encode_string(f"tick {k}"), k)
    # Without finish: the process "died" here; the chunks written so far must hold the messages.
    size = path.stat().st_size
    cut = path.read_bytes()[:size]
    w.finish("completed")
    trunc = tmp_path / "cut.mcap"
    trunc.write_bytes(cut)
    run = read_log(trunc)
    assert run.truncated and run.topic_counts["/extra/text"] > 10
    full = decoded(path)
    assert [m.data for _, m in full["/extra/text"]][:2] == ["tick 1", "tick 3"]
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert (
        summary is not None and len([s for s in summary.schemas.values() if s.name.endswith("String")]) == 1
    )


def test_tf_encoder_layout_against_the_decoder() -> None:
    """Frame names of every length mod 4 and 8: the padding is right whatever they are."""
    from mcap.records import Schema

    from ffotsmc_cli.logs.schema import TF_MSGDEF, TF_SCHEMA

    frames = [("a", "bb"), ("ccc", "dddd"), ("eeeee", "f" * 6), ("g" * 7, "h" * 8)]
    enc = TFMessageEncoder(frames)
    rng = np.random.default_rng(1)
    t, r = rng.normal(size=(4, 3)), rng.normal(size=(4, 4))
    data = enc.encode(1_234_567_890_123, t, r)
    dec = DecoderFactory().decoder_for(
        "cdr", Schema(id=1, name=TF_SCHEMA, encoding="ros2msg", data=TF_MSGDEF.encode())
    )
    assert dec is not None
    msg = dec(data)
    for i, tr in enumerate(msg.transforms):
        assert (tr.header.frame_id, tr.child_frame_id) == frames[i]
        assert (tr.header.stamp.sec, tr.header.stamp.nanosec) == (1234, 567_890_123)
        v, q = tr.transform.translation, tr.transform.rotation
        assert np.array_equal([v.x, v.y, v.z], t[i]) and np.array_equal([q.x, q.y, q.z, q.w], r[i])
    assert not math.isnan(msg.transforms[0].transform.rotation.w)


def test_the_foxglove_layout_plots_what_the_log_holds(arm_log: Path) -> None:
    """docs/foxglove-layout.json: every plotted path names a topic of the log and a field its
    decoded messages have; the 3D panel shows the URDF topic; one tab per joint of the iiwa."""
    layout = json.loads((Path(__file__).parents[1] / "docs" / "foxglove-layout.json").read_text())
    msgs = {topic: m[0][1] for topic, m in decoded(arm_log).items()}
    panels = layout["configById"]
    paths = [p["value"] for pid, c in panels.items() if pid.startswith("Plot!") for p in c["paths"]]
    assert len(paths) > 7 * 6
    for path in paths:
        m = re.fullmatch(r"(/[\w/]+)\.([\w.]+)(?:\[(\d+)\])?", path)
        assert m, path
        topic, fields, index = m.groups()
        obj = msgs[topic]
        for name in fields.split("."):
            obj = getattr(obj, name)
        if index is not None:
            assert int(index) < len(obj), path  # type: ignore[arg-type]
    assert panels["3D!arm"]["topics"]["/robot_description"]["visible"]
    assert [t["title"] for t in panels["Tab!joints"]["tabs"]] == [f"joint {j}" for j in range(1, 8)]

    def leaves(node: object) -> list[str]:
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])  # type: ignore[index]

    shown = leaves(layout["layout"]) + [p for t in panels["Tab!joints"]["tabs"] for p in leaves(t["layout"])]
    assert sorted(shown) == sorted(panels) and len(set(shown)) == len(shown)  # every panel placed once
