"""A user's own plant plugs in without editing ffotsmc (plants/base.py: the registry).

The plant (tests/plugins/pendulums.py) is named in the config by import path, or
by an entry point of the group ``ffotsmc.plants``, and runs through ``validate``,
``run``, ``compare`` with worker processes (spawned, so they import it by name)
and ``info``, each a real ``ffotsmc`` process, with no change to the CLI.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from ffotsmc_cli.logs import read_log

PLUGINS = Path(__file__).resolve().parent / "plugins"

CONFIG = """\
name = "pendulums"

[run]
sample_time_s = 0.002
duration_s = 1.0

[plant]
type = "{type}"
n_joints = 2
mass_kg = 1.0
length_m = 0.5
damping = 0.2
torque_limit = {limit}

[trajectory]
type = "sine"
amplitude = [0.3, 0.2]
frequency_hz = [0.5, 0.8]

[controller]
variant = "FFOTSMCSPO"
lambda1 = 10.0
eta = 10.0
k1 = 20.0
k2 = 0.35
k3 = 0.01
Mo = 0.25
Co = 0.2
"""


def ffotsmc(*args: str, pythonpath: list[Path], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(str(p) for p in pythonpath), COLUMNS="120")
    return subprocess.run(
        [sys.executable, "-m", "ffotsmc_cli.cli", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_plugin_plant_by_import_path_runs_through_run_compare_and_info(tmp_path: Path) -> None:
    cfg = tmp_path / "pendulums.toml"
    cfg.write_text(CONFIG.format(type="pendulums:Pendulums", limit=50.0))
    path = [PLUGINS]
    proc = ffotsmc("validate", str(cfg), pythonpath=path, cwd=tmp_path)
    assert proc.returncode == 0 and "pendulums:Pendulums, 2 joints" in proc.stdout, proc.stderr

    log = tmp_path / "run.mcap"
    proc = ffotsmc("run", str(cfg), "--log", str(log), "-q", pythonpath=path, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    run = read_log(log)
    assert run.status == "completed" and run.samples == 500
    assert run.joint_names == ["pendulum1", "pendulum2"] and run.has_ee
    # The sine is tracked: well under a degree once the SPO has converged.
    e = np.abs(run.data["e"][100:])
    assert np.degrees(e).max() < 1.0

    proc = ffotsmc(
        "compare",
        str(cfg),
        "--variants",
        "all",
        "-j",
        "2",
        "--format",
        "json",
        "--log-dir",
        str(tmp_path / "cmp"),
        pythonpath=path,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    table = json.loads(proc.stdout)
    assert set(table["mae"]) == {"FFOTSMCSPO", "FOTSMCSPO", "TSMCSPO", "FOSMCSPO", "SMCSPO"}
    assert set(table["units"]) == {"joint1", "joint2", "x", "y", "z"}  # rows are numbered, as in Table 2
    for row in table["mae"].values():  # every variant tracks: < 1 deg per joint, < 10 mm at the tip
        assert all(row[j] < 1.0 for j in ("joint1", "joint2")) and all(row[a] < 10.0 for a in "xyz")

    proc = ffotsmc("info", str(log), pythonpath=path, cwd=tmp_path)
    assert proc.returncode == 0 and "pendulums:Pendulums" in proc.stdout, proc.stderr


def test_the_log_and_the_spo_get_the_torque_the_plant_applied(tmp_path: Path) -> None:
    """With a plant torque limit below what the controller asks for, the logged tau
    is the clipped one (Plant.apply's return), never the request."""
    cfg = tmp_path / "limited.toml"
    cfg.write_text(CONFIG.format(type="pendulums:Pendulums", limit=1.5))
    log = tmp_path / "limited.mcap"
    proc = ffotsmc("run", str(cfg), "--log", str(log), "-q", pythonpath=[PLUGINS], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    tau = read_log(log).data["tau"]
    assert np.abs(tau).max() <= 1.5
    assert np.isclose(np.abs(tau).max(), 1.5)  # the limit was reached (gravity alone needs 2.45 N m)


def test_plugin_plant_by_entry_point(tmp_path: Path) -> None:
    """An installed package declares ``[project.entry-points."ffotsmc.plants"]``; here its
    metadata is a dist-info folder on the path, as pip would leave it."""
    site = tmp_path / "site"
    dist = site / "ffotsmc_pendulums-0.1.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: ffotsmc-pendulums\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[ffotsmc.plants]\npendulums = pendulums:Pendulums\n")
    cfg = tmp_path / "ep.toml"
    cfg.write_text(CONFIG.format(type="pendulums", limit=50.0))
    proc = ffotsmc(
        "run", str(cfg), "--log", str(tmp_path / "ep.mcap"), "-q", pythonpath=[PLUGINS, site], cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr
    assert read_log(tmp_path / "ep.mcap").status == "completed"


def test_unknown_plant_type_is_one_line_exit_2(tmp_path: Path) -> None:
    for bad, expect in [
        ("no-such-plant", "unknown plant type 'no-such-plant'"),
        ("no_such_module:Arm", "cannot import 'no_such_module'"),
        ("pendulums:Nothing", "has no 'Nothing'"),
        ("pendulums:PendulumsConfig", "is not a subclass of ffotsmc_cli Plant"),
    ]:
        cfg = tmp_path / "bad.toml"
        cfg.write_text(CONFIG.format(type=bad, limit=50.0))
        proc = ffotsmc("validate", str(cfg), pythonpath=[PLUGINS], cwd=tmp_path)
        assert proc.returncode == 2 and expect in proc.stderr, (bad, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr
    cfg.write_text(CONFIG.format(type="pendulums:Pendulums", limit=-1.0))
    proc = ffotsmc("validate", str(cfg), pythonpath=[PLUGINS], cwd=tmp_path)
    assert proc.returncode == 2 and "plant.torque_limit" in proc.stderr, proc.stderr


def test_repeats_need_a_plant_that_declares_its_start(tmp_path: Path) -> None:
    """``compare --repeats`` varies the start through ``Plant.start_position``; a plug-in
    plant that does not declare one is refused in one line before any run."""
    cfg = tmp_path / "pendulums.toml"
    cfg.write_text(CONFIG.format(type="pendulums:Pendulums", limit=50.0))
    out = tmp_path / "logs"
    proc = ffotsmc(
        "compare", str(cfg), "--repeats", "3", "--log-dir", str(out), pythonpath=[PLUGINS], cwd=tmp_path
    )
    assert proc.returncode == 2, proc.stderr
    assert "declares no start position to vary (Plant.start_position)" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not out.exists()
