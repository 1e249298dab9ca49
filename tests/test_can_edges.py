"""Frames that look like a drive's but are not: an extended-ID frame with a joint's
number, a second sender on a joint's ID, a frame of the wrong length; and what the
stop says after bus-off.

A third node on the run's virtual channel (:class:`Intruder`, as a misaddressed or
hostile node on a real bus) watches joint 3's feedback (0x183) and sends its own
frame after each one it sees, from ``FROM_S`` after the arm's first command on. Each stop must come within 3
periods of the first intruding frame: counted in ticks logged after it.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import can
import pytest

from conftest import write_config
from ffotsmc_cli.config import load_experiment
from ffotsmc_cli.logs import read_log
from ffotsmc_cli.plants.can.arm import ArmCodec
from ffotsmc_cli.plants.can.emulator import Emulator
from ffotsmc_cli.run import run_experiment
from test_can_config import can_config
from test_can_faults import FAULT_AT_S, assert_safe_stop, run_with_emulator

FROM_S = 0.3


class Intruder(threading.Thread):
    """Answers each of joint 3's feedback frames with a frame made by ``make(msg)``."""

    def __init__(self, plant, make) -> None:  # noqa: ANN001
        super().__init__(daemon=True)
        self.bus = can.Bus(interface="virtual", channel=plant.channel)
        self.make, self.stop_flag = make, threading.Event()
        self.first_ns: int | None = None
        self.sent = 0

    def run(self) -> None:
        # From the arm's first command frame (0x2NN) on: before it the run is still being
        # set up (a cold start compiles kernels), and a frame then is a fault at start-up.
        t0: float | None = None
        while not self.stop_flag.is_set():
            msg = self.bus.recv(0.05)
            if msg is None or msg.is_extended_id:
                continue
            if t0 is None and 0x200 <= msg.arbitration_id < 0x300:
                t0 = time.monotonic()
            if msg.arbitration_id != 0x183 or t0 is None or time.monotonic() - t0 < FROM_S:
                continue
            if self.first_ns is None:
                self.first_ns = time.time_ns()
            self.bus.send(self.make(msg))
            self.sent += 1

    def close(self) -> None:
        self.stop_flag.set()
        self.join(2.0)
        self.bus.shutdown()


def _run(tmp_path: Path, make):  # noqa: ANN001, ANN202
    text = can_config(duration_s=1.0, emulate="in_process = false")
    exp, text = load_experiment(write_config(tmp_path, text))
    em = Emulator.from_config(exp.plant, exp.run.sample_time_s).start()
    intruder = Intruder(exp.plant, make)
    intruder.start()
    try:
        res = run_experiment(exp, text, log_path=tmp_path / "run.mcap", progress=False)
    finally:
        em.stop()
        intruder.close()
    return res, read_log(tmp_path / "run.mcap"), intruder, exp


def _ticks_after(path: Path, t_ns: int) -> int:
    """Ticks logged (sent) after t_ns: the tick's log time is its wall-clock time."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        times = [m.log_time for _, _, m in make_reader(f).iter_messages(topics=["/ffotsmc/tick"])]
    assert times
    return sum(t > t_ns for t in times)


def test_an_extended_frame_with_a_joints_number_is_another_frame(tmp_path: Path) -> None:
    # 0x183 extended (29-bit) is not joint 3's 0x183 standard: ignored, counted.
    def make(msg: can.Message) -> can.Message:
        return can.Message(arbitration_id=0x183, is_extended_id=True, data=bytes(8))

    res, log, intruder, _ = _run(tmp_path, make)
    assert res.status == "completed", res.reason
    # (The intruder goes on a little after the arm's bus closed.)
    assert 100 < res.timing["foreign_frames"] <= intruder.sent
    assert res.timing["bad_frames"] == 0
    assert log.end["timing"] and '"foreign_frames"' in log.end["timing"]


def _spoof_disabled(plant):  # noqa: ANN001, ANN202
    codec = ArmCodec.from_config(plant)
    jf = codec.joints[2]

    def make(msg: can.Message) -> can.Message:
        # The real frame, status DISABLED: what a spoofer interleaves.
        sig = jf.feedback.decode(msg.data, decode_choices=False)
        sig[jf.names.status] = jf.disabled_code
        return can.Message(arbitration_id=0x183, is_extended_id=False, data=jf.feedback.encode(sig))

    return make


@pytest.mark.parametrize(
    "case,reason",
    [
        ("spoof", "joint3: two different frames 0x183 with sample counter "),
        ("dlc", "joint3: frame 0x183 with 4 data bytes, but JOINT3_FEEDBACK has 8"),
    ],
)
def test_a_second_sender_on_a_joints_id_is_a_safety_stop_within_3_periods(
    tmp_path: Path, case: str, reason: str
) -> None:
    text = can_config(duration_s=1.0, emulate="in_process = false")
    exp, _ = load_experiment(write_config(tmp_path, text, "probe.toml"))
    if case == "spoof":
        make = _spoof_disabled(exp.plant)
    else:

        def make(msg: can.Message) -> can.Message:
            return can.Message(arbitration_id=0x183, is_extended_id=False, data=bytes(msg.data[:4]))

    res, log, intruder, _ = _run(tmp_path, make)
    assert res.status == "safety_stop" and res.reason.startswith(reason), res.reason
    assert "\n" not in res.reason and log.end["reason"] == res.reason
    assert intruder.first_ns is not None
    assert _ticks_after(tmp_path / "run.mcap", intruder.first_ns) <= 3
    assert res.timing["hold_frames"] == 7 * 50  # the orderly stop still went out


def test_after_bus_off_no_frame_is_reported_as_sent(tmp_path: Path) -> None:
    res, log, em = run_with_emulator(
        tmp_path, faults=f'[[plant.emulate.faults]]\nkind = "bus_off"\nstart_s = {FAULT_AT_S}\n'
    )
    assert_safe_stop(res, log, em, "bus error: bus-off")
    # Bus-off: nothing the stop hands to the driver reaches a drive; it says so.
    assert res.timing["hold_frames"] == 0 and res.timing["disable_frames"] == 0
    hold = log.end["hold"]
    assert "0 safe-command frames" in hold and "then 0 enable = 0 frames, 51 send error(s)" in hold, hold
