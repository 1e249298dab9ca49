"""The CAN plant's config: shipped configs load, bad values give one clear line.

Also home of :func:`can_config`, the experiment text the other CAN tests run:
seven decoupled joints of eq. (36) with the paper's Mo, Co (a gravity-like bias on
joints 2, 4, 6) behind the shipped DBC, on a virtual channel of its own.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest

from conftest import ROOT, cli, write_config
from ffotsmc_cli.config import ConfigError, load_experiment, parse_experiment

DBC = ROOT / "configs" / "can" / "ffotsmc-arm.dbc"
_channels = itertools.count()

MO = [0.213, 1.159, 0.171, 0.328, 0.0643, 0.057, 0.0640]
CO = [2.47, 10.359, 0.849, 2.210, 0.555, 0.560, 0.560]


def can_config(
    *,
    duration_s: float = 2.0,
    emulate: str = "in_process = true",
    faults: str = "",
    extra_plant: str = "",
    # 0.5 s: the watchdog measures time, and a shared test machine stalls this
    # process (loop and in-process emulator alike) for 100 ms and more.
    watchdog: str = "feedback_timeout_periods = 250",
    channel: str | None = None,
    realtime: str = 'priority = 0\nlock_memory = false\noverrun = "slip"',
) -> str:
    """A complete CAN experiment (see the module docstring); TOML text."""
    channel = channel or f"test-can-{next(_channels)}"
    joints = ",\n".join("  { counts_per_rev = 262144, command_scale = 1000 }" for _ in range(7))
    return f"""
name = "can-test"
[run]
sample_time_s = 0.002
duration_s = {duration_s}

[plant]
type = "can"
interface = "virtual"
channel = "{channel}"
dbc = "{DBC.as_posix()}"
joints = [
{joints},
]
{extra_plant}

[plant.safety]
torque_limit = 30.0
# Generous: a shared test machine can stall this process for tens of ms, and the
# controller then answers a jump of the reference (the limit tests lower these).
velocity_limit = 10.0
position_min = -3.0
position_max = 3.0

[plant.watchdog]
{watchdog}

[plant.realtime]
{realtime}

[plant.emulate]
{emulate}
# A shared test machine can stall this process; the drives must not brake then,
# and the simulated time pauses with it (as the loop slips, realtime.overrun).
command_timeout_s = 0.5
catch_up = false

[plant.emulate.plant]
type = "decoupled"
m = {MO}
c = {CO}
bias = [0.0, 3.0, 0.0, 1.5, 0.0, 0.3, 0.0]

{faults}

[trajectory]
type = "sine"
amplitude = 0.1
frequency_hz = 0.25

[controller]
variant = "FFOTSMCSPO"
# eta = lambda1 = 5: tolerates six periods of extra delay in lock-step (the
# paper's 14..100 do not tolerate one), and a shared test machine delays frames.
lambda1 = 5.0
eta = 5.0
k1 = [10, 7, 8, 7.5, 8, 9.5, 10]
k2 = [0.14, 0.15, 0.21, 0.165, 0.4, 0.25, 0.31]
k3 = [0.01, 0.03, 0.01, 0.02, 0.01, 0.02, 0.1]
Mo = {MO}
Co = {CO}
torque_limit = 10.0

[controller.orders.FFOTSMCSPO]
beta = [0.9, 0.93, 0.92, 0.93, 0.9, 0.92, 0.9]
alpha = 0.7
r1 = [0.9, 0.9, 0.9, 0.89, 0.9, 0.89, 0.9]
r2 = [0.9, 0.9, 0.9, 0.89, 0.9, 0.89, 0.9]
"""


def _parse(text: str, tmp_path: Path):
    import tomllib

    return parse_experiment(tomllib.loads(text), "exp.toml", tmp_path)


@pytest.mark.parametrize("name", ["paper-robot.toml", "emulated-iiwa.toml"])
def test_shipped_can_configs_validate(name: str) -> None:
    exp, _ = load_experiment(ROOT / "configs" / "can" / name)
    assert exp.plant.type == "can" and exp.n_joints == 7
    assert Path(exp.plant.dbc).is_file()
    proc = cli("validate", str(ROOT / "configs" / "can" / name), check_rc=0)
    assert "7 joints" in proc.stdout


def test_paper_robot_has_the_papers_numbers() -> None:
    exp, text = load_experiment(ROOT / "configs" / "can" / "paper-robot.toml")
    c = exp.controller
    assert c.Mo == MO and c.Co == CO  # section 2.1
    assert c.eta == [21, 14, 35.5, 20, 100, 34, 31] and c.lambda1 == c.eta  # section 4.2.1
    o = c.orders["FFOTSMCSPO"]
    assert o.beta == [0.9, 0.93, 0.92, 0.93, 0.9, 0.92, 0.9]
    assert o.r1 == o.r2 == [0.9, 0.9, 0.9, 0.89, 0.9, 0.89, 0.9]
    assert o.alpha == [0.7] and "assumed from Table 1" in text


def test_emulate_true_is_the_default_emulator(tmp_path: Path) -> None:
    text = can_config(extra_plant="emulate = true")
    text = text[: text.index("[plant.emulate]")] + text[text.index("[trajectory]") :]
    exp = _parse(text, tmp_path)
    assert exp.plant.emulate is not None and exp.plant.emulate.in_process
    assert exp.plant.emulate.plant.type == "pybullet"  # the default emulated arm


def test_n_joints_comes_from_the_joint_tables(tmp_path: Path) -> None:
    exp = _parse(can_config(), tmp_path)
    assert exp.plant.n_joints == 7
    assert exp.plant.joint_names == [f"joint{j}" for j in range(1, 8)]


BAD = [
    (
        "counts",
        lambda t: t.replace("counts_per_rev = 262144", "counts_per_rev = -5", 3).replace(
            "counts_per_rev = -5", "counts_per_rev = 262144", 2
        ),
        "plant.joints[2].counts_per_rev: must be > 0 (given: -5)",
    ),
    (
        "scale",
        lambda t: t.replace("command_scale = 1000", "command_scale = 0", 1),
        "plant.joints[0].command_scale: must be > 0 (given: 0)",
    ),
    (
        "sign",
        lambda t: t.replace("command_scale = 1000 }", "command_scale = 1000, sign = 2 }", 1),
        "plant.joints[0].sign: must be 1 or -1 (given: 2)",
    ),
    (
        "torque_len",
        lambda t: t.replace("torque_limit = 30.0", "torque_limit = [30.0, 20.0, 10.0]"),
        "plant.safety.torque_limit: expected 1 or 7 values (one per joint), got 3",
    ),
    (
        "velocity_neg",
        lambda t: t.replace("velocity_limit = 10.0", "velocity_limit = [5, 5, 5, -1, 5, 5, 5]"),
        "plant.safety.velocity_limit[3]: must be > 0 (given: -1)",
    ),
    (
        "pos_order",
        lambda t: t.replace("position_min = -3.0", "position_min = 3.0"),
        "plant.safety.position_min[0]: must be < position_max[0]",
    ),
    ("dbc_missing", lambda t: t.replace(DBC.as_posix(), "nowhere.dbc"), "DBC file not found"),
    (
        "fault_joint",
        lambda t: t.replace(
            "\n\n\n[trajectory]", '\n[[plant.emulate.faults]]\nkind = "silent"\njoint = 9\n\n[trajectory]'
        ),
        "plant.emulate.faults[0].joint: must be a joint number 1..7 (given: 9)",
    ),
    (
        "sync_skip",
        lambda t: t.replace('overrun = "slip"', 'overrun = "skip"').replace(
            "in_process = true", 'in_process = true\nclock = "sync"'
        ),
        'plant.realtime.overrun: must be "slip" with plant.emulate.clock = "sync"',
    ),
    (
        "clock",
        lambda t: t.replace("in_process = true", 'in_process = true\nclock = "lockstep"'),
        "plant.emulate.clock",
    ),
    ("unknown_key", lambda t: t.replace("[plant.safety]", "[plant.safety]\ntorque_limt = 3"), "unknown key"),
    (
        "ctrl_len",
        lambda t: t.replace("k1 = [10, 7, 8, 7.5, 8, 9.5, 10]", "k1 = [10, 7]"),
        "controller.k1: expected 1 or 7 values",
    ),
]


@pytest.mark.parametrize("case,edit,words", BAD, ids=[b[0] for b in BAD])
def test_bad_can_config_is_one_line_exit_2(tmp_path: Path, case: str, edit, words: str) -> None:  # noqa: ANN001
    text = edit(can_config())
    with pytest.raises(ConfigError) as err:
        _parse(text, tmp_path)
    msg = str(err.value)
    assert words in msg and "\n" not in msg, msg


def test_bad_can_config_through_the_cli(tmp_path: Path) -> None:
    text = BAD[0][1](can_config())
    path = write_config(tmp_path, text)
    for args in (("validate", str(path)), ("run", str(path)), ("emulate", str(path))):
        proc = cli(*args)
        assert proc.returncode == 2, (args, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and "plant.joints[2].counts_per_rev: must be > 0 (given: -5)" in lines[0]
        assert "Traceback" not in proc.stderr


def test_unknown_interface_and_bad_dbc_signal_are_one_line_exit_2(tmp_path: Path) -> None:
    path = write_config(tmp_path, can_config().replace('interface = "virtual"', 'interface = "no-such-bus"'))
    proc = cli("run", str(path), "--log", str(tmp_path / "x.mcap"))
    assert proc.returncode == 2 and "plant.interface" in proc.stderr and "no-such-bus" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    path = write_config(tmp_path, can_config(extra_plant='[plant.signals]\nvelocity = "J{j}_SPEED"'))
    proc = cli("run", str(path), "--log", str(tmp_path / "y.mcap"))
    assert proc.returncode == 2 and "J1_SPEED" in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_torque_limit_beyond_the_dbc_range_is_refused(tmp_path: Path) -> None:
    # 40 N m at 1000 units per N m is 40,000 units: more than J{j}_TORQUE's int16.
    path = write_config(tmp_path, can_config().replace("torque_limit = 30.0", "torque_limit = 40.0"))
    proc = cli("run", str(path), "--log", str(tmp_path / "x.mcap"))
    assert proc.returncode == 2 and "plant.safety.torque_limit[0]" in proc.stderr, proc.stderr


def test_emulate_on_a_non_can_config_is_exit_2() -> None:
    proc = cli("emulate", str(ROOT / "configs" / "siso" / "paper-fig3.toml"))
    assert proc.returncode == 2 and "needs a CAN config" in proc.stderr


# --- what the DBC can carry, and a complete mapping ---------------------------------------


def test_velocity_limit_beyond_what_the_velocity_signal_carries_is_refused(tmp_path: Path) -> None:
    # 22-bit encoders: J{j}_VELOCITY (int16 x 16 counts/s) tops out at 0.785 rad/s,
    # so a 10 rad/s limit could never trip; a reading would sit at the rail.
    # Refused when the config is read (validate), long before the bus opens.
    with pytest.raises(ConfigError) as err:
        _parse(can_config().replace("counts_per_rev = 262144", "counts_per_rev = 4194304"), tmp_path)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith(
        "exp.toml: plant.safety.velocity_limit[0]: 10 rad/s is 6.67544e+06 counts/s at counts_per_rev 4194304"
    ), msg
    assert "J1_VELOCITY carries [-524288, 524272] counts/s" in msg and "(0.7068 rad/s)" in msg, msg


SIGNAL_MAPS = [
    (
        "unmapped_command_signal",
        '[plant.signals]\nenable = ""',
        "plant.signals (joint 1): message JOINT1_COMMAND of ",
        "has signal(s) J1_ENABLE that [plant.signals] does not map",
    ),
    (
        "shared_command_frame",
        '[plant.signals]\ncommand_message = "JOINT1_COMMAND"\ncommand = "J1_TORQUE"\n'
        'enable = "J1_ENABLE"\ncommand_counter = "J1_CMD_COUNTER"',
        "plant.signals: joints 1 and 2 share the command message JOINT1_COMMAND (ID 0x201)",
        "each joint needs a command frame of its own",
    ),
    (
        "one_signal_two_roles",
        '[plant.signals]\nenable = "J{j}_CMD_COUNTER"',
        "plant.signals (joint 1): enable and command_counter both name signal 'J1_CMD_COUNTER'",
        "JOINT1_COMMAND",
    ),
]


@pytest.mark.parametrize("case,table,start,words", SIGNAL_MAPS, ids=[c[0] for c in SIGNAL_MAPS])
def test_signal_mapping_is_checked_when_the_codec_is_built(
    tmp_path: Path, case: str, table: str, start: str, words: str
) -> None:
    """Not at the first send, inside the loop: a cantools KeyError there, or two
    joints silently driven by one frame. Refused when the config is read (validate)."""
    with pytest.raises(ConfigError) as err:
        _parse(can_config(extra_plant=table), tmp_path)
    msg = str(err.value)
    assert msg.startswith("exp.toml: " + start) and words in msg and "\n" not in msg, msg


def test_unmapped_feedback_signal_is_fine_for_the_loop_not_for_the_emulator(tmp_path: Path) -> None:
    from ffotsmc_cli.plants.can.arm import ArmCodec
    from ffotsmc_cli.plants.can.emulator import Emulator

    # Without an in-process emulator the loop decodes the frames fine (J{j}_COUNTER
    # ignored: every frame is fresh) ...
    text = can_config(extra_plant='[plant.signals]\ncounter = ""', emulate="in_process = false")
    exp = _parse(text, tmp_path)
    ArmCodec.from_config(exp.plant)
    # ... but the emulated robot cannot encode its frames: standalone it refuses to
    # start, and in-process the config is refused when read (validate).
    with pytest.raises(ConfigError) as err:
        Emulator.from_config(exp.plant, exp.run.sample_time_s)
    assert "J1_COUNTER" in str(err.value) and "cannot encode its feedback frame" in str(err.value)
    with pytest.raises(ConfigError) as err:
        _parse(can_config(extra_plant='[plant.signals]\ncounter = ""'), tmp_path)
    assert "J1_COUNTER" in str(err.value) and "cannot encode its feedback frame" in str(err.value)


def test_incomplete_mapping_through_the_cli_is_one_line_exit_2(tmp_path: Path) -> None:
    path = write_config(tmp_path, can_config(extra_plant='[plant.signals]\nenable = ""'))
    proc = cli("run", str(path), "--log", str(tmp_path / "x.mcap"))
    assert proc.returncode == 2 and "J1_ENABLE" in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr
    assert not (tmp_path / "x.mcap").exists()


# --- `ffotsmc emulate` must not fall back to a real arm's bus ------------------------------


def test_emulate_refuses_a_real_arms_bus_unless_told(tmp_path: Path) -> None:
    """paper-robot.toml names socketcan can0 and has no [plant.emulate]: the emulator
    would send encoder frames with the drives' IDs there."""
    paper = str(ROOT / "configs" / "can" / "paper-robot.toml")
    proc = cli("emulate", paper, "--duration", "0.1")
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert "no [plant.emulate]" in lines[0] and "socketcan can0" in lines[0] and "--interface" in lines[0]
    # Named explicitly, it runs (here on a virtual channel of its own).
    proc = cli("emulate", paper, "--interface", "virtual", "--channel", "x-emulate", "--duration", "0.2")
    assert proc.returncode == 0, proc.stderr
    assert "feedback tx" in proc.stdout


def test_emulator_bus_receive_error_ends_its_run_with_the_error(tmp_path: Path) -> None:
    """A bus that fails under the standalone emulator: stats.error, no exception
    (``ffotsmc emulate`` prints it as one line, exit 1)."""
    from ffotsmc_cli.plants.can.emulator import Emulator

    exp = _parse(can_config(emulate="in_process = false"), tmp_path)
    em = Emulator.from_config(exp.plant, exp.run.sample_time_s)
    em.bus.shutdown()  # python-can: any operation on it now raises CanOperationError
    st = em.run(duration_s=1.0)
    em.close()
    assert st.error.startswith("bus error: receive failed: Cannot operate on a closed bus"), st.error
    assert st.ticks == 1  # it stopped at once, not after duration_s
