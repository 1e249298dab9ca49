"""Bad input through the real command line: one line on stderr and exit 2, found
before any work starts; and the rough edges of a first session (help, variants).

Grouped by kind: input that used to end in an internal error (file names too long,
nested or huge ``--set`` values, ports, sweep axes, unwritable outputs); bad input
found only after the work ran; click's usage errors, which printed three lines;
and what a new user sees (``--help`` summaries, the variants a config offers).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from conftest import PAPER_FIG3, cli, write_config
from ffotsmc_cli.cli import app

runner = CliRunner()
FIG3 = str(PAPER_FIG3)
LONG = "a" * 300


def cli_env(*args: str, cwd: Path, timeout: float = 300, **env: str) -> subprocess.CompletedProcess:
    """``ffotsmc ARGS`` in a new process, with ``env`` added to the environment."""
    full = dict(os.environ, PYTHONUNBUFFERED="1", COLUMNS="120", **env)
    return subprocess.run(
        [sys.executable, "-m", "ffotsmc_cli.cli", *args],
        cwd=cwd,
        env=full,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def one_line(args: list[str]) -> str:
    """The single stderr line of a command that must refuse its input with exit 2."""
    res = runner.invoke(app, args)
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code == 2, res.output
    assert len(lines) == 1 and lines[0].startswith("error: "), res.output
    assert "internal error" not in res.output and "Traceback" not in res.output, res.output
    return lines[0]


# -- usage errors: one line, not click's Usage / Try / Error --------------------------


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["run", FIG3, "--bogus"], "No such option: --bogus"),
        (["compare"], "Missing argument 'INPUTS'"),
        (["compare", FIG3, "--jobs", "0"], "'--jobs'"),
        (["sweep", "run", "--bogus"], "No such option: --bogus"),
        (["run", FIG3, "--foxglove-port", "0"], "'--foxglove-port'"),
        (["run", FIG3, "--web-port", "70000"], "'--web-port'"),
        (["run", FIG3, "--grpc-port", "-5"], "'--grpc-port'"),
    ],
)
def test_usage_errors_are_one_line(args, words):
    line = one_line(args)
    assert words in line and "-h'" in line, line


def test_usage_error_in_a_new_process():
    proc = cli("compare", FIG3, "--jobs", "0")
    assert proc.returncode == 2 and proc.stdout == "", proc
    assert len(proc.stderr.splitlines()) == 1 and proc.stderr.startswith("error: "), proc.stderr


# -- internal errors that were the input's fault -------------------------------------


def test_file_names_too_long(tmp_path):
    assert "no config file can have this name" in one_line(["validate", str(tmp_path / f"{LONG}.toml")])
    line = one_line(["run", FIG3, "-q", "--log", str(tmp_path / f"{LONG}.mcap")])
    assert line.startswith("error: --log: ") and "at most 255" in line
    bad = write_config(
        tmp_path,
        PAPER_FIG3.read_text().replace(
            '[trajectory]\ntype = "constant"\nposition = 0.0',
            f'[trajectory]\ntype = "csv"\nfile = "{LONG}.csv"',
        ),
    )
    assert "trajectory" in one_line(["validate", str(bad)])
    assert "at most 128 characters" in one_line(["validate", FIG3, "--set", f"name={'n' * 300}"])


def test_nul_byte_in_log_dir_is_refused_by_validate():
    line = one_line(["validate", FIG3, "--set", 'log.dir="a\\u0000b"'])
    assert "log.dir: the path holds a NUL byte" in line


@pytest.mark.parametrize(
    ("value", "words"),
    [
        ("[" * 5000 + "]" * 5000, "nested too deep"),
        ("9" * 5000, "4300 digits"),
        ("5\ncontroller.k1=3", "a line break starts another key"),
    ],
)
def test_set_values(value, words):
    assert words in one_line(["validate", FIG3, "--set", f"controller.eta={value}"])


def test_unbindable_port_is_refused_before_the_run():
    with socket.socket() as held:  # bound, not listening: nobody else can listen there
        held.bind(("127.0.0.1", 0))
        port = held.getsockname()[1]
        line = one_line(["run", FIG3, "-q", "--foxglove", "--foxglove-port", str(port)])
    assert line.startswith(f"error: --foxglove-port: cannot listen on port {port}"), line


SWEEP = """[sweep]
name = "s"
base = "{base}"
variants = "FFOTSMCSPO"
{samples}
[set]
"run.duration_s" = 0.05
[[axis]]
key = "plant.m"
{axis}
"""


@pytest.mark.parametrize(
    ("axis", "words"),
    [
        ('distribution = "uniform"\nlow = -1e308\nhigh = 1e308', "high - low overflows"),
        ('distribution = "uniform"\nlow = true\nhigh = 2.0', "axis[0].low: Input should be a valid number"),
        ("values = [{a = 1}, 2.0]", "plant.m: Input should be a valid number"),
    ],
)
def test_sweep_axes(tmp_path, axis, words):
    samples = "samples = 2" if "distribution" in axis else ""
    sweep = write_config(tmp_path, SWEEP.format(base=FIG3, axis=axis, samples=samples), "sweep.toml")
    assert words in one_line(["sweep", "run", str(sweep), "--out", str(tmp_path / "r.sqlite")])
    assert not (tmp_path / "r.sqlite").exists()


def test_tune_space_bound_is_no_boolean(tmp_path):
    text = '[tune.space]\n"controller.eta" = { low = true, high = 2 }\n'
    space = write_config(tmp_path, text, "space.toml")
    line = one_line(["tune", FIG3, "--space", str(space), "--trials", "1", "--out", str(tmp_path / "t.toml")])
    assert "low: Input should be a valid number" in line


def test_validate_and_run_agree_on_the_samples_a_run_can_hold(tmp_path):
    """Bounded per joint (the reference a run holds), before anything is sampled: the
    7-joint arm at 10 us used to end validate in a MemoryError."""
    for command in (["validate", "can/emulated-iiwa"], ["run", "can/emulated-iiwa", "-q"]):
        line = one_line([*command, "--set", "run.sample_time_s=1e-5"])
        assert line.endswith("at most 1e+07 joint-samples of 7 joints (1.429e+06 samples)"), line


def test_validate_checks_a_long_reference_in_pieces(tmp_path):
    """A limit crossed late in a long run is found at its own time (the reference is
    checked in pieces of 65,536 samples, never held whole)."""
    text = (
        PAPER_FIG3.read_text()
        .replace(
            '[trajectory]\ntype = "constant"\nposition = 0.0',
            '[trajectory]\ntype = "sine"\namplitude = 0.1\nfrequency_hz = 0.001\n'
            "[limits]\nposition_max = 0.09",
        )
        .replace("duration_s = 5.0", "duration_s = 400.0")
    )
    line = one_line(["validate", str(write_config(tmp_path, text))])
    assert "position" in line and "at t = 178." in line, line


# -- output places that cannot be written: refused before the work ------------------

UNWRITABLE = Path("/sys/ffotsmc-test")  # sysfs: no new file, whoever the user is


def test_outputs_that_cannot_be_written_are_refused_first(tmp_path):
    sweep = write_config(tmp_path, SWEEP.format(base=FIG3, axis="values = [6.0, 7.0]", samples=""), "s.toml")
    a_file = write_config(tmp_path, "", "a-file")
    cases = [
        (["sweep", "run", str(sweep), "--out", str(UNWRITABLE / "r.sqlite")], "error: --out: "),
        (["sweep", "run", str(sweep), "--out", str(a_file / "r.sqlite")], "is not a folder"),
        (
            ["sweep", "run", str(sweep), "--out", str(tmp_path / "r.sqlite"), "--keep-logs", str(a_file)],
            "error: --keep-logs: ",
        ),
        (
            ["sweep", "run", str(sweep), "--out", str(tmp_path / "r.sqlite"), "--keep-logs", str(UNWRITABLE)],
            "error: --keep-logs: ",
        ),
        (
            ["sweep", "run", str(sweep), "--out", str(tmp_path / "r.sqlite"), "--scheduler", ""],
            "error: --scheduler: empty",
        ),
        (["tune", FIG3, "--trials", "1", "--out", str(UNWRITABLE / "t.toml")], "error: --out: "),
        (
            [
                "tune",
                FIG3,
                "--trials",
                "1",
                "--out",
                str(tmp_path / "t.toml"),
                "--storage",
                f"sqlite:///{UNWRITABLE}/t.db",
            ],
            "error: --storage: cannot open",
        ),
        (["identify", FIG3, "--log-dir", str(a_file)], "error: --log-dir: "),
        (["identify", FIG3, "--out", str(UNWRITABLE / "id.toml")], "error: --out: "),
        (["identify", FIG3, "--pose-deg", "1e400"], "finite angles"),
        (["run", FIG3, "-q", "--set", 'log.dir="/dev/null"'], "error: log.dir: /dev/null is not a folder"),
        (["run", FIG3, "-q", "--log", str(UNWRITABLE / "a.mcap")], "error: --log: "),
    ]
    for args, words in cases:
        assert words in one_line(args), args
    assert not (tmp_path / "r.sqlite").exists() and not list(tmp_path.glob("*.mcap"))


# -- what a new user sees -------------------------------------------------------------


def test_help_summaries_are_not_cut_at_eq():
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0
    lines = {ln.split()[0]: ln for ln in res.output.splitlines() if ln.startswith("  ") and ln.split()}
    assert "MAE table (eq. (37))" in lines["compare"], lines["compare"]
    assert "of eq. (2)" in lines["identify"], lines["identify"]


def test_named_variants_are_listed_and_run(tmp_path):
    orders = "".join(
        f"\n[controller.orders.{name}]\nbeta = {o}\nalpha = {o}\nr1 = {o}\nr2 = {o}\n"
        for name, o in (("slow", 0.9), ("fast", 0.5))
    )
    cfg = write_config(tmp_path, PAPER_FIG3.read_text() + orders)
    res = runner.invoke(app, ["validate", str(cfg)])
    assert res.exit_code == 0 and "--variant also slow, fast" in res.output, res.output
    line = one_line(["run", str(cfg), "-q", "--variant", "nope"])
    assert "slow, fast" in line, line
    res = runner.invoke(
        app,
        [
            "run",
            str(cfg),
            "-q",
            "--variant",
            "fast",
            "--set",
            "run.duration_s=0.05",
            "--log",
            str(tmp_path / "fast.mcap"),
        ],
    )
    assert res.exit_code == 0 and "(fast)" in res.output, res.output
    assert "[controller.orders.NAME]" in " ".join(runner.invoke(app, ["run", "--help"]).output.split())


def test_tune_below_the_start_up_trials_is_a_random_search(tmp_path):
    proc = cli(
        "tune", FIG3, "--trials", "2", "--set", "run.duration_s=0.05", "--out", str(tmp_path / "t.toml"),
        "--storage", f"sqlite:///{tmp_path / 't.db'}", cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    warning = "warning: --trials 2 is within TPE's 10 random start-up trials: FFOTSMCSPO's is a random search"
    assert warning in proc.stderr, proc.stderr
    assert "importance n/a (a random search: 2 trials)" in proc.stdout, proc.stdout


def test_grid_report_and_damaged_results(tmp_path):
    import sqlite3

    sweep = write_config(tmp_path, SWEEP.format(base=FIG3, axis="values = [6.0, 7.0]", samples=""), "s.toml")
    out = tmp_path / "g.sqlite"
    assert runner.invoke(app, ["sweep", "run", str(sweep), "--out", str(out), "-q"]).exit_code == 0
    res = runner.invoke(app, ["sweep", "report", str(out), "--plot", str(tmp_path / "g.png")])
    assert res.exit_code == 0, res.output
    text = res.output
    assert "MAE against the swept values, one run per cell (joint1 (deg)" in text
    table = text.split("MAE against the swept values", 1)[1].split("\n\n")[1].splitlines()
    assert table[0].split() == ["plant.m", "FFOTSMCSPO"] and [r.split()[0] for r in table[1:]] == ["6", "7"]
    assert "over the grid's cells (designed, not random draws)" in text
    assert (tmp_path / "g.png").stat().st_size > 1000
    for table_name, column, value in (("runs", "mae", "{not json"), ("points", "params", "[1, 2]")):
        bad = tmp_path / f"bad-{table_name}.sqlite"
        bad.write_bytes(out.read_bytes())
        with sqlite3.connect(bad) as db:
            db.execute(f"UPDATE {table_name} SET {column} = ?", (value,))
        db.close()
        assert "a results file with damaged contents" in one_line(["sweep", "report", str(bad)])


@pytest.mark.parametrize(
    "inputs",
    [
        "[1, 2]",
        '{"trajectory.file": 5}',
        '{"trajectory.file": {"path": "a\\u0000b", "sha256": "0", "attachment": "x"}}',
        '{"trajectory.file": {"path": "' + "p" * 300 + '", "sha256": "0"}}',
        '"' + "[" * 5000 + '"',
    ],
)
def test_crafted_inputs_metadata(tmp_path, inputs):
    import numpy as np

    from ffotsmc_cli.logs import JOINT_SIGNALS, LogWriter

    log = tmp_path / "crafted.mcap"
    meta = {"name": "crafted", "variant": "FFOTSMCSPO", "sample_time_s": "0.002", "inputs": inputs}
    w = LogWriter(
        log, n_joints=1, with_ee=False, start_time_ns=0, config_text=PAPER_FIG3.read_text(), metadata=meta
    )
    for k in range(5):
        w.write(k, k * 0.002, tuple(np.zeros((len(JOINT_SIGNALS), 1))), None, None, 0.0, 0.0, 0.0, False)
    w.finish("completed")
    one_line(["run", "--from-log", str(log), "-q", "--log", str(tmp_path / "out.mcap")])
    assert not (tmp_path / "out.mcap").exists()


@pytest.mark.parametrize(
    ("rows", "words"),
    [
        ("0,0\n1e300,0\n", "the samples span 1e+300 s; at most 1e+06 s"),
        ("0,0\n1e-300,1\n0.002,0\n", "not finite"),
    ],
)
def test_csv_trajectory_time_column(tmp_path, rows, words):
    (tmp_path / "traj.csv").write_text("t,x1\n" + rows)
    text = PAPER_FIG3.read_text().replace(
        '[trajectory]\ntype = "constant"\nposition = 0.0', '[trajectory]\ntype = "csv"\nfile = "traj.csv"'
    )
    assert words in one_line(["validate", str(write_config(tmp_path, text))])


@pytest.mark.parametrize("interface", ["socketcan", "pcan", "slcan", "kvaser"])
def test_a_bus_that_cannot_open_is_one_line(tmp_path, interface):
    from conftest import emulated_iiwa_text

    text = emulated_iiwa_text(0.1).replace('interface = "virtual"', f'interface = "{interface}"')
    line = one_line(["run", str(write_config(tmp_path, text)), "-q"])
    assert f"cannot open python-can interface '{interface}'" in line, line


@pytest.mark.parametrize(
    ("source", "plant_type", "words"),
    [
        ('raise RuntimeError("boom")', "badplug_raises:X", "RuntimeError: boom"),
        ("def (", "badplug_syntax:X", "SyntaxError"),
        ("import sys\nsys.exit(0)", "badplug_exits:X", "SystemExit: 0"),
        ("", "./badplug_path.py:X", "is not a module name"),
        ("", ".badplug_relative:X", "is not a module name"),
    ],
)
def test_plugins_that_cannot_be_imported(tmp_path, source, plant_type, words):
    """In a new process each (the module is imported once per process), with the folder
    on PYTHONPATH as a user would put it."""
    name = plant_type.lstrip("./").split(":")[0].removesuffix(".py")
    (tmp_path / f"{name}.py").write_text(source + "\n")
    args = ("validate", FIG3, "--set", f'plant.type="{plant_type}"')
    proc = cli_env(*args, cwd=tmp_path, PYTHONPATH=str(tmp_path))
    assert proc.returncode == 2 and proc.stdout == "", proc
    assert len(proc.stderr.splitlines()) == 1 and words in proc.stderr, proc.stderr


def test_scheduler_that_is_no_dask_scheduler(tmp_path):
    """A string that is no address, and a port that answers HTTP: one line, exit 2, and
    no results file (the scheduler is asked before --out is made)."""
    import threading
    from http.server import HTTPServer, SimpleHTTPRequestHandler

    sweep = write_config(tmp_path, SWEEP.format(base=FIG3, axis="values = [6.0, 7.0]", samples=""), "s.toml")
    out = tmp_path / "r.sqlite"
    assert "cannot reach the Dask scheduler" in one_line(
        ["sweep", "run", str(sweep), "--out", str(out), "--scheduler", "notanaddress"]
    )
    server = HTTPServer(("127.0.0.1", 0), SimpleHTTPRequestHandler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        proc = cli_env(
            "sweep",
            "run",
            str(sweep),
            "--out",
            str(out),
            "--scheduler",
            f"tcp://127.0.0.1:{server.server_port}",
            cwd=tmp_path,
            timeout=120,
            FFOTSMC_CONNECT_TIMEOUT_S="3",
        )
    finally:
        server.shutdown()
        server.server_close()
    assert proc.returncode == 2 and len(proc.stderr.splitlines()) == 1, proc.stderr
    assert proc.stderr.startswith("error: --scheduler: "), proc.stderr
    assert not out.exists()


def test_a_long_grid_says_how_its_validation_goes(tmp_path, monkeypatch):
    import ffotsmc_cli.sweep as sweep_module

    monkeypatch.setattr(sweep_module, "VALIDATION_NOTE_POINTS", 2)  # the bound, lowered for a short grid
    axis = "values = [6.0, 6.5, 7.0, 7.5]"
    sweep = write_config(tmp_path, SWEEP.format(base=FIG3, axis=axis, samples=""), "s.toml")
    res = runner.invoke(app, ["sweep", "run", str(sweep), "--out", str(tmp_path / "r.sqlite")])
    assert res.exit_code == 0, res.output
    assert "validating 4 points of s before the first run" in res.output
    assert "validated 2 of 4 points" in res.output


def test_a_decompression_bomb_is_named(tmp_path):
    """A chunk that decompresses beyond its declared size: the log is read around it,
    and info says what the chunk is (its memory was always bounded)."""
    import lz4.frame

    from test_log_badinput import _insert_chunk, write_log

    good = tmp_path / "good.mcap"
    write_log(good, samples=20)
    bomb = tmp_path / "bomb.mcap"
    bomb.write_bytes(_insert_chunk(good.read_bytes(), b"", lz4.frame.compress(bytes(1 << 20)), 1000))
    res = runner.invoke(app, ["info", str(bomb)])
    assert res.exit_code == 0 and "chunk decompresses to more than its declared 1000 bytes" in res.output
