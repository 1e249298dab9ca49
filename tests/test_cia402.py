"""CiA 402 drives through python-canopen, against emulated drives (canopen LocalNodes)
on the virtual bus: the whole configuration over SDO, NMT and the state machine, the
task tracked as the DBC arm tracks it, and every fault of the DBC emulator's set
ending in a safety stop with its reason.

Stops are counted in ticks logged after the emulated fault first acted: a fault
signalled by a frame (EMCY, the statusword, bus-off) within 3 periods, a timeout
(heartbeat) within its limit plus 3 periods.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from mcap.reader import make_reader

from conftest import ROOT, emulated_iiwa_text, write_config
from ffotsmc_cli.config import ConfigError, load_experiment
from ffotsmc_cli.logs import read_log
from ffotsmc_cli.plants.can.cia402 import drive_state
from ffotsmc_cli.plants.can.cia402_emulator import SW, Cia402Emulator, next_state
from ffotsmc_cli.run import run_experiment
from test_can_config import DBC, can_config

FAULT_AT_S = 0.4
HEARTBEAT_TIMEOUT_S = 0.1


def cia402_config(**kw) -> str:  # noqa: ANN003
    """The DBC tests' decoupled seven-joint arm, as CiA 402 drives."""
    text = can_config(**kw)
    return text.replace(
        f'dbc = "{DBC.as_posix()}"',
        f'protocol = "cia402"\ncia402 = {{ heartbeat_ms = 10, heartbeat_timeout_s = {HEARTBEAT_TIMEOUT_S} }}',
    )


def test_the_state_machine_of_the_emulated_drive_follows_cia402() -> None:
    st = "switch on disabled"
    for cw, want in ((0x06, "ready to switch on"), (0x07, "switched on"), (0x0F, "operation enabled"),
                     (0x07, "switched on"), (0x0F, "operation enabled"), (0x06, "ready to switch on"),
                     (0x00, "switch on disabled")):  # fmt: skip
        st = next_state(st, cw, 0)
        assert st == want and drive_state(SW[st]) == st
    assert next_state("fault", 0x80, 0x00) == "switch on disabled"
    assert next_state("fault", 0x80, 0x80) == "fault"  # a reset is an edge
    assert drive_state(SW["fault"]) == "fault"


def _run(tmp_path: Path, faults: str = "", duration_s: float = 1.0):  # noqa: ANN202
    text = cia402_config(duration_s=duration_s, emulate="in_process = false", faults=faults)
    exp, text = load_experiment(write_config(tmp_path, text))
    em = Cia402Emulator.from_config(exp.plant, exp.run.sample_time_s).start()
    try:
        res = run_experiment(exp, text, log_path=tmp_path / "run.mcap", progress=False)
    finally:
        em.stop()
    return res, read_log(tmp_path / "run.mcap"), em


def _ticks_after(path: Path, t_ns: int) -> int:
    with open(path, "rb") as f:
        times = [m.log_time for _, _, m in make_reader(f).iter_messages(topics=["/ffotsmc/tick"])]
    return sum(t > t_ns for t in times)


def test_cia402_run_configures_the_drives_and_tracks(tmp_path: Path) -> None:
    res, log, em = _run(tmp_path)
    assert res.status == "completed", res.reason
    assert log.meta["protocol"] == "cia402" and log.meta["node_ids"] == "1,2,3,4,5,6,7"
    # What the master wrote by SDO is in the drives' object dictionaries.
    d = em.drives[2]
    assert d.node.sdo[0x6060].raw == 10 and d.node.sdo[0x1017].raw == 10 and d.node.sdo[0x1006].raw == 2000
    assert [cob for cob, _ in d.rpdo] == [0x203] and [cob for cob, _ in d.tpdo] == [0x183, 0x283]
    assert [e[0] for e in d.rpdo[0][1]] == [0x6040, 0x6071]
    assert [e[0] for e in d.tpdo[0][1]] == [0x6041, 0x6064] and [e[0] for e in d.tpdo[1][1]] == [
        0x606C,
        0x6077,
    ]
    # One SYNC per tick (plus the start's state machine and the stop), and the
    # arm advanced once per enabled SYNC; the stop shut the drives down.
    assert em.steps >= log.samples and all(dr.state == "ready to switch on" for dr in em.drives)
    assert max(res.mae.values()) < 1.0
    assert log.topic_counts["/can/frames"] > 14 * log.samples


@pytest.mark.parametrize(
    "kind,fault,reason,ticks",
    [
        ("drive_fault", 'kind = "drive_fault"\njoint = 3', "joint3 drive EMCY 0x2310", 3),
        ("bus_off", 'kind = "bus_off"', "bus error: bus-off", 3),
        (
            "silent",
            'kind = "silent"\njoint = 3',
            "joint3: no heartbeat for ",
            round(HEARTBEAT_TIMEOUT_S / 0.002) + 3,
        ),
    ],
)
def test_every_fault_ends_in_a_safety_stop(
    tmp_path: Path, kind: str, fault: str, reason: str, ticks: int
) -> None:
    res, log, em = _run(tmp_path, faults=f"[[plant.emulate.faults]]\n{fault}\nstart_s = {FAULT_AT_S}\n")
    assert res.status == "safety_stop" and res.reason.startswith(reason), res.reason
    assert "\n" not in res.reason and log.end["reason"] == res.reason
    assert res.samples * 0.002 > 0.5 * FAULT_AT_S  # it ran normally up to the fault
    assert _ticks_after(tmp_path / "run.mcap", em.fault_seen_ns[kind]) <= ticks


def test_a_drive_in_fault_at_the_start_is_refused(tmp_path: Path) -> None:
    res, log, em = _run(tmp_path, faults='[[plant.emulate.faults]]\nkind = "drive_fault"\njoint = 2\n')
    assert res.status == "safety_stop" and res.samples == 0
    assert res.reason.startswith("startup: joint2 drive reports FAULT"), res.reason
    assert em.steps == 0


def test_bad_cia402_configs_are_one_line(tmp_path: Path) -> None:
    from test_can_config import _parse

    passwd = 'eds = "/etc/passwd", heartbeat_ms = 10,'
    cases = [
        (
            lambda t: t.replace("heartbeat_ms = 10,", "node_ids = [1, 1, 2, 3, 4, 5, 6], heartbeat_ms = 10,"),
            "plant.cia402.node_ids: expected 7 distinct node IDs",
        ),
        (
            lambda t: t.replace("torque_limit = 30.0", "torque_limit = 40.0"),
            "beyond the INTEGER16 target torque",
        ),
        (
            lambda t: t.replace('protocol = "cia402"', f'protocol = "cia402"\ndbc = "{DBC.as_posix()}"'),
            "plant.dbc: not used",
        ),
        (lambda t: t.replace("heartbeat_ms = 10,", passwd), "plant.cia402.eds"),
    ]
    for edit, words in cases:
        with pytest.raises(ConfigError) as err:
            _parse(edit(cia402_config()), tmp_path)
        assert words in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_emulated_cia402_iiwa_tracks_the_assembly_task_as_the_dbc_arm(tmp_path: Path) -> None:
    """configs/can/emulated-iiwa-cia402.toml against configs/can/emulated-iiwa.toml on
    the first 3 s of the assembly task: the mean MAE over the joints within 5 %
    (the whole 37.5 s task: docs/can.md section 8)."""
    maes = {}
    for name in ("emulated-iiwa", "emulated-iiwa-cia402"):
        text = emulated_iiwa_text(3.0)
        if name.endswith("cia402"):
            text = (ROOT / "configs" / "can" / f"{name}.toml").read_text()
            text = text.replace("[run]\n", "[run]\nduration_s = 3.0\n").replace(
                '"../../trajectories/assembly.toml"',
                f'"{(ROOT / "trajectories" / "assembly.toml").as_posix()}"',
            )
        exp, text = load_experiment(write_config(tmp_path, text, f"{name}.toml"))
        res = run_experiment(exp, text, log_path=tmp_path / f"{name}.mcap", progress=False)
        assert res.status == "completed", (name, res.reason)
        maes[name] = sum(res.mae.values()) / len(res.mae)
    assert maes["emulated-iiwa-cia402"] == pytest.approx(maes["emulated-iiwa"], rel=0.05), maes
