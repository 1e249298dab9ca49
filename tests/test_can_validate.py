"""`validate` checks everything about a CAN config that `run` would refuse before its
bus opens (the DBC, the signal mapping and its templates, the limits against the
DBC's signals, the interface name) without opening a bus: one line, exit 2.
And python-can's own configuration (``~/.canrc``, ``CAN_INTERFACE``/``CAN_CHANNEL``)
fills in an interface and channel the config leaves out."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import cli, write_config
from ffotsmc_cli.logs import read_log
from test_can_config import DBC, can_config


def _bad_dbc(tmp_path: Path, kind: str) -> str:
    if kind == "passwd":
        return "/etc/passwd"
    p = tmp_path / f"{kind}.dbc"
    text = DBC.read_text()
    p.write_text("" if kind == "empty" else text[: len(text) // 2])
    return p.as_posix()


CASES = [
    (
        "dbc_passwd",
        lambda t, d: t.replace(DBC.as_posix(), _bad_dbc(d, "passwd")),
        "plant.dbc: cannot read /etc/passwd",
    ),
    (
        "dbc_empty",
        lambda t, d: t.replace(DBC.as_posix(), _bad_dbc(d, "empty")),
        "plant.dbc: cannot read",
    ),
    (
        "dbc_truncated",
        lambda t, d: t.replace(DBC.as_posix(), _bad_dbc(d, "truncated")),
        "plant.dbc: cannot read",
    ),
    (
        "template_unknown_field",
        lambda t, d: t.replace(
            "[plant.safety]", '[plant.signals]\nposition = "J{k}_POSITION"\n\n[plant.safety]'
        ),
        "plant.signals.position: bad template 'J{k}_POSITION' (unknown field {k})",
    ),
    (
        "template_open_brace",
        lambda t, d: t.replace("[plant.safety]", '[plant.signals]\nposition = "J{"\n\n[plant.safety]'),
        "plant.signals.position: bad template 'J{'",
    ),
    (
        "signal_missing",
        lambda t, d: t.replace(
            "[plant.safety]", '[plant.signals]\nvelocity = "J{j}_SPEED"\n\n[plant.safety]'
        ),
        "signal 'J1_SPEED' is not in message JOINT1_FEEDBACK",
    ),
    (
        "torque_beyond_dbc",
        lambda t, d: t.replace("torque_limit = 30.0", "torque_limit = 40.0"),
        "plant.safety.torque_limit[0]: 40 N m is 40000 drive units (command_scale 1000), beyond what "
        "J1_TORQUE",
    ),
    (
        "interface_unknown",
        lambda t, d: t.replace('interface = "virtual"', 'interface = "no-such-bus"'),
        "plant.interface: python-can has no interface 'no-such-bus' (it has: ",
    ),
]


@pytest.mark.parametrize("case,edit,words", CASES, ids=[c[0] for c in CASES])
def test_validate_refuses_what_run_would_refuse(tmp_path: Path, case: str, edit, words: str) -> None:  # noqa: ANN001
    path = write_config(tmp_path, edit(can_config(), tmp_path))
    proc = cli("validate", str(path))
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert words in lines[0], lines[0]


def test_validate_opens_no_bus(tmp_path: Path) -> None:
    # A SocketCAN channel that does not exist: validate says ok (it opens nothing),
    # run refuses when it tries to open the bus.
    text = can_config(emulate="in_process = false").replace(
        'interface = "virtual"', 'interface = "socketcan"'
    )
    text = text.replace('channel = "test-can-', 'channel = "nocan-')
    path = write_config(tmp_path, text)
    ok = cli("validate", str(path))
    assert ok.returncode == 0 and ok.stdout.startswith("ok: "), ok.stderr
    run = cli("run", str(path), "--log", str(tmp_path / "x.mcap"))
    assert run.returncode == 2 and "cannot open python-can interface 'socketcan'" in run.stderr, run.stderr


def _cli(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    """``ffotsmc ARGS`` in a new process with exactly this environment."""
    return subprocess.run(
        [sys.executable, "-m", "ffotsmc_cli.cli", *args], env=env, capture_output=True, text=True, timeout=300
    )


def _without_bus(text: str) -> str:
    lines = [ln for ln in text.splitlines() if not ln.startswith(("interface = ", "channel = "))]
    return "\n".join(lines) + "\n"


def test_canrc_and_can_environment_fill_in_the_bus(tmp_path: Path) -> None:
    """~/.canrc names the bus: the in-process emulated run goes over it and its log
    says which; CAN_INTERFACE/CAN_CHANNEL override the file, as in python-can."""
    home = tmp_path / "home"
    home.mkdir()
    (home / ".canrc").write_text("[default]\ninterface = virtual\nchannel = from-canrc\n")
    path = write_config(tmp_path, _without_bus(can_config(duration_s=0.2)))
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    # The compiled kernels' cache stays where it is (it is found through HOME otherwise,
    # and a new HOME would compile every kernel again): this is about ~/.canrc.
    env.setdefault("XDG_CACHE_HOME", str(Path.home() / ".cache"))
    env["HOME"] = str(home)
    proc = _cli("run", str(path), "--log", str(tmp_path / "r.mcap"), "-q", env=env)
    assert proc.returncode == 0, proc.stderr
    log = read_log(tmp_path / "r.mcap")
    assert log.meta["interface"] == "virtual" and log.meta["channel"] == "from-canrc"
    # The environment before the file; a config's own channel before both.
    env.update(CAN_INTERFACE="virtual", CAN_CHANNEL="from-env")
    proc = _cli("run", str(path), "--log", str(tmp_path / "e.mcap"), "-q", env=env)
    assert proc.returncode == 0, proc.stderr
    assert read_log(tmp_path / "e.mcap").meta["channel"] == "from-env"
    # Nothing anywhere: one line, exit 2, at validate already.
    empty = tmp_path / "empty-home"
    empty.mkdir()
    bare = {k: v for k, v in env.items() if not k.startswith("CAN_")}
    bare["HOME"] = str(empty)
    proc = _cli("validate", str(path), env=bare)
    assert proc.returncode == 2 and "plant.interface: not given" in proc.stderr, proc.stderr
