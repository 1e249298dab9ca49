"""The raw CAN traffic in the log: /can/frames holds every frame on the bus, as a bus
analyser on the same virtual channel saw it, decoded by mcap_ros2 (can_msgs/msg/Frame);
``info --export-can`` writes it with python-can's writers, and python-can's own
``ASCReader`` / ``BLFReader`` read the same frames back."""

from __future__ import annotations

from pathlib import Path

import can
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from conftest import cli, write_config
from ffotsmc_cli.config import load_experiment
from ffotsmc_cli.logs import read_log
from ffotsmc_cli.logs.can_frames import FRAMES_TOPIC
from ffotsmc_cli.plants.can.emulator import Emulator
from ffotsmc_cli.run import run_experiment
from test_can_config import can_config


def _run(tmp_path: Path, extra_plant: str = "") -> tuple[Path, list[can.Message]]:
    """A short run against the emulator beside it, with an analyser on the channel."""
    # What these tests check is the frames, not the tracking: a stall of this process on
    # a shared machine must not end the run at the tracking bound before its frames exist.
    text = can_config(duration_s=0.4, emulate="in_process = false", extra_plant=extra_plant)
    text += "\n[limits]\ntracking_error_max = 3.0\n"
    exp, text = load_experiment(write_config(tmp_path, text))
    analyser = can.Bus(interface="virtual", channel=exp.plant.channel, receive_own_messages=False)
    em = Emulator.from_config(exp.plant, exp.run.sample_time_s).start()
    try:
        res = run_experiment(exp, text, log_path=tmp_path / "run.mcap", progress=False)
    finally:
        em.stop()
    seen = []
    while (msg := analyser.recv(0.0)) is not None:
        seen.append(msg)
    analyser.shutdown()
    assert res.status == "completed", res.reason
    return tmp_path / "run.mcap", seen


def _logged(path: Path) -> list:  # noqa: ANN401
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [m for _, _, _, m in reader.iter_decoded_messages(topics=[FRAMES_TOPIC])]


def test_every_frame_on_the_bus_is_in_the_log_and_exports_to_asc_and_blf(tmp_path: Path) -> None:
    path, seen = _run(tmp_path)
    frames = _logged(path)
    log = read_log(path)
    assert log.topic_schemas[FRAMES_TOPIC] == "can_msgs/msg/Frame" and not log.damaged

    # The analyser saw every frame of the run: the emulator's feedback (the arm's
    # rx, from when the arm's bus opened until it closed) and the arm's commands (tx).
    def key(fr) -> tuple:  # noqa: ANN001
        return (fr.id, bytes(fr.data[: fr.dlc]))

    tx = [f for f in frames if f.header.frame_id == "tx"]
    rx = [f for f in frames if f.header.frame_id == "rx"]
    cmd_ids = {0x200 + j for j in range(1, 8)}
    seen_tx = [(m.arbitration_id, bytes(m.data)) for m in seen if m.arbitration_id in cmd_ids]
    seen_rx = [(m.arbitration_id, bytes(m.data)) for m in seen if m.arbitration_id not in cmd_ids]
    assert [key(f) for f in tx] == seen_tx
    start = seen_rx.index(key(rx[0]))
    assert seen_rx[start : start + len(rx)] == [key(f) for f in rx]
    # 200 ticks of 7 commands, the 0.1 s hold, the 7 enable = 0 frames.
    assert len(tx) == 7 * (log.samples + 50 + 1)
    assert all(f.dlc == 4 for f in tx) and all(f.dlc == 8 and not f.is_extended for f in rx)

    for suffix, reader in ((".asc", can.ASCReader), (".blf", can.BLFReader)):
        out = tmp_path / f"frames{suffix}"
        r = cli("info", str(path), "--export-can", str(out), check_rc=0)
        assert f"wrote {len(frames)} frames" in r.stdout
        back = list(reader(str(out)))
        assert [(m.arbitration_id, bytes(m.data), m.is_rx) for m in back] == [
            (f.id, bytes(f.data[: f.dlc]), f.header.frame_id == "rx") for f in frames
        ]
        t0 = frames[0].header.stamp.sec + frames[0].header.stamp.nanosec * 1e-9
        for m, f in zip(back[:50], frames[:50], strict=True):
            t = f.header.stamp.sec + f.header.stamp.nanosec * 1e-9
            assert m.timestamp - back[0].timestamp == pytest.approx(t - t0, abs=2e-6)
        # Never replaced.
        r = cli("info", str(path), "--export-can", str(out))
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and "never replaced" in r.stderr


def test_frames_can_be_left_out_and_export_says_why(tmp_path: Path) -> None:
    path, _ = _run(tmp_path, extra_plant="log_frames = false")
    assert FRAMES_TOPIC not in read_log(path).topic_counts
    r = cli("info", str(path), "--export-can", str(tmp_path / "x.asc"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "has no /can/frames" in r.stderr
    r = cli("info", str(path), "--export-can", str(tmp_path / "x.txt"))
    assert r.returncode == 2 and ".asc or .blf" in r.stderr
