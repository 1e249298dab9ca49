"""Every file a run reads is attached to its log, and `run --from-log` reruns the run
exactly (run/inputs.py): bit-identical MAE, even after the input file has changed."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

from conftest import ROOT, cli
from ffotsmc_cli.logs import read_log


def _end_mae(path: Path) -> dict:
    return json.loads(read_log(path).end["mae"])


def _copied_arm_config(tmp_path: Path) -> Path:
    """configs/sim-iiwa/assembly.toml with its trajectory as a user's own file beside it."""
    text = (ROOT / "configs" / "sim-iiwa" / "assembly.toml").read_text()
    assert 'file = "builtin:trajectories/assembly.toml"' in text
    shutil.copy(ROOT / "trajectories" / "assembly.toml", tmp_path / "traj.toml")
    cfg = tmp_path / "exp.toml"
    cfg.write_text(text.replace("builtin:trajectories/assembly.toml", "traj.toml"))
    return cfg


def test_the_trajectory_is_attached_and_a_rerun_is_bit_identical_after_it_changed(tmp_path: Path) -> None:
    cfg = _copied_arm_config(tmp_path)
    first = tmp_path / "first.mcap"
    cli(
        "run",
        str(cfg),
        "--set",
        "run.duration_s=0.3",
        "--variant",
        "TSMCSPO",
        "--log",
        str(first),
        "-q",
        check_rc=0,
    )
    log = read_log(first)
    inputs = json.loads(log.meta["inputs"])
    traj = tmp_path / "traj.toml"
    assert inputs["trajectory.file"]["path"] == str(traj)
    assert inputs["trajectory.file"]["sha256"] == hashlib.sha256(traj.read_bytes()).hexdigest()
    assert log.attachments[inputs["trajectory.file"]["attachment"]] == traj.read_bytes()
    assert "plant.urdf" in inputs and "attachment" not in inputs["plant.urdf"]  # pybullet_data's own
    # the file as it was: the original path is used
    again = tmp_path / "again.mcap"
    r = cli("run", "--from-log", str(first), "--log", str(again), "-q", check_rc=0)
    assert "note:" not in r.stderr
    assert read_log(again).meta["variant"] == "TSMCSPO"
    assert _end_mae(again) == _end_mae(first)
    # the user edits the trajectory: the rerun takes the log's copy, and says so
    traj.write_text(traj.read_text().replace("duration", "duration", 1) + "\n# edited\n")
    third = tmp_path / "third.mcap"
    r = cli("run", "--from-log", str(first), "--log", str(third), "-q", check_rc=0)
    assert "trajectory.file: the log's copy" in r.stderr
    assert _end_mae(third) == _end_mae(first)


def test_from_log_takes_further_overrides(tmp_path: Path) -> None:
    first = tmp_path / "a.mcap"
    cli("run", "siso/paper-fig3", "--set", "run.duration_s=0.2", "--log", str(first), "-q", check_rc=0)
    same, changed = tmp_path / "b.mcap", tmp_path / "c.mcap"
    cli("run", "--from-log", str(first), "--log", str(same), "-q", check_rc=0)
    cli("run", "--from-log", str(first), "--set", "plant.x0=0.01", "--log", str(changed), "-q", check_rc=0)
    assert _end_mae(same) == _end_mae(first)
    assert _end_mae(changed) != _end_mae(first)
    assert "--set plant.x0=0.01" in read_log(changed).config_text


def test_a_copied_shipped_config_finds_its_builtin_trajectory(tmp_path: Path) -> None:
    cfg = tmp_path / "mine.toml"
    shutil.copy(ROOT / "configs" / "sim-iiwa" / "assembly.toml", cfg)
    r = cli("validate", str(cfg), check_rc=0)
    assert r.stdout.startswith("ok:")


def test_from_log_of_a_bad_log_is_one_line(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    for args in (
        ("--from-log", str(junk)),
        ("--from-log", str(tmp_path / "missing.mcap")),
        ("siso/paper-fig3", "--from-log", str(junk)),
    ):
        r = cli("run", *args, check_rc=2)
        assert r.stderr.count("\n") == 1 and r.stderr.startswith("error: "), r.stderr
